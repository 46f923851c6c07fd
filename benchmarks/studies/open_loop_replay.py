"""How much must a policy react to the layout? Replay seed 0's expert actions open loop on other seeds.

    MUJOCO_GL=egl python -m orthoskill_bench.studies.open_loop_replay flip 0.1,0.2,0.3,0.5

For each spread: record the expert's actions on seed 0 (closed-loop parts included), then play exactly those
actions on the evaluation seeds 100000+ and count the successes. High counts mean a policy that memorized one
plan would already succeed; zero means the policy must read the layout.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")


def replay_successes(skill: str, spread: float, seeds: int = 20, start_seed: int = 100_000) -> int:
    from lerobot_orthoskill_envs.env import XArmHandEnv
    from lerobot_orthoskill_envs.experts import make_expert

    env = XArmHandEnv(task=skill, obs_type="pixels_agent_pos", image_size=16, render_mode=None, spread=spread)
    env.reset(seed=0)
    expert = make_expert(env)
    expert.reset()
    actions = []
    for step in range(env.task.max_steps):
        actions.append(expert.act(step))
        if env.step(actions[-1])[2]:
            break
    wins = 0
    for seed in range(start_seed, start_seed + seeds):
        env.reset(seed=seed)
        for step in range(env.task.max_steps):
            if env.step(actions[min(step, len(actions) - 1)])[2]:
                wins += 1
                break
    env.close()
    return wins


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("skill")
    parser.add_argument("spreads", help="comma-separated spreads, e.g. 0.1,0.2,0.5")
    parser.add_argument("--seeds", type=int, default=20)
    args = parser.parse_args()
    for spread in (float(s) for s in args.spreads.split(",")):
        print(
            f"{args.skill} spread {spread}: {replay_successes(args.skill, spread, args.seeds)}/{args.seeds}", flush=True
        )


if __name__ == "__main__":
    main()
