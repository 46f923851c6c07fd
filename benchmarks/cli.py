"""``orthoskill-bench``: the continual-skill-learning benchmark on the bundled MuJoCo envs, end to end.

    MUJOCO_GL=egl orthoskill-bench                      # the quick preset (its last cold run's time: README)
    MUJOCO_GL=egl orthoskill-bench --preset=full        # every method, three orderings (GPU recommended)
    MUJOCO_GL=egl orthoskill-bench --methods='[orthoskill,seqlora]' --stage_steps=300 --workdir=/tmp/b

Writes ``<report_dir>/report.md``, ``results.json``, PNG plots and ``rollouts.rrd``; prints the main table.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import warnings
from pathlib import Path

import draccus
import draccus.utils

from .config import preset_class


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logging.basicConfig(level=logging.WARNING)
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")  # one `Map:` bar per episode otherwise
    warnings.filterwarnings("ignore", message=".*torchcodec.*")
    # peft 0.22 warns on import about the transformers version LeRobot 0.6.1 pins: nothing a user can act on
    warnings.filterwarnings("ignore", message="Support for Transformers < 5.6", category=FutureWarning)
    argv = sys.argv[1:] if argv is None else argv
    try:
        # explicit: LeRobot's loaders switch draccus' global config type to JSON inside a context manager, which
        # is not thread-safe, so never rely on the process-wide default being YAML
        with draccus.config_type("yaml"):
            cfg = draccus.parse(preset_class(argv), args=argv, prog="orthoskill-bench")
    except (ValueError, draccus.utils.ParsingError, draccus.utils.DecodingError) as err:
        cause = f" ({err.__cause__})" if err.__cause__ is not None else ""  # draccus wraps __post_init__'s message
        print(f"orthoskill-bench: error: {err}{cause}", file=sys.stderr)
        return 2
    # (after the parse: --help and a bad option answer without loading torch)
    from .evaluate import inference_latency
    from .report import honesty_notes, record_rollouts, summarize, summary_train_minutes, write_report
    from .run import Pipeline

    result = Pipeline(cfg).run()
    summary = summarize(result)
    extras: dict = {"cpu_count": os.cpu_count(), "train_minutes": summary_train_minutes(result)}
    from lerobot_policy_orthoskill.checkpoint import MODEL_FILE, weight_shapes

    base = Path(result["base_checkpoint"])
    extras["base_parameters"] = sum(math.prod(s) for s in weight_shapes(base / MODEL_FILE).values())
    chains = result["continual"].get("orthoskill")
    cfg.report_dir.mkdir(parents=True, exist_ok=True)
    from .evaluate import env_config
    from .methods import METHODS

    # every method that serves a routed bank: its last checkpoint against the base, one after the other (alone)
    routed = [n for n in result["continual"] if METHODS[n].family == "orthoskill" and METHODS[n].decoder == "moe"]
    extras["latency"] = {
        name: inference_latency(
            Path(result["continual"][name][0]["stages"][-1]["checkpoint"]),
            base,
            env_config(cfg.skills[0], cfg.image_size, cfg.obs_type, cfg.spread),
        )
        for name in routed
    }
    if chains:
        final = Path(chains[0]["stages"][-1]["checkpoint"])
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
            print(
                f"{entry['label']:<36}{entry['metrics']['final_sr']['mean']:>10.0%}{entry['metrics']['nbt']['mean']:>8.2f}"
                f"{entry['retention']['final_fvu']['mean']:>12.4g}{entry['retention']['mean_increase']['mean']:>10.4g}"
            )
        else:
            print(f"{entry['label']:<36}{entry['final_sr']:>10.0%}{'—':>8}{entry['final_fvu']:>12.4g}{'—':>10}")
    print("\n".join(extras["notes"]))
    print(f"\nreport: {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
