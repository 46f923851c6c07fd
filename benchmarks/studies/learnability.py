"""Learnability study: sim success against training steps for each bundled skill, learned alone or jointly.

    MUJOCO_GL=egl python -m orthoskill_bench.studies.learnability --experiments press_full_warm pick_full_warm
    MUJOCO_GL=egl python -m orthoskill_bench.studies.learnability --warm-base   # the warm base on its own warm-up tasks
    MUJOCO_GL=egl python -m orthoskill_bench.studies.learnability --report      # curves.png + summary.md from the JSONs

Every experiment is one plain ``lerobot-train`` run from orthoskill-bench's own pieces (its demos and warm base,
cached under ``--workdir``, the benchmark's default): full fine-tuning, LoRA at the benchmark's rank on the layers
orthoskill adapts, or the orthoskill policy itself, from the warm base or from the same X-VLA's random init.
The run saves a checkpoint every ``eval_every`` steps, and each is evaluated through the benchmark's own
``sim_success`` (LeRobot's ``eval_policy`` on the bundled env) over ``--rollouts`` seeds from 100000 on, disjoint
from the demos' seeds, with a 95 % Wilson interval. Results go to ``<out>/<experiment>.json`` (default
``docs/results/learnability/``); a finished checkpoint's evaluation is cached there, so a rerun only adds what is
missing. ``--threads`` (default 1) is the torch thread count of the training process and of the evaluation:
run two experiments side by side with one thread each on two cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

from orthoskill_bench.common import write_json

ALL_SKILLS = ("flip", "pick", "push", "press")

#: name -> recipe. ``skill`` is one skill or "joint" (all four skills' demos at once, evaluated on each);
#: ``mode`` "full" (every parameter), "lora" (LeRobot's PEFT LoRA at the bench's rank on orthoskill's layers) or
#: "orthoskill" (the plugin's first stage); ``init`` "warm" (the bench's warm base) or "random" (its random init);
#: ``bench`` overrides orthoskill-bench settings (demos, image size, batch, lr, …; they key the cached data/base);
#: ``policy`` adds ``--policy.<field>=<value>`` arguments to the run.
EXPERIMENTS: dict[str, dict[str, Any]] = {}


def _add(
    name: str,
    skill: str,
    mode: str = "full",
    init: str = "warm",
    steps: int = 3000,
    eval_every: int = 1000,
    bench: dict | None = None,
    policy: dict | None = None,
) -> None:
    EXPERIMENTS[name] = {
        "skill": skill,
        "mode": mode,
        "init": init,
        "steps": steps,
        "eval_every": eval_every,
        "bench": bench or {},
        "policy": policy or {},
    }


# Every setting the runs depend on is pinned here (not taken from a preset, which may change). One axis at a time
# around a reference: 50 demos, batch 16, lr 1e-3, 32×32 images, chunk 10 / 5 executed, LoRA rank 8, full
# initial-state ranges, and a weak warm base (reach + touch, 16 demos each, 500 steps).
PINNED = {
    "episodes": 50,
    "heldout_episodes": 3,
    "batch_size": 16,
    "image_size": 32,
    "chunk_size": 10,
    "n_action_steps": 5,
    "lora_rank": 8,
    "warmup_lr": 1e-3,
    "obs_type": "pixels_agent_pos_objects",
    "action_noise": 0.0,
}
WEAK_BASE = {
    **PINNED,
    "lr": 1e-3,
    "spread": 1.0,
    "warmup_tasks": ["reach", "touch"],
    "warmup_episodes": 16,
    "warmup_steps": 500,
}
# the strong warm base: every warm-up task (reach, touch, lift, tap), 50 demos each, 3000 steps
STRONG_BASE = {
    **WEAK_BASE,
    "warmup_tasks": ["reach", "touch", "lift", "tap"],
    "warmup_episodes": 50,
    "warmup_steps": 3000,
}
NARROW = {**STRONG_BASE, "lr": 3e-3, "spread": 0.5}  # half-width initial-state ranges

for _skill in ALL_SKILLS:
    _add(f"{_skill}_full_warm", _skill, bench=WEAK_BASE)
    _add(f"{_skill}_lora_warm", _skill, mode="lora", bench=WEAK_BASE)
    _add(f"{_skill}_full_random", _skill, init="random", bench=WEAK_BASE)
_add("joint_full_warm", "joint", steps=8000, eval_every=2000, bench=WEAK_BASE)
_add("joint_lora_warm", "joint", mode="lora", steps=8000, eval_every=2000, bench=WEAK_BASE)
_add("pick_full_warm_lr3e-3", "pick", bench={**WEAK_BASE, "lr": 3e-3})
_add("pick_full_warm_demos100", "pick", bench={**WEAK_BASE, "episodes": 100})
_add("pick_full_warm_batch32", "pick", bench={**WEAK_BASE, "batch_size": 32})
_add("pick_full_warm_chunk20", "pick", bench={**WEAK_BASE, "chunk_size": 20, "n_action_steps": 10})
_add("pick_full_strongbase", "pick", bench=STRONG_BASE)
_add("pick_lora_strongbase", "pick", mode="lora", bench=STRONG_BASE)
# the default's stage recipe: one short LoRA stage (its own cosine schedule) per skill from the strong warm base
for _skill in ALL_SKILLS:
    _add(
        f"{_skill}_lora600_strongbase_lr3e-3",
        _skill,
        mode="lora",
        steps=600,
        eval_every=600,
        bench={**STRONG_BASE, "lr": 3e-3},
    )
    _add(f"{_skill}_lora600_narrow", _skill, mode="lora", steps=600, eval_every=600, bench=NARROW)
    _add(f"{_skill}_lora1200_narrow", _skill, mode="lora", steps=1200, eval_every=400, bench=NARROW)
    _add(f"{_skill}_full1200_narrow", _skill, mode="full", steps=1200, eval_every=400, bench=NARROW)
    _add(
        f"{_skill}_lora16_1200_narrow",
        _skill,
        mode="lora",
        steps=1200,
        eval_every=400,
        bench={**NARROW, "lora_rank": 16},
    )


# second pass, on the default's half-width layouts (spread 0.5; narrower is infeasible for pick and press, whose two
# objects must stay 20 / 15 cm apart): LoRA learning rate 1e-2 (X-VLA's optimizer gives the VLM 0.1× of it) and
# rank 16, with checkpoints every 200 steps
for _skill in ALL_SKILLS:
    _add(
        f"{_skill}_lora600_narrow_lr1e-2", _skill, mode="lora", steps=600, eval_every=200, bench={**NARROW, "lr": 1e-2}
    )
    _add(
        f"{_skill}_lora16_600_narrow_lr1e-2",
        _skill,
        mode="lora",
        steps=600,
        eval_every=200,
        bench={**NARROW, "lr": 1e-2, "lora_rank": 16},
    )

# third pass: is the stage's number of optimizer steps the limit? The same LoRA stage run 5× longer (3000 steps),
# to set beside bc_ceiling.py's state MLP at the same step counts
for _skill in ("flip", "pick"):
    _add(
        f"{_skill}_lora3000_narrow_lr1e-2",
        _skill,
        mode="lora",
        steps=3000,
        eval_every=1000,
        bench={**NARROW, "lr": 1e-2},
    )
# noise-injected demos (DART): bc_ceiling.py's state MLP went from 32 % to 87 % on pick with 1 cm of noise
for _skill in ALL_SKILLS:
    _add(
        f"{_skill}_lora600_narrow_lr1e-2_dart0.01",
        _skill,
        mode="lora",
        steps=600,
        eval_every=200,
        bench={**NARROW, "lr": 1e-2, "action_noise": 0.01},
    )


def wilson(successes: int, n: int) -> tuple[float, float]:
    """95 % Wilson interval: the benchmark report's own."""
    from orthoskill_bench.report import wilson_interval

    return wilson_interval(successes, n)


def bench_config(spec: dict[str, Any], workdir: Path):
    from orthoskill_bench.config import BenchConfig

    return BenchConfig(preset="quick", workdir=workdir, **spec["bench"])


def train_args(spec: dict[str, Any], cfg, data, base: Path, init: Path, out: Path) -> list[str]:
    from orthoskill_bench.methods import METHODS
    from orthoskill_bench.train import adapted_layer_regex, common_args, stage_args

    dataset = data.joint if spec["skill"] == "joint" else data.train(spec["skill"])
    start = base if spec["init"] == "warm" else init
    args = [a for a in common_args(cfg, dataset, out, spec["steps"]) if not a.startswith("--save_freq=")]
    args.append(f"--save_freq={spec['eval_every']}")
    if spec["mode"] == "full":
        args.append(f"--policy.path={start}")
    elif spec["mode"] == "lora":
        args += stage_args(cfg, METHODS["seqlora"], spec["skill"], None, start, adapted_layer_regex(start))
    elif spec["mode"] == "orthoskill":
        args += stage_args(cfg, METHODS["orthoskill"], spec["skill"], None, start, "")
    else:
        raise ValueError(f"unknown mode {spec['mode']!r}")
    args += [f"--policy.{k}={v}" for k, v in spec["policy"].items()]
    return args


def checkpoints(run: Path) -> list[tuple[int, Path]]:
    found = []
    for folder in (run / "checkpoints").iterdir():
        if folder.name.isdigit() and (folder / "pretrained_model" / "config.json").exists():
            found.append((int(folder.name), folder / "pretrained_model"))
    return sorted(found)


def run_experiment(name: str, workdir: Path, out: Path, rollouts: int, threads: int) -> dict[str, Any]:
    import torch

    from orthoskill_bench.data import prepare_data
    from orthoskill_bench.evaluate import sim_success
    from orthoskill_bench.run import prepare_base
    from orthoskill_bench.train import train_stage

    torch.set_num_threads(threads)
    spec = EXPERIMENTS[name]
    cfg = bench_config(spec, workdir)
    data = prepare_data(cfg)
    base = prepare_base(cfg, data)
    init = base.parents[4] / "init"  # <base folder>/warmup/run/checkpoints/last/pretrained_model -> <base folder>/init
    folder = workdir / "learnability" / name
    args = train_args(spec, cfg, data, base, init, folder / "run")
    record = train_stage(folder, args, threads)
    path = out / f"{name}.json"
    result = json.loads(path.read_text()) if path.exists() else {}
    if result.get("args") != args:
        result = {"experiment": name, "spec": spec, "args": args, "curve": {}}
    result.update(
        {
            "train_seconds": record["seconds"],
            "threads": threads,
            "rollouts": rollouts,
            "machine": f"{platform.machine()}, {os.cpu_count()} CPU cores",
        }
    )
    skills = list(ALL_SKILLS) if spec["skill"] == "joint" else [spec["skill"]]
    for step, checkpoint in checkpoints(folder / "run"):
        point = result["curve"].setdefault(str(step), {})
        for skill in skills:
            if skill in point and point[skill]["rollouts"] == rollouts:
                continue
            started = time.perf_counter()
            sim = sim_success(
                checkpoint,
                skill,
                image_size=cfg.image_size,
                obs_type=cfg.obs_type,
                rollouts=rollouts,
                start_seed=cfg.eval_seed,
                device=cfg.device,
                spread=cfg.spread,
            )
            wins = sum(sim["successes"])
            point[skill] = {
                "success_rate": wins / rollouts,
                "successes": wins,
                "rollouts": rollouts,
                "ci95": wilson(wins, rollouts),
                "eval_seconds": time.perf_counter() - started,
            }
            print(f"{name} step {step} {skill}: {wins}/{rollouts}", flush=True)
            write_json(path, result)
    write_json(path, result)
    return result


def warm_base_check(workdir: Path, out: Path, rollouts: int, threads: int) -> dict[str, Any]:
    """The strong warm base (the default's) on its own warm-up tasks, full ranges: does the base know the
    motions it was warmed up on? Writes ``<out>/warm_base_tasks.json``."""
    import torch

    from orthoskill_bench.data import prepare_data
    from orthoskill_bench.evaluate import sim_success
    from orthoskill_bench.run import prepare_base

    torch.set_num_threads(threads)
    cfg = bench_config({"bench": STRONG_BASE}, workdir)
    base = prepare_base(cfg, prepare_data(cfg, part="warmup"))
    result = {"base": str(base), "rollouts": rollouts, "threads": threads, "tasks": {}}
    for task in cfg.warmup_tasks:
        sim = sim_success(
            base,
            task,
            image_size=cfg.image_size,
            obs_type=cfg.obs_type,
            rollouts=rollouts,
            start_seed=cfg.eval_seed,
            device=cfg.device,
        )
        wins = sum(sim["successes"])
        result["tasks"][task] = {"successes": wins, "rollouts": rollouts, "ci95": wilson(wins, rollouts)}
        print(f"warm base on {task}: {wins}/{rollouts}", flush=True)
    write_json(out / "warm_base_tasks.json", result)
    return result


def report(out: Path) -> None:
    """curves.png and summary.md from every experiment JSON under ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = [r for r in (json.loads(p.read_text()) for p in sorted(out.glob("*.json"))) if "spec" in r]
    if not results:
        raise SystemExit(f"no experiment results under {out}: run some experiments first")
    panels = ["joint", *ALL_SKILLS]
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 3.6), sharey=True)
    lines = [
        "# Learnability study",
        "",
        "Sim success (95 % Wilson interval) against lerobot-train steps; "
        "command: `MUJOCO_GL=egl python -m orthoskill_bench.studies.learnability --experiments <name>`, "
        "then `--report`.",
        "",
        "| experiment | skill | mode | init | settings | train s | " + " | ".join(ALL_SKILLS) + " |",
        "|---|---|---|---|---|---|" + "---|" * len(ALL_SKILLS),
    ]
    for r in results:
        spec = r["spec"]
        steps = sorted(int(s) for s in r["curve"])
        for skill in ALL_SKILLS if spec["skill"] == "joint" else [spec["skill"]]:
            xs = [s for s in steps if skill in r["curve"][str(s)]]
            if not xs:
                continue
            ys = [r["curve"][str(s)][skill]["success_rate"] for s in xs]
            ax = axes[panels.index("joint" if spec["skill"] == "joint" else skill)]
            label = r["experiment"] + (f" ({skill})" if spec["skill"] == "joint" else "")
            ax.plot(xs, ys, marker="o", label=label)
        last = r["curve"][str(steps[-1])] if steps else {}
        cells = []
        for skill in ALL_SKILLS:
            c = last.get(skill)
            cells.append(
                "—" if c is None else f"{c['successes']}/{c['rollouts']} [{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]"
            )
        settings = ", ".join(f"{k}={v}" for k, v in {**spec["bench"], **spec["policy"]}.items())
        lines.append(
            f"| {r['experiment']} | {spec['skill']} | {spec['mode']} | {spec['init']} | {settings}, "
            f"{steps[-1] if steps else 0} steps | {r['train_seconds']:.0f} | " + " | ".join(cells) + " |"
        )
    for ax, panel in zip(axes, panels, strict=True):
        ax.set_title(panel)
        ax.set_xlabel("lerobot-train steps")
        ax.axhline(0.8, color="grey", linestyle=":", linewidth=1)
        ax.set_ylim(-0.02, 1.02)
        if ax.lines:
            ax.legend(fontsize=6)
    axes[0].set_ylabel("sim success")
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=120)
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'curves.png'} and {out / 'summary.md'}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--experiments", nargs="*", default=[], help=f"any of: {', '.join(EXPERIMENTS)}")
    parser.add_argument("--workdir", type=Path, default=Path("outputs/orthoskill-bench"))
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).resolve().parents[2] / "docs" / "results" / "learnability"
    )
    parser.add_argument("--rollouts", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--warm-base", action="store_true", help="evaluate the warm base on its warm-up tasks")
    parser.add_argument("--report", action="store_true", help="write curves.png and summary.md from the results")
    args = parser.parse_args()
    unknown = [e for e in args.experiments if e not in EXPERIMENTS]
    if unknown:
        parser.error(f"unknown experiments {unknown}; available: {', '.join(EXPERIMENTS)}")
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    workdir = args.workdir.resolve()
    for name in args.experiments:
        run_experiment(name, workdir, args.out, args.rollouts, args.threads)
    if args.warm_base:
        warm_base_check(workdir, args.out, args.rollouts, args.threads)
    if args.report:
        report(args.out)


if __name__ == "__main__":
    main()
