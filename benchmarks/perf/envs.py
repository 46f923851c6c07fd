"""Env benchmark: step time (physics + IK + both cameras) and scripted-expert success/throughput per task.

    MUJOCO_GL=egl python -m orthoskill_bench.perf.envs --seeds 50 --out benchmarks/results/envs.json

Writes one JSON record per task: mean/median env step time at the given image size, expert success rate
over ``--seeds`` seeds (seeds 0..N-1) and demo throughput (expert env steps per second, images included).
Tasks without an expert report step time only.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

import lerobot_orthoskill_envs
from lerobot_orthoskill_envs.experts import EXPERTS, make_expert
from lerobot_orthoskill_envs.robot import ACTION_HIGH, ACTION_LOW
from lerobot_orthoskill_envs.tasks import TASKS


def step_times(env, steps: int, seed: int = 0) -> np.ndarray:
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    times = []
    for _ in range(steps):
        action = rng.uniform(ACTION_LOW, ACTION_HIGH).astype(np.float32)
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        times.append(time.perf_counter() - start)
        if terminated or truncated:
            env.reset()
    return np.array(times)


def expert_runs(env, seeds: int) -> dict:
    successes, steps, seconds = [], 0, 0.0
    for seed in tqdm(range(seeds), desc=f"expert {env.unwrapped.task.name}", leave=False):
        env.reset(seed=seed)
        expert = make_expert(env)
        expert.reset()
        start = time.perf_counter()
        success = False
        for step in range(env.unwrapped.task.max_steps):
            _, _, terminated, truncated, info = env.step(expert.act(step))
            steps += 1
            if terminated or truncated:
                success = bool(info["is_success"])
                break
        seconds += time.perf_counter() - start
        successes.append(success)
    return {
        "expert_success_rate": float(np.mean(successes)),
        "expert_failed_seeds": [i for i, s in enumerate(successes) if not s],
        "expert_steps_per_s": steps / seconds,
        "expert_mean_episode_steps": steps / seeds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--steps", type=int, default=200, help="random-action steps timed per task")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--tasks", nargs="*", default=sorted(TASKS))
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/envs.json"))
    args = parser.parse_args()
    results = {"machine": platform.processor() or platform.machine(), "image_size": args.image_size, "tasks": {}}
    if args.out.exists():  # a rerun of some tasks keeps the others' records (at the same image size)
        previous = json.loads(args.out.read_text())
        if previous.get("image_size") == args.image_size:
            results["tasks"] = {t: r for t, r in previous["tasks"].items() if t not in args.tasks}
    for task in args.tasks:
        env = gym.make(lerobot_orthoskill_envs.gym_id(task), image_size=args.image_size)
        times = step_times(env, args.steps)
        record = {"step_ms_mean": 1e3 * times.mean(), "step_ms_median": 1e3 * float(np.median(times))}
        if task in EXPERTS:
            record.update(expert_runs(env, args.seeds))
        env.close()
        results["tasks"][task] = record
        print(task, json.dumps(record))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    results["tasks"] = dict(sorted(results["tasks"].items()))
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
