"""One stage = one ``lerobot-train`` run with exactly the arguments a user types (see :mod:`.methods`), through the
bench's launcher (:mod:`.lerobot_train_compat`: LeRobot's own main with two LeRobot 0.6.1 fixes).

A stage's folder holds lerobot-train's ``--output_dir`` and, once the run finished, ``stage.json``. A stage
without it (a killed run) is started again from scratch: stages are short, and LeRobot's own ``--resume``
is exercised by the plugin's tests instead.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .common import dump_json
from .config import BenchConfig
from .data import IMAGE_DATASET_BACKEND
from .keys import changed_fields
from .methods import Method

logger = logging.getLogger(__name__)

# Every stage runs LeRobot's own lerobot-train main through the bench's launcher, which applies two LeRobot 0.6.1
# fixes: non-LoRA PEFT configs and the column-select frame reads (see lerobot_train_compat).
LEROBOT_TRAIN = [sys.executable, "-m", "orthoskill_bench.lerobot_train_compat"]
# EWC / O-LoRA stages: the same launcher plus the method's penalty (see regularizers).
LEROBOT_TRAIN_REGULARIZED = [sys.executable, "-m", "orthoskill_bench.regularizers"]
PROCESSOR_FILES = ("policy_preprocessor", "policy_postprocessor")


class StageFailed(RuntimeError):
    pass


def last_checkpoint(output_dir: Path) -> Path:
    return output_dir / "checkpoints" / "last" / "pretrained_model"


def adapted_layer_regex(base: Path) -> str:
    """The layers orthoskill adapts on this base (VLM + ActionHead, both dims ≥ hidden), as one regex for
    ``--peft.target_modules``, so the LoRA baselines adapt exactly the same layers."""
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    from lerobot_orthoskill.roles import discover_layers
    from lerobot_policy_orthoskill.role_maps import resolve_roles

    policy = XVLAPolicy.from_pretrained(base)
    role_map, min_dim = resolve_roles("xvla", policy)
    names = [layer.name for layer in discover_layers(policy, role_map, min_dim=min_dim)]
    return "^(" + "|".join(n.replace(".", r"\.") for n in names) + ")$"


def velocity_decoder() -> str:
    """The X-VLA module the peft baselines train in full (``--peft.full_training_modules``, peft's
    ``modules_to_save``): the final velocity decoder, the module orthoskill's MoE gives each skill an expert of.

    It is a ``DomainAwareLinear``, not an ``nn.Linear``, so peft cannot put LoRA on it; left frozen, a skill whose
    actions the warm base's decoder cannot express is never learned (``slide_right``: 0/20 with LoRA alone,
    20/20 with the decoder trained too; ``docs/results/learnability/``). Only the frozen-decoder variants of the
    plugin (KeepLoRA, Separated-Frozen) keep it frozen, as their definition says."""
    from lerobot_policy_orthoskill.role_maps import BUILTIN_ROLES

    return BUILTIN_ROLES["xvla"].role_map.decoder


def common_args(
    cfg: BenchConfig, dataset: tuple[str, Path], output_dir: Path, steps: int, lr: float | None = None
) -> list[str]:
    repo_id, root = dataset
    lr = cfg.lr if lr is None else lr
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        f"--dataset.video_backend={IMAGE_DATASET_BACKEND}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={cfg.batch_size}",
        f"--seed={cfg.seed}",
        f"--num_workers={cfg.num_workers}",
        f"--save_freq={steps}",
        f"--log_freq={max(1, steps // 5)}",
        "--wandb.enable=false",
        f"--policy.device={cfg.device}",
        "--policy.push_to_hub=false",
        f"--policy.optimizer_lr={lr}",
        f"--policy.scheduler_warmup_steps={max(1, steps // 10)}",
        f"--policy.scheduler_decay_steps={steps}",
    ]


def recipe_args(method: Method) -> list[str]:
    """An orthoskill method's recipe flags: none for the plugin's default recipe, else its thresholds, decoder and
    further flags."""
    if method.default_recipe:
        return list(method.args)
    flags = [f"--policy.{name}={getattr(method, name)}" for name in ("eps_vlm", "eps_head", "decoder")]
    return [flag for flag in flags if not flag.endswith("=None")] + list(method.args)


def stage_args(
    cfg: BenchConfig, method: Method, skill: str, previous: Path | None, base: Path, targets: str
) -> list[str]:
    """The method's own arguments for one stage (``previous``: the last stage's checkpoint, or None)."""
    if method.family == "orthoskill":
        if previous is None:
            return [
                "--policy.type=orthoskill",
                f"--policy.base_path={base}",
                f"--policy.skill={skill}",
                f"--policy.lora_rank={cfg.lora_rank}",
                f"--policy.n_basis={cfg.n_basis}",
                *recipe_args(method),
                f"--policy.grad_max_batches={cfg.grad_max_batches}",
                f"--policy.grad_batch_size={cfg.grad_batch_size}",
                f"--policy.grad_seed={cfg.seed}",
            ]
        return [f"--policy.path={previous}", f"--policy.skill={skill}"]
    peft = [
        f"--peft.method_type={method.peft_type}",
        f"--peft.target_modules={targets}",
        f'--peft.full_training_modules=["{velocity_decoder()}"]',
    ]
    if method.peft_type == "LORA":
        peft += [f"--peft.r={cfg.lora_rank}", f"--peft.lora_alpha={cfg.lora_rank}"]
    return [f"--policy.path={previous or base}", *peft]


def run_lerobot_train(
    args: list[str], log: Path, threads: int | None = None, extra_env: dict[str, str] | None = None
) -> str:
    """Run one lerobot-train stage; returns the entry module that ran it."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1", "WANDB_MODE": "disabled", **(extra_env or {})}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    command = LEROBOT_TRAIN_REGULARIZED if extra_env else LEROBOT_TRAIN
    with log.open("w") as out:
        result = subprocess.run([*command, *args], stdout=out, stderr=subprocess.STDOUT, env=env, check=False)
    if result.returncode != 0:
        tail = log.read_text()[-4000:]
        raise StageFailed(f"lerobot-train failed ({result.returncode}); log {log}:\n{tail}")
    return command[-1]


def train_stage(
    folder: Path,
    args: list[str],
    threads: int | None = None,
    extra_env: dict[str, str] | None = None,
    key: dict[str, Any] | Callable[[], dict[str, Any]] | None = None,
) -> dict:
    """Run one stage into ``folder`` unless it already finished under the same ``key`` (:mod:`.keys`; None: any
    finished run is reused); returns its ``stage.json`` with ``reused`` set for this run. A finished run under
    another key is trained again, and the log names the fields that changed. ``key`` may be a function that computes
    it (called only when a finished run is there to compare, and after a new run: its inputs exist by then)."""
    marker = folder / "stage.json"
    if marker.exists():
        record = json.loads(marker.read_text())
        if key is None or record.get("committed_base"):  # (an installed base passed its own checks)
            return {**record, "reused": True}
        key = key() if callable(key) else key
        if record.get("key") == key:
            return {**record, "reused": True}
        logger.warning(
            "orthoskill-bench: %s is trained again: its inputs changed (%s)",
            folder,
            ", ".join(changed_fields(record.get("key"), key)[:8]),
        )
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    started = time.perf_counter()
    entry = run_lerobot_train(args, folder / "train.log", threads, extra_env)
    record = {
        "entry": entry,
        "args": args,
        "env": extra_env or {},
        "seconds": time.perf_counter() - started,
        "checkpoint": str(last_checkpoint(folder / "run")),
    }
    if key is not None:
        record["key"] = key() if callable(key) else key
    dump_json(marker, record)
    return {**record, "reused": False}


def merge_peft_checkpoint(checkpoint: Path, out: Path) -> Path:
    """IncLoRA between skills: fold the adapter into the weights and save a plain LeRobot policy folder
    (weights, config, processors) that the next stage starts a fresh adapter from."""
    if (out / "config.json").exists():
        return out
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class
    from peft import PeftConfig, PeftModel

    adapter_cfg = PeftConfig.from_pretrained(checkpoint)
    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    base = get_policy_class(cfg.type).from_pretrained(adapter_cfg.base_model_name_or_path)
    merged = PeftModel.from_pretrained(base, checkpoint).merge_and_unload()
    merged.config.use_peft = False
    merged.config.pretrained_path = None
    partial = out.with_name(f".{out.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    merged.save_pretrained(partial)
    for path in checkpoint.iterdir():
        if path.name.startswith(PROCESSOR_FILES):
            shutil.copy2(path, partial / path.name)
    partial.rename(out)
    return out
