"""``orthoskill-bench``: the continual-skill-learning benchmark on the bundled MuJoCo envs, end to end.

    MUJOCO_GL=egl orthoskill-bench                      # the quick preset (~50 min on 2 CPU cores)
    MUJOCO_GL=egl orthoskill-bench --preset=full        # every method, three orderings (GPU recommended)
    MUJOCO_GL=egl orthoskill-bench --methods='[orthoskill,seqlora]' --stage_steps=300 --workdir=/tmp/b

Writes ``<report_dir>/report.md``, ``results.json``, PNG plots and ``rollouts.rrd``; prints the main table.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from pathlib import Path

import draccus
import draccus.utils

from .config import BenchConfig


def honesty_notes(summary: dict) -> list[str]:
    """Plain statements the numbers support, computed (not typed) from the summary."""
    methods, notes = summary["methods"], []
    joint = methods.get("joint")
    if joint is not None:
        weakest = min(joint["per_skill_sr"], key=joint["per_skill_sr"].get)
        if joint["per_skill_sr"][weakest] < 0.8:
            notes.append(
                f"- The joint multi-task upper bound reaches {joint['final_sr']:.0%} sim success on average and "
                f"{joint['per_skill_sr'][weakest]:.0%} on {weakest}, below the 80 % on every skill this benchmark is "
                "sized for: with these demos and steps the base does not learn every skill to completion, so success "
                "rates near the bound cannot rank the methods on that skill. The held-out action-error matrices still "
                "measure what each method keeps and forgets."
            )
        else:
            notes.append(f"- The joint multi-task upper bound reaches ≥ 80 % sim success on every skill "
                         f"(lowest: {weakest} {joint['per_skill_sr'][weakest]:.0%}).")  # fmt: skip
    ours = methods.get("orthoskill")
    if ours is not None and "metrics" in ours:
        for name, other in methods.items():
            if name == "orthoskill" or "metrics" not in other:
                continue
            sr = ours["metrics"]["final_sr"]["mean"] - other["metrics"]["final_sr"]["mean"]
            mse = other["retention"]["final_fvu"]["mean"] - ours["retention"]["final_fvu"]["mean"]
            rise = other["retention"]["mean_increase"]["mean"] - ours["retention"]["mean_increase"]["mean"]
            # means of equal counts can differ in the last float bit: below 1e-9 is a tie
            verdict = lambda d, what: f"{'ties' if abs(d) < 1e-9 else 'beats' if d > 0 else 'does worse than'} it on {what}"
            (lo_a, hi_a), (lo_b, hi_b) = ours["final_sr_ci"]["ci95"], other["final_sr_ci"]["ci95"]
            separated = "outside" if lo_a > hi_b or lo_b > hi_a else "within"
            notes.append(f"- OrthoSkill vs {other['label']}: {verdict(sr, 'Final SR')} ({sr * 100:+.1f} points, "
                         f"{separated} the 95 % intervals), "
                         f"{verdict(mse, 'final held-out FVU')} ({-mse:+.4g}), {verdict(rise, 'forgetting of old skills (FVU rise)')} ({-rise:+.4g}).")  # fmt: skip
    return notes


def summary_train_minutes(result: dict) -> float:
    """lerobot-train time of every distinct run (a shared stage counts once)."""
    runs = {str(s["checkpoint"]): s["train_seconds"] for chains in result["continual"].values() for c in chains for s in c["stages"]}
    runs.update({str(s["checkpoint"]): s["train_seconds"] for s in result["single"].values()})
    return sum(runs.values()) / 60


def main(argv: list[str] | None = None) -> int:
    from .report import inference_latency, record_rollouts, summarize, write_report
    from .run import Pipeline

    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logging.basicConfig(level=logging.WARNING)
    warnings.filterwarnings("ignore", message=".*torchcodec.*")
    argv = sys.argv[1:] if argv is None else argv
    try:
        # explicit: LeRobot's loaders switch draccus' global config type to JSON inside a context manager, which
        # is not thread-safe, so never rely on the process-wide default being YAML
        with draccus.config_type("yaml"):
            cfg = draccus.parse(BenchConfig, args=argv)
    except (ValueError, draccus.utils.ParsingError, draccus.utils.DecodingError) as err:
        cause = f" ({err.__cause__})" if err.__cause__ is not None else ""  # draccus wraps __post_init__'s message
        print(f"orthoskill-bench: error: {err}{cause}", file=sys.stderr)
        return 2
    result = Pipeline(cfg).run()
    summary = summarize(result)
    extras: dict = {"cpu_count": os.cpu_count(), "train_minutes": summary_train_minutes(result)}
    from lerobot_policy_orthoskill.cli import _numel, _shapes

    base = Path(result["base_checkpoint"])
    extras["base_parameters"] = sum(_numel(s) for s in _shapes(base / "model.safetensors").values())
    chains = result["continual"].get("orthoskill")
    cfg.report_dir.mkdir(parents=True, exist_ok=True)
    if chains:
        from .evaluate import env_config

        final = Path(chains[0]["stages"][-1]["checkpoint"])
        extras["latency"] = inference_latency(final, base, env_config(cfg.skills[0], cfg.image_size, cfg.obs_type, cfg.spread))
        extras["latency_skills"] = len(chains[0]["ordering"])
        if cfg.rerun:
            record_rollouts(final, chains[0]["ordering"], cfg, cfg.report_dir / "rollouts.rrd")
            extras["rerun"] = "rollouts.rrd"
    extras["notes"] = honesty_notes(summary)
    command = "orthoskill-bench " + " ".join(argv) if argv else "orthoskill-bench"
    report = write_report(cfg, result, cfg.report_dir, command, extras)
    print(f"\n{'method':<36}{'Final SR':>10}{'NBT':>8}{'final FVU':>12}{'FVU rise':>10}")
    for entry in summary["methods"].values():
        if "metrics" in entry:
            print(f"{entry['label']:<36}{entry['metrics']['final_sr']['mean']:>10.0%}{entry['metrics']['nbt']['mean']:>8.2f}"
                  f"{entry['retention']['final_fvu']['mean']:>12.4g}{entry['retention']['mean_increase']['mean']:>10.4g}")  # fmt: skip
        else:
            print(f"{entry['label']:<36}{entry['final_sr']:>10.0%}{'—':>8}{entry['final_fvu']:>12.4g}{'—':>10}")
    print("\n".join(extras["notes"]))
    print(f"\nreport: {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
