"""``orthoskill-view``: one episode of a recorded dataset (or a live expert rollout) in rerun.

    orthoskill-view --root data/orthoskill/press --repo-id orthoskill/press --episode 0 --out press.rrd
    orthoskill-view --task press --seed 3 --out press.rrd          # roll the expert out live
    rerun press.rrd

Logged per frame: both camera images, the arm joints, the hand closure, the tcp position (also as a 3D
path), and the commanded action. ``--spawn`` opens the viewer instead of writing a file.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from .env import CAMERAS
from .robot import ARM_JOINTS, HAND_ACTUATORS


def dataset_frames(root: Path, repo_id: str, episode: int) -> Iterator[dict]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(repo_id, root=root, episodes=[episode], video_backend="pyav")
    for index in range(len(dataset)):
        item = dataset[index]
        yield {
            "images": {
                c: (item[f"observation.images.{c}"].permute(1, 2, 0).numpy() * 255).astype(np.uint8) for c in CAMERAS
            },
            "state": item["observation.state"].numpy(),
            "action": item["action"].numpy(),
            "task": item["task"],
        }


def rollout_frames(task: str, seed: int, image_size: int) -> Iterator[dict]:
    import gymnasium as gym

    import lerobot_orthoskill_envs
    from lerobot_orthoskill_envs.experts import expert_rollout

    env = gym.make(lerobot_orthoskill_envs.gym_id(task), image_size=image_size)
    try:
        for observation, action, *_ in expert_rollout(env, seed):
            yield {
                "images": observation["pixels"],
                "state": observation["agent_pos"],
                "action": action,
                "task": env.unwrapped.task.instruction,
            }
    finally:
        env.close()


def log_episode(frames: Iterator[dict], recording) -> int:
    import rerun as rr

    path = []
    count = 0
    for index, frame in enumerate(frames):
        rr.set_time("frame", sequence=index, recording=recording)
        if index == 0:
            rr.log("task", rr.TextDocument(frame["task"]), recording=recording)
        for camera, image in frame["images"].items():
            rr.log(f"cameras/{camera}", rr.Image(image), recording=recording)
        state = frame["state"]
        for i, name in enumerate(ARM_JOINTS):
            rr.log(f"arm/{name}", rr.Scalars(float(state[i])), recording=recording)
        for i, name in enumerate(HAND_ACTUATORS):
            rr.log(f"hand/{name}", rr.Scalars(float(state[7 + i])), recording=recording)
        tcp = state[13:16]
        for axis, value in zip("xyz", tcp, strict=True):
            rr.log(f"tcp/{axis}", rr.Scalars(float(value)), recording=recording)
        path.append(tcp.tolist())
        rr.log("world/tcp_path", rr.LineStrips3D([path]), recording=recording)
        rr.log("world/tcp_target", rr.Points3D([frame["action"][:3].tolist()], radii=0.01), recording=recording)
        count += 1
    return count


def main(argv: list[str] | None = None) -> int:
    import rerun as rr

    parser = argparse.ArgumentParser(prog="orthoskill-view", description=__doc__.split("\n\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--root", type=Path, help="a recorded dataset's folder")
    source.add_argument("--task", help="roll this task's expert out live instead")
    parser.add_argument("--repo-id", default=None, help="the dataset's repo id (default orthoskill/<folder name>)")
    parser.add_argument("--episode", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--out", type=Path, default=None, help="write a .rrd file here")
    parser.add_argument("--spawn", action="store_true", help="open the rerun viewer")
    args = parser.parse_args(argv)
    if not args.out and not args.spawn:
        parser.error("pass --out <file.rrd> or --spawn")
    recording = rr.RecordingStream("orthoskill")
    if args.spawn:
        recording.spawn()
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        recording.save(str(args.out))
    if args.root is not None:
        frames = dataset_frames(args.root, args.repo_id or f"orthoskill/{args.root.name}", args.episode)
    else:
        frames = rollout_frames(args.task, args.seed, args.image_size)
    count = log_episode(frames, recording)
    recording.flush()
    print(f"logged {count} frames" + (f" to {args.out}" if args.out else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
