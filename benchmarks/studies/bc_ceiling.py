"""Behaviour-cloning ceiling of the bundled skills: how many training samples does a cheap learner need?

    MUJOCO_GL=egl python -m orthoskill_bench.studies.bc_ceiling  # every experiment below, ~20 min on 2 cores
    MUJOCO_GL=egl python -m orthoskill_bench.studies.bc_ceiling --only budget_pick_3000x64 dart0.02_pick_3000x64

A plain state MLP (38-dim state with the object poses → a chunk of 10 actions, 5 executed, MSE), trained on the
scripted experts' demos of orthoskill-bench's default (50 demos per skill, seeds from 0, spread 0.5) and evaluated
closed loop over 20 rollouts at seeds 100000+ (the benchmark's own), in the same env. It is not the benchmark's
policy: it is a learner ~100× cheaper per sample than the tiny X-VLA, used to answer two questions the X-VLA
cannot answer on 2 CPU cores in reasonable time:

* are the demos learnable at all, and how many samples (optimizer steps × batch) does it take to reach 80 %;
* which data-side levers cut that number: noise-injected demos (DART: execute the expert's action plus Gaussian
  position noise, label the clean action), or a warm start from the warm-up tasks (reach, touch, lift, tap);
* (``cpu_*``) whether each skill of the CPU suite is learned within the default stage's budget. The MLP reads no
  instruction, so it screens each skill alone; a conflicting pair together is the X-VLA's to learn.

Demos are recorded here (state and action arrays only, cached under ``--workdir``); results go to
``docs/results/learnability/bc_ceiling.json``. ``--threads`` (default 1) is torch's thread count: run two
instances side by side on two cores with ``--only`` splitting the experiments.
"""

from __future__ import annotations

import argparse
import fcntl
import io
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from orthoskill_bench.common import atomic_write_bytes, write_json

REPO = Path(__file__).resolve().parents[2]  # the repository (this file is benchmarks/studies/…)
SKILLS = ("flip", "pick", "push", "press")
WARMUP = ("reach", "touch", "lift", "tap")
CHUNK, EXECUTED, STATE_DIM, ACTION_DIM = 10, 5, 38, 15
EPISODES, SPREAD, EVAL_SEED, ROLLOUTS = 50, 0.5, 100_000, 20

#: name -> recipe: skill, (steps, batch), DART position noise (m), warm start (pretrained on the warm-up tasks)
EXPERIMENTS: dict[str, dict[str, Any]] = {}
for _skill in SKILLS:
    for _steps, _batch in ((600, 16), (3000, 16), (3000, 64), (10000, 64)):
        EXPERIMENTS[f"budget_{_skill}_{_steps}x{_batch}"] = {
            "skill": _skill,
            "steps": _steps,
            "batch": _batch,
            "noise": 0.0,
            "warm": False,
        }
for _skill in ("pick", "flip"):
    for _noise in (0.005, 0.01):  # 2 cm per step breaks most expert episodes (pick: 32 of 200 kept)
        EXPERIMENTS[f"dart{_noise}_{_skill}_3000x64"] = {
            "skill": _skill,
            "steps": 3000,
            "batch": 64,
            "noise": _noise,
            "warm": False,
        }
    for _steps, _batch in ((600, 16), (3000, 64)):
        EXPERIMENTS[f"warm_{_skill}_{_steps}x{_batch}"] = {
            "skill": _skill,
            "steps": _steps,
            "batch": _batch,
            "noise": 0.0,
            "warm": True,
        }
#: the CPU suite (issue 27's screen): the default stage's budgets, on the default's DART demos (1 cm)
CPU_SKILLS = ("press_red_first", "press_blue_first", "slide_left", "slide_right")
for _skill in CPU_SKILLS:
    for _steps in (200, 400, 800):
        EXPERIMENTS[f"cpu_{_skill}_{_steps}x16_dart0.01"] = {
            "skill": _skill,
            "steps": _steps,
            "batch": 16,
            "noise": 0.01,
            "warm": False,
        }
WARM_STEPS, WARM_BATCH = 10000, 64


def record(
    task: str, episodes: int, noise: float, spread: float, workdir: Path, seed: int = 0
) -> dict[str, np.ndarray]:
    """``episodes`` successful expert episodes of ``task`` as arrays (state, action label, episode index), cached.

    With ``noise`` > 0 the env executes the expert's action with N(0, noise²) added to its position (metres) and the
    frame is labelled with the clean action: the expert's plans are absolute poses, so the labels pull back."""
    path = workdir / f"{task}_e{episodes}_n{noise}_s{spread}_seed{seed}.npz"
    if path.exists():
        return dict(np.load(path))
    import gymnasium as gym

    import lerobot_orthoskill_envs
    from lerobot_orthoskill_envs.experts import make_expert, noisy_execution

    env = gym.make(
        lerobot_orthoskill_envs.gym_id(task), image_size=16, obs_type="pixels_agent_pos_objects", spread=spread
    )
    rng = np.random.default_rng(seed + 12345)
    states, actions, index, kept, attempt = [], [], [], 0, seed
    while kept < episodes:
        if attempt - seed >= 10 * episodes:
            raise RuntimeError(f"the {task} expert succeeded on only {kept} of {10 * episodes} seeds at noise {noise}")
        observation, _ = env.reset(seed=attempt)
        attempt += 1
        expert = make_expert(env)
        expert.reset()
        episode_states, episode_actions, success = [], [], False
        for step in range(env.unwrapped.task.max_steps):
            action = expert.act(step).astype(np.float32)
            episode_states.append(observation["agent_pos"])
            episode_actions.append(action)
            observation, _, terminated, truncated, info = env.step(noisy_execution(action, rng, noise))
            if terminated or truncated:
                success = bool(info["is_success"])
                break
        if success:
            states += episode_states
            actions += episode_actions
            index += [kept] * len(episode_states)
            kept += 1
    env.close()
    arrays = {
        "state": np.array(states, np.float32),
        "action": np.array(actions, np.float32),
        "episode": np.array(index),
    }
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())
    return arrays


def chunk_targets(actions: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """(frames, CHUNK, ACTION_DIM): each frame's next CHUNK actions, padded with its episode's last one."""
    frames = np.arange(len(actions))
    out = np.empty((len(actions), CHUNK, actions.shape[1]), np.float32)
    last = {e: frames[episode == e].max() for e in np.unique(episode)}
    ends = np.array([last[e] for e in episode])
    for k in range(CHUNK):
        out[:, k] = actions[np.minimum(frames + k, ends)]
    return out


class Normalizer:
    def __init__(self, state: np.ndarray, action: np.ndarray) -> None:
        self.s_mean, self.s_std = state.mean(0), state.std(0) + 1e-3
        self.a_mean, self.a_std = action.mean(0), action.std(0) + 1e-3


def make_mlp(hidden: int = 256):
    import torch

    return torch.nn.Sequential(
        torch.nn.Linear(STATE_DIM, hidden),
        torch.nn.GELU(),
        torch.nn.Linear(hidden, hidden),
        torch.nn.GELU(),
        torch.nn.Linear(hidden, hidden),
        torch.nn.GELU(),
        torch.nn.Linear(hidden, CHUNK * ACTION_DIM),
    )


def train(
    net, data: dict[str, np.ndarray], norm: Normalizer, steps: int, batch: int, lr: float = 1e-3, seed: int = 0
) -> float:
    import torch

    torch.manual_seed(seed)
    x = torch.tensor((data["state"] - norm.s_mean) / norm.s_std)
    y = torch.tensor((chunk_targets(data["action"], data["episode"]) - norm.a_mean) / norm.a_std).flatten(1)
    optimizer = torch.optim.AdamW(net.parameters(), lr, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    loss = torch.zeros(())
    for _ in range(steps):
        rows = torch.randint(0, len(x), (batch,))
        loss = ((net(x[rows]) - y[rows]) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    return float(loss.detach())


def evaluate(net, norm: Normalizer, task: str, rollouts: int = ROLLOUTS) -> int:
    import gymnasium as gym
    import torch

    import lerobot_orthoskill_envs

    env = gym.make(
        lerobot_orthoskill_envs.gym_id(task), image_size=16, obs_type="pixels_agent_pos_objects", spread=SPREAD
    )
    wins = 0
    for i in range(rollouts):
        observation, _ = env.reset(seed=EVAL_SEED + i)
        queue: list[np.ndarray] = []
        info = {"is_success": False}
        for _ in range(env.unwrapped.task.max_steps):
            if not queue:
                with torch.no_grad():
                    state = torch.tensor((observation["agent_pos"] - norm.s_mean) / norm.s_std)[None]
                    chunk = net(state)[0].numpy().reshape(CHUNK, ACTION_DIM) * norm.a_std + norm.a_mean
                queue = list(chunk[:EXECUTED])
            observation, _, terminated, truncated, info = env.step(queue.pop(0))
            if terminated or truncated:
                break
        wins += bool(info["is_success"])
    env.close()
    return wins


def warm_start(workdir: Path):
    """The MLP pretrained on the warm-up tasks (50 demos each, full ranges), with its normalizer; cached."""
    import torch

    data = [record(t, EPISODES, 0.0, 1.0, workdir) for t in WARMUP]
    merged = {
        "state": np.concatenate([d["state"] for d in data]),
        "action": np.concatenate([d["action"] for d in data]),
        "episode": np.concatenate([d["episode"] + 1000 * i for i, d in enumerate(data)]),
    }
    norm = Normalizer(merged["state"], merged["action"])
    net = make_mlp()
    path = workdir / f"warm_{WARM_STEPS}x{WARM_BATCH}.pt"  # scratch cache of this script, never shipped
    if path.exists():
        net.load_state_dict(torch.load(path, weights_only=True))
    else:
        train(net, merged, norm, WARM_STEPS, WARM_BATCH)
        torch.save(net.state_dict(), path)
    return net, norm


def run(name: str, workdir: Path, seeds: int) -> dict[str, Any]:
    """One experiment at training seeds 0 … seeds-1 (the closed-loop outcome of one training run varies a lot
    with its seed: initialization and batch order)."""
    import torch
    from scipy.stats import binomtest

    spec = EXPERIMENTS[name]
    data = record(spec["skill"], EPISODES, spec["noise"], SPREAD, workdir)
    runs = []
    for seed in range(seeds):
        torch.manual_seed(seed)
        if spec["warm"]:
            net, norm = warm_start(workdir)  # keeps the warm-up's normalization, as a pretrained base does
        else:
            net, norm = make_mlp(), Normalizer(data["state"], data["action"])
        started = time.perf_counter()
        loss = train(net, data, norm, spec["steps"], spec["batch"], seed=seed)
        seconds = time.perf_counter() - started
        runs.append(
            {
                "seed": seed,
                "successes": evaluate(net, norm, spec["skill"]),
                "final_loss": loss,
                "train_seconds": seconds,
            }
        )
    wins = sum(r["successes"] for r in runs)
    low, high = binomtest(wins, ROLLOUTS * seeds).proportion_ci(0.95, method="wilson")
    result = {
        **spec,
        "samples": spec["steps"] * spec["batch"],
        "frames": len(data["state"]),
        "runs": runs,
        "success_rate": wins / (ROLLOUTS * seeds),
        "ci95": [low, high],
        "rollouts_per_run": ROLLOUTS,
    }
    print(f"{name}: {[r['successes'] for r in runs]} of {ROLLOUTS} each", flush=True)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="*", default=None, help=f"experiments (default: all): {', '.join(EXPERIMENTS)}")
    parser.add_argument("--workdir", type=Path, default=REPO / "outputs" / "bc_ceiling")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "learnability" / "bc_ceiling.json")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seeds", type=int, default=3, help="training seeds per experiment")
    args = parser.parse_args()
    names = args.only if args.only is not None else list(EXPERIMENTS)
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        parser.error(f"unknown experiments {unknown}; available: {', '.join(EXPERIMENTS)}")
    import json

    import torch

    torch.set_num_threads(args.threads)
    for name in names:
        result = run(name, args.workdir, args.seeds)
        # merge into the shared file under a lock, so two instances side by side keep each other's rows
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with open(args.out.with_suffix(".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            payload = json.loads(args.out.read_text()) if args.out.exists() else {"experiments": {}}
            payload["experiments"][name] = result
            payload["machine"] = f"{platform.machine()}, {os.cpu_count()} CPU cores, torch threads {args.threads}"
            write_json(args.out, payload)


if __name__ == "__main__":
    main()
