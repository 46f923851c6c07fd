"""A policy-only install (the wheel, or ``pip install -e .``, no extras) imports the plugin, is discovered by
``lerobot-train`` and trains a stage on a tiny offline base, without MuJoCo, gymnasium-robotics, rerun or matplotlib.

    python tests/policy_only.py <workdir>            # CI: in a venv with the built wheel only, no extras
    python tests/policy_only.py <workdir> --block    # tests: hide the sim packages from this process

Runs LeRobot's own ``lerobot-train`` main in this process, so ``--block`` covers everything it imports.
"""

from __future__ import annotations

import argparse
import importlib.abc
import importlib.util
import sys
from pathlib import Path

SIM_PACKAGES = ("mujoco", "gymnasium_robotics", "rerun", "matplotlib")


class _HideSimPackages(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in SIM_PACKAGES:
            raise ModuleNotFoundError(f"No module named {name!r} (hidden: policy-only check)", name=name)
        return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workdir", type=Path)
    parser.add_argument(
        "--block", action="store_true", help="hide the sim packages instead of requiring a venv without them"
    )
    args = parser.parse_args()
    if args.block:
        sys.meta_path.insert(0, _HideSimPackages())
    else:
        present = [name for name in SIM_PACKAGES if importlib.util.find_spec(name) is not None]
        if present:
            raise SystemExit(f"this check needs a venv without the [sim] extra, but {present} are installed")

    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, write_skill_dataset, write_xvla_base

    work = args.workdir
    write_xvla_base(build_tiny_xvla(work), work / "base")
    write_skill_dataset(work / "data" / "flip", "flip", episodes=2, frames=12)

    from lerobot.scripts import lerobot_train

    out = work / "out"
    sys.argv = [
        "lerobot-train",
        "--policy.type=orthoskill",
        f"--policy.base_path={work / 'base'}",
        "--policy.skill=flip",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.lora_rank=2",
        "--policy.n_basis=2",
        "--policy.grad_max_batches=2",
        "--dataset.repo_id=orthoskill/flip",
        f"--dataset.root={work / 'data' / 'flip'}",
        f"--output_dir={out}",
        "--steps=3",
        "--save_freq=3",
        "--batch_size=2",
        "--num_workers=0",
        "--log_freq=100",
        "--wandb.enable=false",
    ]
    lerobot_train.main()

    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    policy = OrthoSkillPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    loaded = [name for name in SIM_PACKAGES if name in sys.modules]
    if loaded:
        raise SystemExit(f"the policy path imported {loaded}")
    print(f"policy-only OK: trained skill {policy.adapter.skills[-1].name!r} without {', '.join(SIM_PACKAGES)}")


if __name__ == "__main__":
    main()
