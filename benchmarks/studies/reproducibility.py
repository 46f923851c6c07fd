"""How far two runs of the benchmark differ: every success cell of one ``results.json`` against the other's.

    python -m orthoskill_bench.studies.reproducibility RUN_A/results.json RUN_B/results.json \\
        --out docs/results/quick/reproducibility.json

Training is not bit-identical from one process, machine or checkout to another (float reductions in another order),
and a policy at the margin of a task flips rollouts. For every method and every cell of its success matrices (and
the single-skill, joint and warm-base rows) this reads the two runs' success counts and says whether they are equal,
whether each lies inside the other's 95 % Wilson interval, and by how much they differ; and it puts the methods'
Final SR side by side with their intervals. Both runs must be of the same preset, seeds and rollouts.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from orthoskill_bench.common import write_json

#: Config fields two runs must share to be compared cell for cell.
SAME_SETTINGS = ("preset", "eval_rollouts", "eval_seed", "stage_steps", "seed")
ROWS = ("single", "joint", "base")


def _cells(method: dict[str, Any], row: bool) -> dict[str, float]:
    """``cell name → success rate`` of one method's summary (its matrices' lower triangles, or a ceiling row)."""
    if row:
        return dict(method["per_skill_sr"])
    cells = {}
    for ordering, matrix in zip(method["orderings"], method["success_matrices"], strict=True):
        for i, after in enumerate(ordering):
            for j in range(i + 1):
                cells[f"{'>'.join(ordering)} | after {after} | {ordering[j]}"] = matrix[i][j]
    return cells


def compare(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    from orthoskill_bench.report import wilson_interval

    differing = [f for f in SAME_SETTINGS if a["config"].get(f) != b["config"].get(f)]
    if differing:
        raise ValueError(
            f"the two runs differ in {differing}: compare runs of the same preset, seeds, steps and rollouts"
        )
    n = int(a["config"]["eval_rollouts"])
    methods: dict[str, Any] = {}
    for name, ours in a["summary"]["methods"].items():
        theirs = b["summary"]["methods"].get(name)
        if theirs is None:
            continue
        row = name in ROWS
        cells_a, cells_b = _cells(ours, row), _cells(theirs, row)
        cells = []
        for cell, rate_a in cells_a.items():
            rate_b = cells_b.get(cell)
            if rate_b is None or math.isnan(rate_a) or math.isnan(rate_b):
                continue
            wins_a, wins_b = round(rate_a * n), round(rate_b * n)
            (lo_a, hi_a), (lo_b, hi_b) = wilson_interval(wins_a, n), wilson_interval(wins_b, n)
            cells.append(
                {
                    "cell": cell,
                    "a": wins_a,
                    "b": wins_b,
                    "equal": wins_a == wins_b,
                    "each_inside_the_others_interval": lo_b <= rate_a <= hi_b and lo_a <= rate_b <= hi_a,
                }
            )
        final = {run: summary["final_sr_ci"] for run, summary in (("a", ours), ("b", theirs))}
        methods[name] = {
            "label": ours["label"],
            "cells": cells,
            "n_cells": len(cells),
            "equal": sum(c["equal"] for c in cells),
            "inside": sum(c["each_inside_the_others_interval"] for c in cells),
            "max_abs_diff_points": max((100 * abs(c["a"] - c["b"]) / n for c in cells), default=0.0),
            "final_sr": final,
            "final_sr_intervals_overlap": final["a"]["ci95"][0] <= final["b"]["ci95"][1]
            and final["b"]["ci95"][0] <= final["a"]["ci95"][1],
        }
    total = sum(m["n_cells"] for m in methods.values())
    return {
        "rollouts_per_cell": n,
        "cells": total,
        "equal": sum(m["equal"] for m in methods.values()),
        "inside": sum(m["inside"] for m in methods.values()),
        "methods": methods,
    }


def table(result: dict[str, Any]) -> str:
    lines = [
        f"{result['equal']} of {result['cells']} success cells equal, {result['inside']} with each run inside the "
        f"other's 95 % interval ({result['rollouts_per_cell']} rollouts a cell).",
        "",
        "| method | cells equal | each inside the other's interval | largest difference | Final SR a | Final SR b |",
        "|---|---|---|---|---|---|",
    ]
    for m in result["methods"].values():
        fa, fb = m["final_sr"]["a"], m["final_sr"]["b"]

        def sr(f: dict[str, Any]) -> str:
            return f"{100 * f['rate']:.2f} [{100 * f['ci95'][0]:.1f}, {100 * f['ci95'][1]:.1f}]"

        lines.append(
            f"| {m['label']} | {m['equal']}/{m['n_cells']} | {m['inside']}/{m['n_cells']} "
            f"| {m['max_abs_diff_points']:.0f} points | {sr(fa)} | {sr(fb)} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", type=Path, help="the first run's results.json")
    parser.add_argument("b", type=Path, help="the second run's results.json")
    parser.add_argument("--out", type=Path, help="write the comparison here (JSON)")
    args = parser.parse_args(argv)
    result = compare(json.loads(args.a.read_text()), json.loads(args.b.read_text()))
    if args.out:
        write_json(args.out, {"a": str(args.a), "b": str(args.b), **result})
    print(table(result))


if __name__ == "__main__":
    main()
