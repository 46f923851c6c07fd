"""Sizing the CPU suite (issue 27): the rows that decide whether the default benchmark can show forgetting.

    MUJOCO_GL=egl python -m orthoskill_bench.studies.suite_sizing --stage-steps 200 400    # one run per budget
    MUJOCO_GL=egl python -m orthoskill_bench.studies.suite_sizing --report                 # the table only
    python -m orthoskill_bench.studies.suite_sizing --from-results outputs/orthoskill-bench/report/results.json

Each budget is one ``orthoskill-bench`` run of the ``quick`` preset (the default: the CPU suite, its demos, its warm
base, its stage recipe) restricted to four rows, with every other setting the preset's: the warm base alone, each
skill learned alone from it (single), all skills at once (joint, the ceiling), and SeqLoRA (plain LoRA, one skill
after the other).
No other method runs: the suite and its budget are chosen from these rows only, never from OrthoSkill's numbers or
any other method's. The targets (issue 27, item 3):

* single ≥ 0.80 and joint ≥ 0.80 on every skill; the warm base ≤ 0.20 on every skill;
* SeqLoRA ends ≥ 0.30 below its own just-learned level (R[k][k] − R[K][k]) on at least two earlier skills.

``--from-results`` reads the four rows from a finished default run instead (its ``results.json``: the same rows at
its own budget, none trained again). Runs share ``--workdir`` (demos and warm base are made once), and write
``docs/results/learnability/cpu_suite.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path
from typing import Any

from orthoskill_bench.common import write_json
from orthoskill_bench.report import wilson_interval

REPO = Path(__file__).resolve().parents[2]  # the repository (this file is benchmarks/studies/…)
ROWS = ["seqlora", "joint", "single", "base"]
TARGETS = {"single_min": 0.8, "joint_min": 0.8, "base_max": 0.2, "forgetting_min": 0.3, "forgotten_skills": 2}


def cell(sim: dict[str, Any]) -> dict[str, Any]:
    wins, n = sum(sim["successes"]), len(sim["successes"])
    return {"success_rate": wins / n, "successes": wins, "rollouts": n, "ci95": list(wilson_interval(wins, n))}


def rows_of(results: dict[str, Any], skills: list[str]) -> dict[str, Any]:
    """The four rows and the checks, from an orthoskill-bench pipeline result."""
    singles = results["single"]
    rows = {name: {s: cell(singles[name]["eval"]["sim"][s]) for s in skills} for name in ("single", "joint", "base")}
    chain = results["continual"]["seqlora"][0]
    matrix = [
        [cell(stage["eval"]["sim"][s])["success_rate"] if s in stage["eval"]["sim"] else None for s in skills]
        for stage in chain["stages"]
    ]
    last = len(skills) - 1
    forgetting = {s: matrix[k][k] - matrix[last][k] for k, s in enumerate(skills[:-1])}
    checks = {
        "single": all(c["success_rate"] >= TARGETS["single_min"] for c in rows["single"].values()),
        "joint": all(c["success_rate"] >= TARGETS["joint_min"] for c in rows["joint"].values()),
        "base": all(c["success_rate"] <= TARGETS["base_max"] for c in rows["base"].values()),
        "seqlora_forgets": sum(f >= TARGETS["forgetting_min"] for f in forgetting.values())
        >= TARGETS["forgotten_skills"],
    }
    return {
        **rows,
        "seqlora_matrix": matrix,
        "seqlora_forgetting": forgetting,
        "checks": checks,
        "train_seconds": {
            "single": singles["single"]["train_seconds"],
            "joint": singles["joint"]["train_seconds"],
            "seqlora": sum(stage["train_seconds"] for stage in chain["stages"]),
        },
    }


def run_budget(steps: int, workdir: Path, jobs: int) -> dict[str, Any]:
    from orthoskill_bench.config import BenchConfig
    from orthoskill_bench.run import Pipeline

    cfg = BenchConfig(preset="quick", workdir=workdir, methods=ROWS, stage_steps=steps, jobs=jobs, rerun=False)
    results = Pipeline(cfg).run()
    return {
        "stage_steps": steps,
        "settings": {k: v for k, v in cfg.to_dict().items() if k not in ("workdir", "report_dir")},
        "ordering": cfg.skills,
        "seconds": results["seconds"],
        **rows_of(results, cfg.skills),
    }


def budget_from_results(report: dict[str, Any], source: str) -> dict[str, Any]:
    """The four rows of a finished ``orthoskill-bench`` run (its ``results.json``), as :func:`run_budget` gives them."""
    settings = report["config"]
    skills = settings["orderings"][0]
    return {
        "stage_steps": settings["stage_steps"],
        "settings": {k: v for k, v in settings.items() if k not in ("workdir", "report_dir")},
        "ordering": skills,
        "seconds": report["raw"].get("seconds"),
        "from_results": source,
        **rows_of(report["raw"], skills),
    }


def table(payload: dict[str, Any]) -> str:
    lines = [
        "| stage steps | row | " + " | ".join(payload["skills"]) + " | check |",
        "|---|---|" + "---|" * len(payload["skills"]) + "---|",
    ]
    for steps, run in sorted(payload["budgets"].items(), key=lambda kv: (int(kv[1].get("stage_steps", kv[0])), kv[0])):
        for row in ("base", "single", "joint"):
            cells = [f"{run[row][s]['successes']}/{run[row][s]['rollouts']}" for s in payload["skills"]]
            lines.append(
                f"| {steps} | {row} | " + " | ".join(cells) + f" | {'pass' if run['checks'][row] else 'FAIL'} |"
            )
        forgetting = [
            f"{run['seqlora_forgetting'][s]:+.2f}" if s in run["seqlora_forgetting"] else "—" for s in payload["skills"]
        ]
        ok = "pass" if run["checks"]["seqlora_forgets"] else "FAIL"
        lines.append(f"| {steps} | SeqLoRA R[k][k] − R[K][k] | " + " | ".join(forgetting) + f" | {ok} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--stage-steps", type=int, nargs="*", default=[])
    parser.add_argument("--workdir", type=Path, default=REPO / "outputs" / "suite_sizing")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "learnability" / "cpu_suite.json")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--report", action="store_true", help="print the table of what --out holds")
    parser.add_argument("--from-results", type=Path, help="an orthoskill-bench results.json to read the rows from")
    args = parser.parse_args()
    payload = json.loads(args.out.read_text()) if args.out.exists() else {"budgets": {}}
    if args.from_results:
        run = budget_from_results(json.loads(args.from_results.read_text()), str(args.from_results))
        payload["budgets"][f"{run['stage_steps']} (default run)"] = run
        payload.update(skills=run["ordering"], targets=TARGETS)
        write_json(args.out, payload)
        print(table(payload), flush=True)
    for steps in args.stage_steps:
        run = run_budget(steps, args.workdir.resolve(), args.jobs)
        payload["budgets"][str(steps)] = run
        payload["skills"] = run["ordering"]
        payload["targets"] = TARGETS
        payload["machine"] = f"{platform.machine()}, {os.cpu_count()} CPU cores"
        payload["command"] = "python -m orthoskill_bench.studies.suite_sizing --stage-steps " + " ".join(
            map(str, args.stage_steps)
        )
        write_json(args.out, payload)
        print(table(payload), flush=True)
    if args.report and payload["budgets"]:
        print(table(payload))


if __name__ == "__main__":
    main()
