"""A second skill that moves what the first held still: refused with the default statistics, learned with planned ones.

    python -m orthoskill_bench.studies.planned_stats --out benchmarks/results/planned_stats.json

The case a SmolVLA, pi0 or pi0.5 user hits first (issue 26), on a tiny random-init base with the bundled env's I/O,
through the real ``lerobot-train``: skill A drives action dimensions 0–6 and holds 7–14 at 0 (the fingers stay
open), skill B drives 7–14 (:func:`write_skills`). Runs, all at :data:`TRAIN`'s settings:

* ``default``: A with its own statistics, then B from it: refused before training (the error is recorded);
* ``planned``: A with ``--policy.stats_datasets=[A, B]``, then B from it (both skills' statistics, kept);
* ``planned_activation_bases``: the same with ``--policy.basis_source=activation`` (bases grown from the layers'
  inputs);
* ``b_alone_planned``: orthoskill on B from the base with the same planned statistics (B with nothing to keep);
* ``b_alone_own``: orthoskill on B from the base with B's own statistics (LeRobot's default for a first stage);
* ``plain``: LeRobot's plain full fine-tuning of the base on B (``--policy.path=<base>``).

Each B run saves every ``--every`` steps; :func:`action_mse` measures each checkpoint on A and B in the datasets'
own units, so checkpoints normalized with different statistics compare; for the planned runs also A's error with its
own expert forced (oracle routing) and the share of each skill's routing decisions that pick its own expert.
``tests/policies/test_stats_check.py`` runs the same scenario at 300 steps.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

from orthoskill_bench.common import write_json

#: The scenario's training settings: small and fast, with enough rank and lr that a tiny policy learns the skills.
TRAIN = [
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--num_workers=0",
    "--wandb.enable=false",
    "--batch_size=8",
    "--log_freq=50",
    "--policy.optimizer_lr=3e-3",
    "--policy.scheduler_warmup_steps=0",
]
ORTHOSKILL = ["--policy.lora_rank=32", "--policy.grad_max_batches=8"]
#: skill name -> (synthetic skill of ``write_skill_dataset``, the action dimensions it drives)
SKILLS = {"skill_a": ("flip", range(0, 7)), "skill_b": ("pick", range(7, 15))}


def write_skills(data: Path) -> None:
    """The two skills' datasets under ``data/<skill>`` (8 episodes of 20 frames, a nearly linear state→action map)."""
    from lerobot_orthoskill_envs import spec
    from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

    for name, (skill, dims) in SKILLS.items():
        write_skill_dataset(
            data / name,
            skill,
            repo_id=f"orthoskill/{name}",
            episodes=8,
            frames=20,
            state_dim=spec.STATE_DIM,
            action_dim=spec.ACTION_DIM,
            cameras=spec.CAMERAS,
            action_dims=dims,
            mixing_scale=0.1,
        )


def dataset_args(data: Path, name: str) -> list[str]:
    return [f"--dataset.repo_id=orthoskill/{name}", f"--dataset.root={data / name}"]


def action_mse(
    checkpoint: Path, dataset_root: Path, repo_id: str, kind: str, frames: int = 32, expert: int | None = None
) -> float:
    """How well a saved checkpoint (orthoskill or a plain LeRobot policy) reproduces a dataset's actions, in the
    dataset's own units: ``frames`` evenly spaced frames through the checkpoint's saved preprocessor,
    ``predict_action_chunk`` (the same noise for every checkpoint: seeded per frame), the saved postprocessor, and the
    mean squared error of the chunk's first action against the recorded one. ``expert``: an orthoskill checkpoint's
    decoder expert to use instead of the router (oracle routing)."""
    return _rollout(checkpoint, dataset_root, repo_id, kind, frames, expert)[0]


def routed_share(checkpoint: Path, dataset_root: Path, repo_id: str, kind: str, expert: int, frames: int = 32) -> float:
    """The share of an orthoskill checkpoint's routing decisions on the dataset's frames that pick ``expert``."""
    return _rollout(checkpoint, dataset_root, repo_id, kind, frames, None, expert)[1]


def _rollout(checkpoint, dataset_root, repo_id, kind, frames, expert, count=None) -> tuple[float, float | None]:
    import contextlib

    import torch
    from lerobot.configs import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    import lerobot_policy_orthoskill  # noqa: F401  (registers the orthoskill policy type)
    from orthoskill_bench.fixtures.bases import building

    with building(kind):
        config = PreTrainedConfig.from_pretrained(checkpoint)
        policy = get_policy_class(config.type).from_pretrained(checkpoint, config=config)
        policy.eval()
        pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
        dataset = LeRobotDataset(repo_id, root=dataset_root, video_backend="pyav")
        errors, picked, decisions = [], 0, 0
        decoder = getattr(getattr(policy, "adapter", None), "decoder", None)
        for number, index in enumerate(torch.linspace(0, len(dataset) - 1, frames).long().tolist()):
            item = dataset[index]
            target = item.pop("action")
            batch = {k: (v.unsqueeze(0) if torch.is_tensor(v) else [v]) for k, v in item.items()}
            for key in dataset.meta.camera_keys:  # as lerobot-train does before its preprocessor
                if batch[key].dtype == torch.uint8:
                    batch[key] = batch[key].float() / 255.0
            torch.manual_seed(number)
            routed = decoder.oracle(expert) if expert is not None else contextlib.nullcontext()
            recorded = decoder.record_routing() if count is not None else contextlib.nullcontext([])
            with torch.no_grad(), routed, recorded as log:
                action = post(policy.predict_action_chunk(pre(batch))[:, 0])
            for decision in log:
                picked += int((decision.experts == count).sum())
                decisions += decision.experts.numel()
            errors.append(((action.reshape(-1).cpu() - target.reshape(-1)) ** 2).mean())
        return float(torch.stack(errors).mean()), (picked / decisions if decisions else None)


def zero_level(data: Path, name: str) -> float:
    """The action MSE of predicting 0 on ``name``'s frames: what B gets when its dimensions are scaled by a kept std
    of 0 (the unnormalizer multiplies them by ~1e-8)."""
    import numpy as np

    stats = json.loads((data / name / "meta" / "stats.json").read_text())["action"]
    return float(np.mean(np.square(stats["mean"]) + np.square(stats["std"])))


def _train(kind: str, *args: str, log: Path, check: bool = True) -> subprocess.CompletedProcess:
    from orthoskill_bench.fixtures.bases import lerobot_command

    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1"}
    done = subprocess.run([*lerobot_command(kind, "train"), *TRAIN, *args], capture_output=True, text=True, env=env)
    log.write_text(done.stdout + done.stderr)
    if check and done.returncode != 0:
        raise RuntimeError(f"lerobot-train ({kind}) failed; its log: {log}")
    return done


def measure(kind: str, workdir: Path, steps: int, every: int) -> dict:
    from orthoskill_bench.fixtures.bases import write_tiny_base

    base = write_tiny_base(kind, workdir)
    data = workdir / "data"
    write_skills(data)
    first = ["--policy.type=orthoskill", f"--policy.base_path={base}", *ORTHOSKILL]
    planned = f"--policy.stats_datasets=[{data / 'skill_a'},{data / 'skill_b'}]"
    out = workdir / "out"

    def last(run: str) -> Path:
        return out / run / "checkpoints" / "last" / "pretrained_model"

    _train(kind, *first, "--policy.skill=skill_a", *dataset_args(data, "skill_a"), f"--output_dir={out / 'a'}",
           "--steps=10", log=workdir / "a.log")  # fmt: skip
    refused = _train(
        kind, f"--policy.path={last('a')}", "--policy.skill=skill_b", *dataset_args(data, "skill_b"),
        f"--output_dir={out / 'b_refused'}", f"--steps={steps}", log=workdir / "b_refused.log", check=False,
    )  # fmt: skip
    error = refused.stderr[refused.stderr.rfind("DatasetStatisticsError") :].strip()
    for run, extra in (("planned_a", []), ("planned_a_activation_bases", ["--policy.basis_source=activation"])):
        _train(kind, *first, *extra, "--policy.skill=skill_a", planned, *dataset_args(data, "skill_a"),
               f"--output_dir={out / run}", f"--steps={steps}", log=workdir / f"{run}.log")  # fmt: skip
    saves = [f"--steps={steps}", f"--save_freq={every}"]
    b_runs = {
        "planned": [f"--policy.path={last('planned_a')}", "--policy.skill=skill_b"],
        "planned_activation_bases": [f"--policy.path={last('planned_a_activation_bases')}", "--policy.skill=skill_b"],
        "b_alone_planned": [*first, "--policy.skill=skill_b", planned],
        "b_alone_own": [*first, "--policy.skill=skill_b"],
        "plain": [f"--policy.path={base}"],
    }
    for run, args in b_runs.items():
        _train(kind, *args, *dataset_args(data, "skill_b"), f"--output_dir={out / run}", *saves,
               log=workdir / f"{run}.log")  # fmt: skip
    curves = {}
    for run in b_runs:
        curves[run] = {}
        for step in range(every, steps + 1, every):
            checkpoint = out / run / "checkpoints" / f"{step:06d}" / "pretrained_model"
            curves[run][step] = {
                name: action_mse(checkpoint, data / name, f"orthoskill/{name}", kind) for name in SKILLS
            }
            if run.startswith("planned"):  # is A's error the router's (frames sent to B's expert) or the features'?
                a, b = (data / name for name in SKILLS)
                curves[run][step] |= {
                    "skill_a_oracle_expert": action_mse(checkpoint, a, "orthoskill/skill_a", kind, expert=0),
                    "skill_a_routed_to_its_expert": routed_share(checkpoint, a, "orthoskill/skill_a", kind, 0),
                    "skill_b_routed_to_its_expert": routed_share(checkpoint, b, "orthoskill/skill_b", kind, 1),
                }
        print(kind, run, json.dumps(curves[run]), flush=True)
    return {
        "default_stage_b": {"refused": refused.returncode != 0, "error": error[:2000]},
        "a_after_stage_a": {
            run: action_mse(last(run), data / "skill_a", "orthoskill/skill_a", kind)
            for run in ("planned_a", "planned_a_activation_bases")
        },
        "b_zero_level": zero_level(data, "skill_b"),
        "action_mse_by_step": curves,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/planned_stats.json"))
    parser.add_argument("--bases", nargs="+", default=["smolvla"], choices=["smolvla", "pi0", "pi05"])
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--every", type=int, default=300)
    args = parser.parse_args(argv)
    import torch

    results = {}
    with tempfile.TemporaryDirectory(prefix="planned_stats_") as tmp:
        for kind in args.bases:
            workdir = Path(tmp) / kind
            workdir.mkdir()
            results[kind] = measure(kind, workdir, args.steps, args.every)
    write_json(
        args.out,
        {
            "machine": {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads()},
            "python": platform.python_version(),
            "command": "python -m orthoskill_bench.studies.planned_stats "
            + " ".join(argv if argv is not None else sys.argv[1:]),
            "settings": {"train": TRAIN, "orthoskill": ORTHOSKILL, "steps": args.steps, "every": args.every},
            "results": results,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
