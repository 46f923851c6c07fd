"""Two continual stages with LeRobot's own ``lerobot-train``, offline, on a tiny X-VLA (about a minute on CPU).

    python examples/two_skills_lerobot_train.py --workdir /tmp/orthoskill-two-skills

It writes a tiny random-init X-VLA base folder and two small synthetic skill datasets (LeRobotDataset v3),
then runs — and prints — exactly the commands a user runs on real data:

    lerobot-train --policy.type=orthoskill --policy.base_path=<base> --policy.skill=flip ...
    lerobot-train --policy.path=<out/flip/checkpoints/last/pretrained_model> --policy.skill=pick ...
    orthoskill info <out/pick/checkpoints/last/pretrained_model>

The numbers mean nothing about real skills (the base is untrained, the data synthetic); the run shows
the lifecycle: the pre-skill pass at each start, a consolidated checkpoint at each save, two experts.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, write_skill_dataset, write_xvla_base

FAST = [
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--wandb.enable=false",
    "--num_workers=0",
    "--batch_size=4",
    "--steps=40",
    "--save_freq=20",
    "--log_freq=20",
]
TINY = [
    "--policy.lora_rank=4",
    "--policy.n_basis=4",
    "--policy.grad_max_batches=8",
    "--policy.optimizer_lr=1e-3",
    "--policy.scheduler_warmup_steps=0",
]


def run(*args: str) -> None:
    print("$", shlex.join(args), flush=True)
    subprocess.run(args, check=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path("outputs/two_skills"))
    work = parser.parse_args().workdir
    if (work / "out").exists():
        sys.exit(f"{work / 'out'} exists; remove it or pass another --workdir")
    base = work / "base"
    if not (base / "model.safetensors").exists():
        write_xvla_base(build_tiny_xvla(work), base)
    for skill in ("flip", "pick"):
        if not (work / "data" / skill / "meta").exists():
            write_skill_dataset(work / "data" / skill, skill)
    train = [sys.executable, "-m", "lerobot.scripts.lerobot_train"]
    data = {s: [f"--dataset.repo_id=orthoskill/{s}", f"--dataset.root={work / 'data' / s}"] for s in ("flip", "pick")}
    run(
        *train,
        "--policy.type=orthoskill",
        f"--policy.base_path={base}",
        "--policy.skill=flip",
        *TINY,
        *data["flip"],
        f"--output_dir={work / 'out' / 'flip'}",
        *FAST,
    )
    run(
        *train,
        f"--policy.path={work / 'out/flip/checkpoints/last/pretrained_model'}",
        "--policy.skill=pick",
        *data["pick"],
        f"--output_dir={work / 'out' / 'pick'}",
        *FAST,
    )
    run(
        sys.executable,
        "-m",
        "lerobot_policy_orthoskill.cli",
        "info",
        str(work / "out/pick/checkpoints/last/pretrained_model"),
    )


if __name__ == "__main__":
    main()
