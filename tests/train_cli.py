"""Run the real ``lerobot-train`` / ``lerobot-eval`` CLIs in a subprocess (offline, CPU) for the end-to-end tests.

``kind`` names the tiny base (:data:`orthoskill_bench.fixtures.bases.BASES`): pi0 and pi0.5 run through
``orthoskill_bench.fixtures.tiny_pi_cli``, which only shrinks their hard-coded sizes before LeRobot's own main."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

from safetensors.torch import load_file

from orthoskill_bench.fixtures.bases import lerobot_command

COMMON = [
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--num_workers=0",
    "--wandb.enable=false",
    "--batch_size=4",
    "--log_freq=100",
]
# Small, fast and decisive: enough lr that a few dozen steps visibly move the weights.
ORTHOSKILL = [
    "--policy.lora_rank=4",
    "--policy.n_basis=4",
    "--policy.grad_max_batches=6",
    "--policy.optimizer_lr=1e-3",
    "--policy.scheduler_warmup_steps=0",
]


def run_lerobot(
    command: str, *args: str, kind: str = "xvla", check: bool = True, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    result = subprocess.run(
        [*lerobot_command(kind, command), *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=600
    )
    if check and result.returncode != 0:
        raise AssertionError(f"lerobot-{command} failed ({result.returncode}):\n{result.stderr[-6000:]}")
    return result


def run_train(
    *args: str, kind: str = "xvla", check: bool = True, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    return run_lerobot("train", *COMMON, *args, kind=kind, check=check, cwd=cwd)


def run_exact_resume(*args: str, kind: str = "xvla") -> subprocess.CompletedProcess:
    """``lerobot-train`` with LeRobot's two resume gaps closed (``exact_resume_cli.py``), else as :func:`run_train`."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    runner = Path(__file__).with_name("exact_resume_cli.py")
    result = subprocess.run(
        [sys.executable, str(runner), kind, *COMMON, *args], capture_output=True, text=True, env=env, timeout=600
    )
    if result.returncode != 0:
        raise AssertionError(f"exact resume failed ({result.returncode}):\n{result.stderr[-6000:]}")
    return result


def dataset_args(root: Path, skill: str) -> list[str]:
    return [f"--dataset.repo_id=orthoskill/{skill}", f"--dataset.root={root / skill}"]


def last_checkpoint(output_dir: Path) -> Path:
    return output_dir / "checkpoints" / "last" / "pretrained_model"


def weights(checkpoint: Path) -> dict:
    return load_file(checkpoint / "model.safetensors")


def state(checkpoint: Path) -> dict:
    return json.loads((checkpoint / "orthoskill_state.json").read_text())


def copy_checkpoint_for_resume(source_run: Path, step: str, target_run: Path) -> Path:
    """What a run killed right after its ``step`` checkpoint leaves on disk."""
    (target_run / "checkpoints").mkdir(parents=True)
    shutil.copytree(source_run / "checkpoints" / step, target_run / "checkpoints" / step)
    (target_run / "checkpoints" / "last").symlink_to(step)
    return target_run / "checkpoints" / step / "pretrained_model" / "train_config.json"


def train_two_stages(
    base: Path, data: Path, out: Path, *steps: str, kind: str = "xvla"
) -> tuple[subprocess.CompletedProcess, ...]:
    """Stage 1 (flip, from ``base``) and stage 2 (pick, from stage 1's last checkpoint), as a user runs them."""
    stage1 = run_train(
        "--policy.type=orthoskill",
        f"--policy.base_path={base}",
        "--policy.skill=flip",
        *ORTHOSKILL,
        *dataset_args(data, "flip"),
        f"--output_dir={out / 'flip'}",
        *steps,
        kind=kind,
    )
    stage2 = run_train(
        f"--policy.path={last_checkpoint(out / 'flip')}",
        "--policy.skill=pick",
        *dataset_args(data, "pick"),
        f"--output_dir={out / 'pick'}",
        *steps,
        kind=kind,
    )
    return stage1, stage2
