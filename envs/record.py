"""``orthoskill-record``: roll out the scripted experts and write LeRobotDataset v3 datasets.

    MUJOCO_GL=egl orthoskill-record --root data/orthoskill --tasks press reach touch --episodes 20

One dataset per skill (``orthoskill/<task>``, under ``<root>/<task>``) and, with ``--warmup``, one
multi-task warm-up dataset (``orthoskill/warmup`` from the warm-up tasks). Frames are
``(observation_t, action_t)`` pairs; ``task`` is the instruction; images are stored as image frames (no
video, so nothing needs a video decoder). Only successful expert episodes are kept: seeds are tried in
order from ``--seed`` until ``--episodes`` succeed (or ``--max-attempts`` run out, which is an error).

``--action-noise σ`` records noise-injected demos (DART, Laskey et al. 2017): the env executes the expert's
action with N(0, σ²) added to its tcp position (metres), and the frame is labelled with the expert's clean
action. The experts' actions are absolute poses on their plan, so the labels show how to get back to it from
the states a slightly-off policy visits, which plain demos never show. The noise of an episode is drawn from
its seed alone.
Each dataset is written to a temporary folder and moved into place when complete, so an interrupted
run leaves no half-written dataset behind.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

import lerobot_orthoskill_envs
from lerobot_orthoskill.options import choice

from .env import CAMERAS, state_dim
from .experts import EXPERTS, expert_rollout
from .robot import ACTION_DIM
from .spec import RECORD_OBS_TYPES, ObsType
from .tasks import ENV_STATE_DIM, SKILLS, TASKS, WARMUP_TASKS


def dataset_features(image_size: int, obs_type: str = "pixels_agent_pos_env_state") -> dict:
    features = {
        f"observation.images.{camera}": {
            "dtype": "image",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        }
        for camera in CAMERAS
    }
    features["observation.state"] = {"dtype": "float32", "shape": (state_dim(obs_type),), "names": None}
    features["observation.environment_state"] = {"dtype": "float32", "shape": (ENV_STATE_DIM,), "names": None}
    features["action"] = {"dtype": "float32", "shape": (ACTION_DIM,), "names": None}
    return features


def record_dataset(
    root: str | Path,
    repo_id: str,
    tasks: list[str],
    episodes_per_task: int,
    image_size: int = 64,
    seed: int = 0,
    max_attempts: int | None = None,
    progress: bool = True,
    obs_type: str = "pixels_agent_pos_env_state",
    spread: float = 1.0,
    action_noise: float = 0.0,
):
    """Write ``repo_id`` under ``root`` with ``episodes_per_task`` successful expert episodes per task.

    Every dataset has ``observation.environment_state``; with ``obs_type="pixels_agent_pos_objects"`` its
    ``observation.state`` also carries the object poses (38 dims), matching that env observation type."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    missing = [t for t in tasks if t not in EXPERTS]
    if missing:
        raise ValueError(f"no scripted expert for {missing} yet; tasks with experts: {sorted(EXPERTS)}")
    if root.exists():
        raise FileExistsError(f"{root} already exists; remove it or choose another --root")
    obs_type = choice(ObsType, obs_type, "obs_type", allowed=RECORD_OBS_TYPES)
    if episodes_per_task <= 0:
        raise ValueError(f"--episodes must be positive, got {episodes_per_task}")
    if not 0.0 <= action_noise < 0.05:
        raise ValueError(f"--action-noise is a position noise in metres per step, in [0, 0.05); got {action_noise}")
    partial = root.with_name(f".{root.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    max_attempts = max_attempts or 3 * episodes_per_task
    dataset = LeRobotDataset.create(
        repo_id,
        fps=10,
        features=dataset_features(image_size, obs_type),
        root=partial,
        robot_type="xarm7_inspire_hand",
        use_videos=False,
        image_writer_threads=4,
    )
    try:
        bar = tqdm(
            total=episodes_per_task * len(tasks), desc=f"recording {repo_id}", **({} if progress else {"disable": True})
        )
        for task in tasks:
            env = gym.make(
                lerobot_orthoskill_envs.gym_id(task), image_size=image_size, obs_type=obs_type, spread=spread
            )
            kept = 0
            for attempt in range(max_attempts):
                if kept == episodes_per_task:
                    break
                if _record_episode(env, dataset, seed + attempt, action_noise):
                    kept += 1
                    bar.update(1)
            env.close()
            if kept < episodes_per_task:
                raise RuntimeError(
                    f"the {task} expert succeeded on only {kept} of {max_attempts} seeds; raise --max-attempts"
                )
        bar.close()
        dataset.finalize()
    except BaseException:
        dataset.finalize()
        shutil.rmtree(partial, ignore_errors=True)
        raise
    root.parent.mkdir(parents=True, exist_ok=True)
    partial.rename(root)
    return LeRobotDataset(repo_id, root=root)


def _record_episode(env, dataset, seed: int, action_noise: float = 0.0) -> bool:
    instruction = env.unwrapped.task.instruction
    success = False
    for observation, action, _, terminated, truncated, info in expert_rollout(env, seed, action_noise=action_noise):
        dataset.add_frame(
            {
                **{f"observation.images.{c}": observation["pixels"][c] for c in CAMERAS},
                "observation.state": observation["agent_pos"],
                "observation.environment_state": observation.get(
                    "environment_state", observation["agent_pos"][-ENV_STATE_DIM:]
                ),
                "action": action.astype(np.float32),
                "task": instruction,
            }
        )
        if terminated or truncated:
            success = bool(info["is_success"])
    if success:
        dataset.save_episode()
    else:
        dataset.clear_episode_buffer()
    return success


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="orthoskill-record", description=__doc__.split("\n\n")[0])
    parser.add_argument("--root", type=Path, required=True, help="folder to write the datasets under")
    parser.add_argument(
        "--tasks", nargs="*", default=list(SKILLS), help=f"skills, one dataset each (choices {sorted(TASKS)})"
    )
    parser.add_argument("--warmup", action="store_true", help=f"also write orthoskill/warmup from {list(WARMUP_TASKS)}")
    parser.add_argument("--episodes", type=int, default=20, help="successful episodes per task")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-attempts", type=int, default=None)
    parser.add_argument(
        "--obs-type",
        default=ObsType.PIXELS_AGENT_POS_ENV_STATE.value,
        choices=[o.value for o in RECORD_OBS_TYPES],
        help=(
            "pixels_agent_pos_objects: observation.state = proprio + object poses (38), "
            "as the env's obs type of that name"
        ),
    )
    parser.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="DART: Gaussian noise (m) added to the executed tcp position, labels stay the expert's (skills only)",
    )
    parser.add_argument(
        "--spread",
        type=float,
        default=1.0,
        help="share of each skill's initial-state ranges used, about their centres (warm-up tasks: full)",
    )
    args = parser.parse_args(argv)
    jobs = [(f"orthoskill/{t}", args.root / t, [t], args.spread, args.action_noise) for t in args.tasks]
    if args.warmup:
        jobs.append(("orthoskill/warmup", args.root / "warmup", list(WARMUP_TASKS), 1.0, 0.0))
    for repo_id, root, tasks, spread, action_noise in jobs:
        try:
            dataset = record_dataset(
                root,
                repo_id,
                tasks,
                args.episodes,
                args.image_size,
                args.seed,
                args.max_attempts,
                obs_type=args.obs_type,
                spread=spread,
                action_noise=action_noise,
            )
        except (ValueError, FileExistsError, RuntimeError) as err:
            print(f"orthoskill-record: error: {err}", file=sys.stderr)
            return 2
        print(f"{repo_id}: {dataset.meta.total_episodes} episodes, {dataset.meta.total_frames} frames -> {root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
