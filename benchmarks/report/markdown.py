"""``report.md`` and ``results.json`` from a run's summary."""

from __future__ import annotations

import math
import platform
from pathlib import Path
from typing import Any

from lerobot_orthoskill_envs.spec import ObsType

from ..common import atomic_write_text, dump_json
from ..config import BenchConfig
from ..methods import ABLATION_CELLS, METHODS
from .plots import plot_all
from .summary import NAN, separated_pairs, summarize


# ---------------------------------------------------------------------- report.md
def _pm(entry: dict[str, float], percent: bool = False) -> str:
    """mean ± std over the orderings; "± —" where there is one (no spread was measured)."""
    scale = 100 if percent else 1
    spread = f"{entry['std'] * scale:.2f}" if entry.get("n", 2) > 1 else "—"
    return f"{entry['mean'] * scale:.2f} ± {spread}"


def ceiling_recipes(cfg: BenchConfig) -> dict[str, str]:
    """How each non-continual row was trained, for the main table's footnotes."""
    k = len(cfg.skills)
    return {
        "joint": f"every parameter on all {k} skills' demos at once, "
        f"{cfg.joint_step_factor} × {k} × {cfg.stage_steps} = {cfg.joint_step_factor * k * cfg.stage_steps} "
        f"lerobot-train steps at the warm-up's lr {cfg.warmup_lr}",
        "single": f"LoRA rank {cfg.lora_rank} plus the velocity decoder in full on each skill alone from the warm "
        f"base, {cfg.stage_steps} steps at lr {cfg.lr} (stage 1 of the peft chains)",
        "base": "the warm base as installed or trained, no skill training",
    }


def _ci(pooled: dict[str, Any]) -> str:
    low, high = pooled["ci95"]
    return f"[{100 * low:.1f}, {100 * high:.1f}] ({pooled['successes']}/{pooled['rollouts']})"


def _matrix_table(
    matrix: list[list[float]], order: list[str], fmt: str, ci: list[list[list[float]]] | None = None
) -> list[str]:
    lines = ["| after stage | " + " | ".join(order) + " |", "|---" * (len(order) + 1) + "|"]
    for i, row in enumerate(matrix):
        cells = [fmt.format(v) if not math.isnan(v) else "—" for v in row]
        if ci is not None:  # the cell's 95 % Wilson interval
            cells = [
                c if j >= len(ci[i]) else f"{c} [{ci[i][j][0]:.0%}, {ci[i][j][1]:.0%}]" for j, c in enumerate(cells)
            ]
        lines.append(f"| {i + 1}: {order[i]} | " + " | ".join(cells) + " |")
    return lines


def _provenance_lines(result: dict[str, Any]) -> list[str]:
    """What ran: the code's commit, the packages, the warm base, and what the cache gave."""
    provenance = result.get("provenance") or {}
    git = provenance.get("git")
    code = (
        "not a git checkout"
        if git is None
        else (f"commit `{git['commit'][:12]}`" + (" with uncommitted changes" if git["uncommitted_changes"] else ""))
    )
    versions = ", ".join(f"{k} {v}" for k, v in (provenance.get("versions") or {}).items())
    base = result.get("warm_base") or {}
    how = "installed from the committed copy" if base.get("installed") else "trained"
    when = "in this run" if base.get("this_run") else "in an earlier run in this workdir"
    cache = result.get("cache") or {}
    return [
        f"Code: {code}; {versions}; CPU: {provenance.get('processor', '?')}.",
        f"Warm base `{base.get('hash', '?')}`: {how} {when}. "
        f"Stages: {cache.get('stages_trained', '?')} trained, {cache.get('stages_reused', '?')} reused from the cache; "
        f"evaluation cells: {cache.get('cells_computed', '?')} computed, {cache.get('cells_reused', '?')} reused "
        "(a cached piece is reused only when its key, settings + inputs' content + sources, is unchanged).",
    ]


def main_table(cfg: BenchConfig, methods: dict[str, Any]) -> list[str]:
    """The main table with its footnotes and definitions (the report's, and the README's Results)."""
    lines = [
        f"## Main table (sim success; mean ± std over {len(cfg.orderings)} ordering"
        f"{'s' if len(cfg.orderings) > 1 else ', so no spread: —'})",
        "",
        "| method | FWT ↑ | NBT ↓ | AUC ↑ | Final SR (%) ↑ | Final SR 95 % interval | "
        "final held-out FVU ↓ | FVU rise of old skills ↓ |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for entry in methods.values():
        if "metrics" in entry:
            m, r = entry["metrics"], entry["retention"]
            lines.append(
                f"| {entry['label']} | {_pm(m['fwt'])} | {_pm(m['nbt'])} | {_pm(m['auc'])} | "
                f"{_pm(m['final_sr'], True)} | {_ci(entry['final_sr_ci'])} | "
                f"{r['final_fvu']['mean']:.3f} | {r['mean_increase']['mean']:+.3f} |"
            )
    recipes = ceiling_recipes(cfg)
    footnotes = []
    for name, entry in methods.items():
        if "final_sr" in entry:
            mark = ""
            if name in recipes:
                footnotes.append(f"{len(footnotes) + 1}. {entry['label']}: {recipes[name]}.")
                mark = f" ({len(footnotes)})"
            lines.append(
                f"| {entry['label']}{mark} | — | — | — | {100 * entry['final_sr']:.2f} | {_ci(entry['final_sr_ci'])} | "
                f"{entry['final_fvu']:.3f} | — |"
            )
    lines += [
        "",
        *footnotes,
        "",
        "Every continual method trains each stage with the same steps, batch, lr schedule and optimizer: the base's "
        "own preset (X-VLA's AdamW, its VLM parameters at lr × 0.1), on what that method trains.",
        "",
        "FWT, NBT, AUC and Final SR are the paper's definitions (`lerobot_orthoskill.metrics`) on the sim success "
        "matrix: FWT is the mean of its diagonal R_kk (the paper's and LIBERO's, not GEM's transfer over a "
        "random-init baseline). The interval is the 95 % Wilson interval of the last stage's rollouts taken "
        "together (scipy's `binomtest(...).proportion_ci`). The last two columns come from the offline retention "
        "matrix: the held-out action error as the fraction of the expert actions' variance left unexplained "
        "(FVU; 0 exact, 1 = predicting their mean). They are its last row's mean (the verdicts below compare "
        "medians over its cells: a few errors far above 1 dominate a mean) and the mean rise of each earlier "
        "skill's error from right after learning it to the end.",
        "",
    ]
    return lines


def footprint_section(methods: dict[str, Any], extras: dict[str, Any]) -> list[str]:
    """Per method that adds to the base at inference: floats per skill, the share of the base, and the latency of
    its last checkpoint's ``predict_action_chunk`` against the base's."""
    foot = [(n, e) for n, e in methods.items() if "floats_per_skill" in e]
    latency = extras.get("latency") or {}
    if not foot:
        return []
    reps = next(iter(latency.values()), {}).get("reps")
    lines = [
        "## Footprint and latency",
        "",
        f"`predict_action_chunk` of each method's last checkpoint ({extras.get('latency_skills')} skills) against "
        f"its base: median of {reps} interleaved calls, batch 1, one torch thread (the ratio is the median of the "
        "per-pair ratios; `benchmarks/perf/inference_overhead.py` measures it at K = 0–16 and at real size).",
        "",
        "| method | floats added per skill | share of the base | subspace bases (training only) "
        "| latency (ms) | base (ms) | ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, entry in foot:
        lat = latency.get(name)
        timing = "— | — | —" if lat is None else f"{lat['wrapped_ms']:.1f} | {lat['base_ms']:.1f} | {lat['ratio']:.3f}"
        lines.append(
            f"| {entry['label']} | {entry['floats_per_skill']:,} | "
            f"{entry['floats_per_skill'] / entry['base_parameters']:.2%} of {entry['base_parameters']:,} | "
            f"{entry['subspace_basis_floats']:,} | {timing} |"
        )
    return [*lines, ""]


def write_report(cfg: BenchConfig, result: dict[str, Any], out: Path, command: str, extras: dict[str, Any]) -> Path:
    summary = summarize(result)
    out.mkdir(parents=True, exist_ok=True)
    plots = plot_all(summary, out)
    methods = summary["methods"]
    lines = [
        "# orthoskill-bench report",
        "",
        f"Command: `{command}` (preset `{cfg.preset}`); machine: {platform.machine()}, "
        f"{extras.get('cpu_count')} CPU cores; this invocation took {result['seconds'] / 60:.1f} min; "
        f"lerobot-train time of all stages {extras.get('train_minutes', float('nan')):.1f} min.",
        "",
        *_provenance_lines(result),
        "",
        f"Observation: both cameras at {cfg.image_size}×{cfg.image_size} + "
        + (
            "proprio with the object poses appended (`pixels_agent_pos_objects`)"
            if cfg.obs_type is ObsType.PIXELS_AGENT_POS_OBJECTS
            else "proprio (`pixels_agent_pos`)"
        )
        + f". Base: a {extras.get('base_parameters', '?'):,}-parameter LeRobot X-VLA "
        f"warmed up {cfg.warmup_steps} steps on the warm-up tasks. "
        f"Per skill: {cfg.episodes} training demos, {cfg.heldout_episodes} held-out demos, "
        f"{cfg.stage_steps} lerobot-train steps (batch {cfg.batch_size}, lr {cfg.lr}, LoRA rank {cfg.lora_rank}); "
        f"{cfg.eval_rollouts} sim rollouts per skill and stage (seeds {cfg.eval_seed}…); "
        f"held-out error on {cfg.heldout_frames} frames per skill.",
        f"Orderings: {', '.join(' → '.join(o) for o in cfg.orderings)}.",
        "",
        *main_table(cfg, methods),
    ]
    pairs = separated_pairs(methods)
    lines += [
        "**Differences outside the intervals** (Final SR, 95 % Wilson intervals that do not overlap): "
        + ("; ".join(f"{methods[a]['label']} > {methods[b]['label']}" for a, b in pairs) if pairs else "none")
        + ". Every other pair of methods is not separated at this number of rollouts.",
        "",
    ]
    cells = [(t, d, n) for (t, d), n in ABLATION_CELLS.items() if n in methods and "metrics" in methods[n]]
    if cells:
        lines += [
            "## Ablation: threshold × decoder",
            "",
            "| threshold | decoder | FWT ↑ | NBT ↓ | AUC ↑ | Final SR (%) ↑ | final held-out FVU ↓ |",
            "|---|---|---|---|---|---|---|",
        ]
        for threshold, decoder, name in cells:
            m, r = methods[name]["metrics"], methods[name]["retention"]
            lines.append(
                f"| {threshold} | {decoder} | {_pm(m['fwt'])} | {_pm(m['nbt'])} | {_pm(m['auc'])} | "
                f"{_pm(m['final_sr'], True)} | {r['final_fvu']['mean']:.3f} |"
            )
        lines.append("")
    sor_rows = [(n, e) for n, e in methods.items() if e.get("sor_curves") and e["sor_curves"][0]]
    if sor_rows:
        lines += [
            "## Thresholds and subspace occupancy (after the last skill, first ordering)",
            "",
            "| method | ε_VLM | ε_Head | Final SR (%) | final SOR VLM (%) | final SOR ActionHead (%) |",
            "|---|---|---|---|---|---|",
        ]
        for name, entry in sor_rows:
            method, curves = METHODS[name], entry["sor_curves"][0]
            lines.append(
                f"| {entry['label']} | {method.eps_vlm or '—'} | {method.eps_head or '— (routed)'} | "
                f"{100 * entry['metrics']['final_sr']['mean']:.2f} | "
                f"{100 * curves.get('vlm', [NAN])[-1]:.2f} | {100 * curves.get('action_head', [NAN])[-1]:.2f} |"
            )
        lines.append("")
    lines += ["## Success and retention matrices (first ordering)", ""]
    for entry in methods.values():
        if "success_matrices" in entry:
            order = entry["orderings"][0]
            lines += [
                f"**{entry['label']}** — sim success",
                "",
                *_matrix_table(entry["success_matrices"][0], order, "{:.0%}", entry["cell_ci95"][0]),
                "",
            ]
            lines += [
                "held-out action FVU (lower is better)",
                "",
                *_matrix_table(entry["retention_matrices"][0], order, "{:.3f}"),
                "",
            ]
    for entry in methods.values():
        if "per_skill_sr" in entry:
            ci = entry["per_skill_ci95"]
            lines.append(
                f"**{entry['label']}**: sim success "
                + ", ".join(f"{s} {v:.0%} [{ci[s][0]:.0%}, {ci[s][1]:.0%}]" for s, v in entry["per_skill_sr"].items())
                + "; held-out FVU "
                + ", ".join(f"{s} {v:.3f}" for s, v in entry["per_skill_fvu"].items())
                + "."
            )
    lines.append("")
    routed = [(n, e) for n, e in methods.items() if "routing_confusion" in e]
    if routed:
        lines += ["## Router", ""]
        for _name, entry in routed:
            order = entry["orderings"][0]
            oracle = (
                f" Router Final SR {100 * entry['metrics']['final_sr']['mean']:.2f} % vs oracle routing "
                f"{100 * entry['oracle_final_sr']['mean']:.2f} %."
                if "oracle_final_sr" in entry
                else ""
            )
            lines += [
                f"**{entry['label']}**: share of decoder calls (all denoising steps) of each skill's episodes "
                f"sent to each expert after the last skill; mean diagonal {entry['routing_accuracy']:.1%}.{oracle}",
                "",
            ]
            lines += ["| skill \\ expert | " + " | ".join(order) + " |", "|---" * (len(order) + 1) + "|"]
            for skill, row in zip(order, entry["routing_confusion"][0], strict=True):
                lines.append(f"| {skill} | " + " | ".join(f"{v:.1%}" for v in row) + " |")
            lines.append("")
    lines += footprint_section(methods, extras)
    if plots:
        lines += ["## Plots", "", *[f"![{p}]({p})" for p in plots], ""]
    if extras.get("rerun"):
        lines += [
            f"Sample rollouts with the routed expert: `{extras['rerun']}` (open with `rerun {extras['rerun']}`).",
            "",
        ]
    lines += ["## Reading this report", "", *extras.get("notes", []), ""]
    report = out / "report.md"
    atomic_write_text(report, "\n".join(lines))
    provenance = result.get("provenance") or {}
    git = provenance.get("git") or {}
    payload = {
        "commit": git.get("commit"),  # what made this report (also under raw.provenance, with the versions)
        "uncommitted_changes": git.get("uncommitted_changes"),
        "config": cfg.to_dict(),
        "summary": summary,
        "extras": extras,
        "raw": result,
    }
    dump_json(out / "results.json", payload, default=float)
    return report
