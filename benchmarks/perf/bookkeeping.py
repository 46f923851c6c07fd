"""Cost of OrthoSkill's between-skill bookkeeping (pre-skill G′ pass + SVDs for A, post-skill G_k pass + SVDs for the
subspace growth and the routing basis) as a fraction of the stage's training time, for orthoskill-bench's default
stage (quick preset, first skill of its ordering, from its warm base), run through the real ``lerobot-train``.

    MUJOCO_GL=egl python -m orthoskill_bench.perf.bookkeeping --out benchmarks/results/bookkeeping.json

The demos and the warm base come from orthoskill-bench's cache (``--workdir``, the benchmark's default; built if
missing). Each repetition runs the stage twice, back to back,: ``--policy.type=orthoskill`` (the policy times its own
passes and SVDs and its training loop, and writes them into the checkpoint's skill record) and LeRobot's plain LoRA
on the same layers, steps and data (SeqLoRA's stage), whose wall time is the no-bookkeeping reference. Then a
torch.profiler trace of the two passes, in this process, says where their time goes.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from orthoskill_bench.common import write_json


def stage_commands(
    workdir: Path, out: Path, steps: int | None, preset: str = "quick", device: str = "cpu"
) -> tuple[dict[str, list[str]], dict]:
    from orthoskill_bench.config import BenchConfig
    from orthoskill_bench.data import prepare_data
    from orthoskill_bench.methods import METHODS
    from orthoskill_bench.run import prepare_base
    from orthoskill_bench.train import adapted_layer_regex, common_args, stage_args

    cfg = BenchConfig(preset=preset, workdir=workdir, device=device)
    steps = steps or cfg.stage_steps
    data = prepare_data(cfg)
    base = prepare_base(cfg, data)
    skill = cfg.skills[0]
    targets = adapted_layer_regex(base)
    commands = {}
    for name in ("orthoskill", "seqlora"):
        commands[name] = [
            *common_args(cfg, data.train(skill), out / name, steps),
            *stage_args(cfg, METHODS[name], skill, None, base, targets),
        ]
    stage = {
        "skill": skill,
        "steps": steps,
        "default_steps": cfg.stage_steps,
        "batch_size": cfg.batch_size,
        "grad_max_batches": cfg.grad_max_batches,
        "grad_batch_size": 8,
        "base": str(base),
        "dataset": str(data.train(skill)[1]),
        "preset": preset,
        "device": device,
    }
    return commands, stage


def run_stage(args: list[str], out: Path) -> float:
    from orthoskill_bench.train import run_lerobot_train

    out.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    run_lerobot_train(args, out.with_suffix(".log"))
    return time.perf_counter() - started


def skill_timing(checkpoint: Path) -> dict:
    state = json.loads((checkpoint / "orthoskill_state.json").read_text())
    return state["stage"]["record"]["metadata"]


def profile_passes(stage: dict, top: int) -> dict:
    """torch.profiler over the pre- and post-skill passes of the same stage, in this process."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from torch.profiler import ProfilerActivity, profile

    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    root = Path(stage["dataset"])
    meta = LeRobotDatasetMetadata(f"orthoskill/{stage['skill']}_train", root=root)
    config = OrthoSkillConfig(
        base_path=stage["base"],
        skill=stage["skill"],
        lora_rank=8,
        n_basis=3,
        grad_max_batches=stage["grad_max_batches"],
        device=stage["device"],
    )
    cuda = stage["device"].startswith("cuda")
    with profile(activities=[ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])) as prof:
        policy = OrthoSkillPolicy(config, dataset_meta=meta)  # the pre-skill pass + A's SVDs
        policy._version += 1  # as after a training step: the save-time consolidation runs its pass
        policy.consolidation()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    ranges = {e.key: e.cpu_time_total / 1e6 for e in events if e.key.startswith("orthoskill.")}
    ops = sorted((e for e in events if not e.key.startswith("orthoskill.")), key=lambda e: -e.self_cpu_time_total)
    return {
        "named_ranges_s": ranges,
        "top_ops_by_self_cpu": [
            {
                "op": e.key,
                "self_cpu_s": e.self_cpu_time_total / 1e6,
                "share": e.self_cpu_time_total / total,
                "calls": e.count,
            }
            for e in ops[:top]
        ],
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path("outputs/orthoskill-bench"))
    parser.add_argument("--repeats", type=int, default=2)
    # the default preset's stage (400 steps) and shorter and longer ones: the bookkeeping is a fixed cost per stage
    # (it scales with grad_max_batches, not with steps), so its share shrinks as stages grow
    parser.add_argument("--stage-steps", type=int, nargs="*", default=[150, 400, 600, 3000])
    parser.add_argument("--long-repeats", type=int, default=1, help="repeats of stages over 1000 steps")
    parser.add_argument("--top", type=int, default=10)
    parser.add_argument("--preset", default="quick", help="the orthoskill-bench preset whose stage is timed")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--quick", action="store_true", help="the smoke preset's data, one 20-step stage, once")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/bookkeeping.json"))
    args = parser.parse_args(argv)
    if args.quick:
        args.preset, args.stage_steps, args.repeats = "smoke", [20], 1
    os.environ.setdefault("MUJOCO_GL", "egl")
    from orthoskill_bench.train import last_checkpoint

    runs, summaries = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for steps in args.stage_steps:
            runs_dir = Path(tmp) / "runs"
            commands, stage = stage_commands(args.workdir.resolve(), runs_dir, steps, args.preset, args.device)
            rows = []
            for repeat in range(args.repeats if stage["steps"] <= 1000 else args.long_repeats):
                row = {"steps": stage["steps"]}
                for name, command in commands.items():
                    out = Path(tmp) / f"{name}{stage['steps']}_{repeat}"
                    command = [
                        a if not a.startswith("--output_dir=") else f"--output_dir={out / 'run'}" for a in command
                    ]
                    row[f"{name}_stage_s"] = run_stage(command, out / "run")
                metadata = skill_timing(last_checkpoint(Path(tmp) / f"orthoskill{stage['steps']}_{repeat}" / "run"))
                timing = metadata["timing_s"]
                bookkeeping = sum(v for k, v in timing.items() if k != "training_loop")
                row.update(
                    {
                        "timing_s": timing,
                        "post_skill_passes": metadata["post_skill_passes"],
                        "bookkeeping_s": bookkeeping,
                        "fraction_of_training_loop": bookkeeping / timing["training_loop"],
                        "fraction_of_stage_wall": bookkeeping / row["orthoskill_stage_s"],
                        "stage_wall_ratio_vs_plain_lora": row["orthoskill_stage_s"] / row["seqlora_stage_s"],
                    }
                )
                rows.append(row)
                print(
                    f"{stage['steps']} steps, repeat {repeat}: bookkeeping {bookkeeping:.2f} s = "
                    f"{row['fraction_of_training_loop']:.1%} of the {timing['training_loop']:.1f} s training loop; "
                    f"stage {row['orthoskill_stage_s']:.1f} s vs plain LoRA {row['seqlora_stage_s']:.1f} s; "
                    + ", ".join(f"{k} {v:.2f} s" for k, v in timing.items())
                )
            runs += rows
            summaries[str(stage["steps"])] = {
                key: statistics.median(r[key] for r in rows)
                for key in (
                    "bookkeeping_s",
                    "fraction_of_training_loop",
                    "fraction_of_stage_wall",
                    "stage_wall_ratio_vs_plain_lora",
                )
            }
        profile = profile_passes(stage, args.top)
    for steps, summary in summaries.items():
        print(
            f"{steps} steps, median: bookkeeping {summary['bookkeeping_s']:.2f} s = "
            f"{summary['fraction_of_training_loop']:.1%} of the training loop, "
            f"{summary['fraction_of_stage_wall']:.1%} of the stage's wall time; "
            f"stage wall / plain LoRA stage {summary['stage_wall_ratio_vs_plain_lora']:.3f}"
        )
    print("profile of the passes (named ranges, s):", {k: round(v, 3) for k, v in profile["named_ranges_s"].items()})
    for op in profile["top_ops_by_self_cpu"]:
        print(f"  {op['op']:<55} {op['self_cpu_s']:.3f} s ({op['share']:.1%}, {op['calls']} calls)")
    payload = {
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "stage": {k: v for k, v in stage.items() if k not in ("base", "dataset", "steps")},
        "by_steps": summaries,
        "runs": runs,
        "profile": profile,
    }
    write_json(args.out, payload)


if __name__ == "__main__":
    main()
