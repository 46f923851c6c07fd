"""The README's Results section, made from the committed run (``docs/results/quick/results.json`` and the
``cold_run.json`` of :mod:`orthoskill_bench.cold_run`), never typed: every figure in it is computed here.

    python -m orthoskill_bench.report.readme           # rewrite the section between the markers
    python -m orthoskill_bench.report.readme --check   # exit 1 when the README's section is not what the run gives
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..config import BenchConfig
from .markdown import _matrix_table, main_table
from .summary import separated_pairs

ROOT = Path(__file__).resolve().parents[2]
RESULTS = Path("docs") / "results" / "quick"
BEGIN = "<!-- results: made by `python -m orthoskill_bench.report.readme` from docs/results/quick; do not edit -->"
END = "<!-- end of results -->"
#: A skill is called lost when its final success lies this far below its success right after it was learned.
LOST_DROP = 0.2


def _config(payload: dict[str, Any]) -> BenchConfig:
    settings = {k: v for k, v in payload["config"].items() if k not in ("report_dir",)}
    return BenchConfig(**settings)


def cold_run_line(results: dict[str, Any], cold: dict[str, Any] | None) -> str:
    raw = results["raw"]
    provenance = raw.get("provenance") or {}
    git = provenance.get("git") or {}
    base = raw.get("warm_base") or {}
    machine = (cold or {}).get("machine") or {
        "processor": provenance.get("processor", "?"),
        "cpu_count": provenance.get("cpu_count"),
    }
    commit = (cold or {}).get("commit") or git.get("commit") or "?"
    how = "installed from the committed copy" if base.get("installed") else "trained in the run"
    if cold is None:
        when = f"a run of commit {commit[:7]} (not a cold fresh-clone run)"
        minutes = f"{raw['seconds'] / 60:.1f} min"
    else:
        when = f"a cold fresh-clone run of commit {commit[:7]} on {cold['date']}"
        minutes = (
            f"install {cold['install_minutes']:.1f} min, orthoskill-bench {cold['bench_minutes']:.1f} min, "
            f"{cold['install_minutes'] + cold['command_minutes']:.1f} min in all"
        )
    return (
        f"The committed report of the first command ({when}, {machine['cpu_count']} CPU cores, "
        f"{machine['processor']}: {minutes}; warm base {how}): "
        "[`docs/results/quick/`](docs/results/quick/report.md)."
    )


def bank_comparison(methods: dict[str, Any], extras: dict[str, Any]) -> str | None:
    """OrthoSkill's default against the routed LoRA bank: Final SR, floats per skill and latency, side by side."""
    ours, bank = methods.get("orthoskill"), methods.get("routed_lora_bank")
    if ours is None or bank is None or "metrics" not in ours or "metrics" not in bank:
        return None
    latency = extras.get("latency") or {}
    text = (
        f"- Against the {bank['label']}: Final SR {100 * ours['metrics']['final_sr']['mean']:.2f} % vs "
        f"{100 * bank['metrics']['final_sr']['mean']:.2f} %"
    )
    if "floats_per_skill" in ours and "floats_per_skill" in bank:
        text += f"; {ours['floats_per_skill']:,} vs {bank['floats_per_skill']:,} floats per skill at inference"
    if "orthoskill" in latency and "routed_lora_bank" in latency:
        text += (
            f"; latency against the base {latency['orthoskill']['ratio']:.3f}× vs "
            f"{latency['routed_lora_bank']['ratio']:.3f}×"
        )
    return text + "."


def findings(methods: dict[str, Any], extras: dict[str, Any] | None = None) -> list[str]:
    """The section's statements, each computed from the summary."""
    ours, joint = methods.get("orthoskill"), methods.get("joint")
    lines = []
    if ours is not None and "metrics" in ours:
        sr, nbt = ours["metrics"]["final_sr"]["mean"], ours["metrics"]["nbt"]["mean"]
        low, high = ours["final_sr_ci"]["ci95"]
        text = f"- **OrthoSkill's Final SR is {100 * sr:.2f} % [{100 * low:.1f}, {100 * high:.1f}]**, NBT {nbt:.2f}"
        if joint is not None:
            text += (
                f"; the joint ceiling's is {100 * joint['final_sr']:.2f} %: {100 * (sr - joint['final_sr']):+.1f} "
                "points."
            )
        lines.append(text)
        matrix = np.asarray(ours["success_matrices"][0], dtype=float)
        order = ours["orderings"][0]
        lost = [
            f"{skill} ({matrix[j, j]:.0%} → {matrix[-1, j]:.0%})"
            for j, skill in enumerate(order[:-1])
            if matrix[j, j] - matrix[-1, j] >= LOST_DROP
        ]
        lines.append(
            "- It loses "
            + (", ".join(lost) if lost else "no skill")
            + f" (final success at least {LOST_DROP:.0%} below its success right after it was learned)."
        )
        if "routing_accuracy" in ours and "oracle_final_sr" in ours:
            lines.append(
                f"- The router sends {ours['routing_accuracy']:.1%} of the decoder calls to the skill's own expert; "
                f"router Final SR {100 * sr:.2f} % vs oracle routing {100 * ours['oracle_final_sr']['mean']:.2f} %."
            )
    bank = bank_comparison(methods, extras or {})
    if bank:
        lines.append(bank)
    if ours is not None:
        pairs = separated_pairs(methods)
        above = [methods[b]["label"] for a, b in pairs if a == "orthoskill"]
        below = [methods[a]["label"] for a, b in pairs if b == "orthoskill"]
        tied = [e["label"] for n, e in methods.items() if n != "orthoskill" and e["label"] not in above + below]
        lines.append(
            "- Final SR, 95 % intervals apart: OrthoSkill is above "
            + (", ".join(above) or "no method")
            + "; below "
            + (", ".join(below) or "no method")
            + "; not told apart from "
            + (", ".join(tied) or "any method")
            + "."
        )
    return lines


def results_section(results_dir: Path) -> str:
    results = json.loads((results_dir / "results.json").read_text())
    cold_file = results_dir / "cold_run.json"
    cold = json.loads(cold_file.read_text()) if cold_file.exists() else None
    cfg, methods = _config(results), results["summary"]["methods"]
    table = main_table(cfg, methods)[2:]  # (its heading: the README's section is the heading)
    lines = [BEGIN, cold_run_line(results, cold), "", *table]
    ours = methods.get("orthoskill")
    if ours is not None and "success_matrices" in ours:
        lines += [
            "OrthoSkill's sim success after each stage (first ordering):",
            "",
            *_matrix_table(ours["success_matrices"][0], ours["orderings"][0], "{:.0%}", ours["cell_ci95"][0]),
            "",
        ]
    lines += [*findings(methods, results.get("extras")), END]
    return "\n".join(lines)


def updated_readme(text: str, section: str) -> str:
    if text.count(BEGIN) != 1 or text.count(END) != 1:
        raise ValueError(f"the README must hold the Results markers once each: {BEGIN!r} … {END!r}")
    before, rest = text.split(BEGIN, 1)
    _, after = rest.split(END, 1)
    return before + section + after


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md")
    parser.add_argument("--results", type=Path, default=ROOT / RESULTS)
    parser.add_argument("--check", action="store_true", help="compare only; exit 1 when the section differs")
    args = parser.parse_args(argv)
    text = args.readme.read_text()
    new = updated_readme(text, results_section(args.results))
    if args.check:
        if new != text:
            print(f"{args.readme}'s Results are not what {args.results} gives: run python -m {__spec__.name}")
            return 1
        return 0
    if new != text:
        args.readme.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
