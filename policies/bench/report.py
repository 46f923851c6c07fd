"""Metrics, tables, plots and ``report.md`` from a pipeline result. Every number is read from the run."""

from __future__ import annotations

import json
import math
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_orthoskill.metrics import over_orderings, routing_confusion

from .config import BenchConfig
from .methods import ABLATION_CELLS, METHODS

NAN = float("nan")


# ---------------------------------------------------------------------- intervals
def wilson_interval(successes: int, n: int) -> tuple[float, float]:
    """95 % Wilson score interval of a success rate (scipy's ``binomtest(...).proportion_ci``)."""
    from scipy.stats import binomtest

    if n <= 0:
        return NAN, NAN
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=0.95, method="wilson")
    return float(ci.low), float(ci.high)


def _pooled(cells: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate and interval of the rollouts of several cells taken together (Final SR: the last stage's
    cells; every cell has the same number of rollouts, so the pooled rate is the mean of the cells' rates)."""
    wins = sum(int(sum(c["successes"])) for c in cells)
    n = sum(len(c["successes"]) for c in cells)
    low, high = wilson_interval(wins, n)
    return {"rate": wins / n if n else NAN, "successes": wins, "rollouts": n, "ci95": [low, high]}


def separated_pairs(methods: dict[str, Any]) -> list[tuple[str, str]]:
    """Pairs of methods whose Final SR 95 % intervals do not overlap (higher first)."""
    rated = [(n, e["final_sr_ci"]) for n, e in methods.items() if "final_sr_ci" in e]
    pairs = []
    for i, (a, ca) in enumerate(rated):
        for b, cb in rated[i + 1 :]:
            if ca["ci95"][0] > cb["ci95"][1]:
                pairs.append((a, b))
            elif cb["ci95"][0] > ca["ci95"][1]:
                pairs.append((b, a))
    return pairs


# ---------------------------------------------------------------------- matrices
def success_matrix(chain: dict[str, Any]) -> np.ndarray:
    """R[i][j]: sim success on the j-th skill of the ordering after its i-th stage (NaN above the diagonal)."""
    order = chain["ordering"]
    matrix = np.full((len(order), len(order)), NAN)
    for i, stage in enumerate(chain["stages"]):
        for j, skill in enumerate(order[: i + 1]):
            matrix[i, j] = stage["eval"]["sim"][skill]["success_rate"]
    return matrix


def retention_matrix(chain: dict[str, Any]) -> np.ndarray:
    """The same layout with the held-out action FVU (lower is better)."""
    order = chain["ordering"]
    matrix = np.full((len(order), len(order)), NAN)
    for i, stage in enumerate(chain["stages"]):
        for j, skill in enumerate(order[: i + 1]):
            matrix[i, j] = stage["eval"]["heldout_fvu"][skill]
    return matrix


def sor_curves(chain: dict[str, Any]) -> dict[str, list[float]]:
    """SOR per role after each stage (orthoskill-family methods)."""
    curves: dict[str, list[float]] = {}
    for stage in chain["stages"]:
        info = stage.get("orthoskill")
        if not info:
            return {}
        for role, value in info["skills"][-1]["sor_by_role"].items():
            curves.setdefault(role, []).append(float(value))
    return curves


def confusion(chain: dict[str, Any]) -> np.ndarray | None:
    """Routing confusion after the last stage: row = the skill whose episodes ran, column = the expert chosen,
    over every decoder call (all denoising steps). Expert k is the k-th skill of the ordering."""
    last = chain["stages"][-1]["eval"]["sim"]
    rows = [last[s]["routed_experts"] for s in chain["ordering"]]
    if any(r is None for r in rows):
        return None
    return routing_confusion(rows)


def summarize(result: dict[str, Any]) -> dict[str, Any]:
    summary: dict[str, Any] = {"methods": {}}
    for name, chains in result["continual"].items():
        matrices = [success_matrix(c) for c in chains]
        retention = [retention_matrix(c) for c in chains]
        entry = {
            "label": METHODS[name].label,
            "metrics": over_orderings(matrices),
            "retention": {
                "final_fvu": _mean_std([float(np.mean(m[-1])) for m in retention]),
                "mean_increase": _mean_std([_forgetting(m) for m in retention]),
            },
            "success_matrices": [m.tolist() for m in matrices],
            "retention_matrices": [m.tolist() for m in retention],
            "orderings": [c["ordering"] for c in chains],
            "sor_curves": [sor_curves(c) for c in chains],
            "train_seconds": sum(s["train_seconds"] for c in chains for s in c["stages"]),
            "final_sr_ci": _pooled([c["stages"][-1]["eval"]["sim"][s] for c in chains for s in c["ordering"]]),
            "cell_ci95": [[[list(wilson_interval(sum(st["eval"]["sim"][s]["successes"]), len(st["eval"]["sim"][s]["successes"])))
                            for s in c["ordering"][: i + 1]] for i, st in enumerate(c["stages"])] for c in chains],
        }
        conf = [confusion(c) for c in chains]
        if all(c is not None for c in conf):
            entry["routing_confusion"] = [c.tolist() for c in conf]
            entry["routing_accuracy"] = float(np.mean([np.mean(np.diag(c)) for c in conf]))
            oracle = [c["stages"][-1]["eval"]["oracle"] for c in chains]
            entry["oracle_final_sr"] = _mean_std([float(np.mean([o[s]["success_rate"] for s in o])) for o in oracle])
        info = chains[0]["stages"][-1].get("orthoskill")
        if info:
            entry["floats_per_skill"] = info["floats_per_skill_at_inference"]
            entry["base_parameters"] = info["base_parameters"]
            entry["subspace_basis_floats"] = info["subspace_basis_floats"]
        summary["methods"][name] = entry
    for name, single in result["single"].items():
        ev = single["eval"]
        summary["methods"][name] = {
            "label": METHODS[name].label,
            "final_sr": float(np.mean([ev["sim"][s]["success_rate"] for s in ev["sim"]])),
            "per_skill_sr": {s: ev["sim"][s]["success_rate"] for s in ev["sim"]},
            "per_skill_ci95": {s: list(wilson_interval(sum(c["successes"]), len(c["successes"]))) for s, c in ev["sim"].items()},
            "final_sr_ci": _pooled(list(ev["sim"].values())),
            "final_fvu": float(np.mean(list(ev["heldout_fvu"].values()))),
            "per_skill_fvu": dict(ev["heldout_fvu"]),
            "train_seconds": single["train_seconds"],
        }
    return summary


def _mean_std(values: list[float]) -> dict[str, float]:
    return {"mean": float(np.mean(values)), "std": float(np.std(values))}


def _forgetting(mse: np.ndarray) -> float:
    """Mean rise of each earlier skill's held-out error from right after learning it to the end (the
    retention-matrix analogue of NBT; > 0 is forgetting)."""
    k = mse.shape[0]
    if k == 1:
        return 0.0
    return float(np.mean([mse[-1, j] - mse[j, j] for j in range(k - 1)]))


# ---------------------------------------------------------------------- latency
def inference_latency(wrapped: Path, base: Path, env_cfg, reps: int = 20) -> dict[str, float]:
    """``predict_action_chunk`` of the orthoskill checkpoint vs its base on the same inputs, interleaved."""
    import torch

    from .evaluate import load_policy

    policies = {name: load_policy(path, env_cfg) for name, path in (("wrapped", wrapped), ("base", base))}
    from lerobot.envs.utils import preprocess_observation

    env = env_cfg.create_envs(n_envs=1)
    vec = next(iter(next(iter(env.values())).values()))
    observation, _ = vec.reset(seed=0)
    raw = preprocess_observation(observation)
    raw["task"] = list(vec.call("task_description"))
    vec.close()
    inputs = {name: pre(dict(raw)) for name, (_, pre, _) in policies.items()}
    times: dict[str, list[float]] = {"wrapped": [], "base": []}
    names = list(policies)
    with torch.no_grad():
        for rep in range(reps + 2):
            # alternate which goes first (neither always runs on the other's warm caches)
            for name in names if rep % 2 == 0 else names[::-1]:
                start = time.perf_counter()
                policies[name][0].predict_action_chunk(inputs[name])
                if rep >= 2:  # first calls warm up
                    times[name].append(time.perf_counter() - start)
    wrapped_ms, base_ms = 1e3 * float(np.median(times["wrapped"])), 1e3 * float(np.median(times["base"]))
    # the machine's speed drifts: the ratio is the median of per-pair ratios, as in benchmarks/inference_overhead.py
    ratio = float(np.median(np.array(times["wrapped"]) / np.array(times["base"])))
    return {"wrapped_ms": wrapped_ms, "base_ms": base_ms, "ratio": ratio, "reps": reps}


# ---------------------------------------------------------------------- plots
def plot_all(summary: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    continual = {k: v for k, v in summary["methods"].items() if "success_matrices" in v}
    if not continual:
        return written
    order = next(iter(continual.values()))["orderings"][0]
    for kind, key, cmap, fmt in (("success", "success_matrices", "viridis", "{:.0%}"), ("retention", "retention_matrices", "magma_r", "{:.2f}")):
        fig, axes = plt.subplots(1, len(continual), figsize=(3.2 * len(continual), 3.2), squeeze=False)
        for ax, (name, entry) in zip(axes[0], continual.items(), strict=True):
            matrix = np.asarray(entry[key][0], dtype=float)
            ax.imshow(np.ma.masked_invalid(matrix), cmap=cmap, vmin=0 if kind == "success" else None, vmax=1 if kind == "success" else None)
            for (i, j), v in np.ndenumerate(matrix):
                if not math.isnan(v):
                    ax.text(j, i, fmt.format(v), ha="center", va="center", fontsize=7, color="w" if kind == "success" else "k")
            ax.set_title(entry["label"], fontsize=8)
            ax.set_xticks(range(len(order)), order, fontsize=7)
            ax.set_yticks(range(len(order)), [f"after {s}" for s in order], fontsize=7)
        fig.suptitle("sim success R[i][j]" if kind == "success" else "held-out action FVU (lower is better)", fontsize=9)
        fig.tight_layout()
        path = out / f"{kind}_matrices.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path.name)
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.4))
    for name, entry in continual.items():
        sr = np.asarray(entry["success_matrices"], dtype=float)  # orderings × K × K
        mse = np.asarray(entry["retention_matrices"], dtype=float)
        stages = range(1, sr.shape[1] + 1)
        left.plot(stages, np.nanmean(np.nanmean(sr, axis=2), axis=0), marker="o", label=entry["label"])
        right.plot(stages, np.nanmean(np.nanmean(mse, axis=2), axis=0), marker="o", label=entry["label"])
    left.set(xlabel="stage", ylabel="mean success over learned skills", ylim=(-0.05, 1.05))
    right.set(xlabel="stage", ylabel="mean held-out FVU over learned skills")
    right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "average_over_stages.png", dpi=120)
    plt.close(fig)
    written.append("average_over_stages.png")
    sor = {name: e["sor_curves"][0] for name, e in continual.items() if e["sor_curves"] and e["sor_curves"][0]}
    if sor:
        fig, ax = plt.subplots(figsize=(5, 3.4))
        for name, curves in sor.items():
            for role, values in curves.items():
                ax.plot(range(1, len(values) + 1), values, marker="o", linestyle="-" if role == "vlm" else "--",
                        label=f"{continual[name]['label']} · {role}")  # fmt: skip
        ax.set(xlabel="stage", ylabel="SOR", ylim=(0, 1))
        ax.legend(fontsize=6)
        fig.tight_layout()
        fig.savefig(out / "sor_curves.png", dpi=120)
        plt.close(fig)
        written.append("sor_curves.png")
    routed = {name: e for name, e in continual.items() if "routing_confusion" in e}
    if routed:
        fig, axes = plt.subplots(1, len(routed), figsize=(3.4 * len(routed), 3.2), squeeze=False)
        for ax, (name, entry) in zip(axes[0], routed.items(), strict=True):
            matrix = np.asarray(entry["routing_confusion"][0])
            ax.imshow(matrix, cmap="Blues", vmin=0, vmax=1)
            for (i, j), v in np.ndenumerate(matrix):
                ax.text(j, i, f"{v:.0%}", ha="center", va="center", fontsize=7)
            ax.set_title(f"{entry['label']}: routing", fontsize=8)
            ax.set_xticks(range(len(order)), [f"expert {s}" for s in order], fontsize=6, rotation=30)
            ax.set_yticks(range(len(order)), order, fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "routing_confusion.png", dpi=120)
        plt.close(fig)
        written.append("routing_confusion.png")
    return written


# ---------------------------------------------------------------------- rerun
def record_rollouts(checkpoint: Path, skills: list[str], cfg: BenchConfig, path: Path) -> int:
    """One sim episode per skill with the final orthoskill checkpoint, in rerun: both cameras, the tcp
    command, and the decoder expert the router picked at each step."""
    import rerun as rr
    import torch
    from lerobot.envs.utils import preprocess_observation

    from .evaluate import env_config, load_policy

    recording = rr.RecordingStream("orthoskill-bench")
    recording.save(str(path))
    frames = 0
    for skill in skills:
        env_cfg = env_config(skill, cfg.image_size, cfg.obs_type, cfg.spread)
        policy, pre, post = load_policy(checkpoint, env_cfg, cfg.device)
        env_pre, env_post = env_cfg.get_env_processors()
        vec = next(iter(next(iter(env_cfg.create_envs(n_envs=1).values())).values()))
        observation, _ = vec.reset(seed=cfg.eval_seed)
        policy.reset()
        instruction = vec.call("task_description")[0]
        decoder = policy.adapter.decoder
        for step in range(env_cfg_max_steps(skill)):
            rr.set_time("step", sequence=step, recording=recording)
            for camera, image in observation["pixels"].items():
                recording.log(f"{skill}/cameras/{camera}", rr.Image(image[0]))
            batch = preprocess_observation(observation)
            batch["task"] = [instruction]
            with torch.no_grad(), decoder.record_routing() as log:
                action = post(policy.select_action(pre(env_pre(batch))))
            if log:
                recording.log(f"{skill}/routed_expert", rr.Scalars(float(log[-1].experts[0])))
            action = env_post({"action": action})["action"]
            recording.log(f"{skill}/tcp_command", rr.Points3D([action[0, :3].tolist()], radii=0.01))
            observation, _, terminated, truncated, info = vec.step(action.cpu().numpy())
            frames += 1
            if terminated[0] or truncated[0]:
                recording.log(f"{skill}/success", rr.TextDocument(str(bool(info.get("is_success", [False])[0]))))
                break
        vec.close()
    recording.flush()
    return frames


def env_cfg_max_steps(task: str) -> int:
    from lerobot_orthoskill_envs.tasks import make_task

    return make_task(task).max_steps


# ---------------------------------------------------------------------- report.md
def _pm(entry: dict[str, float], percent: bool = False) -> str:
    scale = 100 if percent else 1
    return f"{entry['mean'] * scale:.2f} ± {entry['std'] * scale:.2f}"


def _ci(pooled: dict[str, Any]) -> str:
    low, high = pooled["ci95"]
    return f"[{100 * low:.1f}, {100 * high:.1f}] ({pooled['successes']}/{pooled['rollouts']})"


def _matrix_table(matrix: list[list[float]], order: list[str], fmt: str, ci: list[list[list[float]]] | None = None) -> list[str]:
    lines = ["| after stage | " + " | ".join(order) + " |", "|---" * (len(order) + 1) + "|"]
    for i, row in enumerate(matrix):
        cells = [fmt.format(v) if not math.isnan(v) else "—" for v in row]
        if ci is not None:  # the cell's 95 % Wilson interval
            cells = [c if j >= len(ci[i]) else f"{c} [{ci[i][j][0]:.0%}, {ci[i][j][1]:.0%}]" for j, c in enumerate(cells)]
        lines.append(f"| {i + 1}: {order[i]} | " + " | ".join(cells) + " |")
    return lines


def write_report(cfg: BenchConfig, result: dict[str, Any], out: Path, command: str, extras: dict[str, Any]) -> Path:
    summary = summarize(result)
    out.mkdir(parents=True, exist_ok=True)
    plots = plot_all(summary, out)
    methods = summary["methods"]
    lines = [
        "# orthoskill-bench report",
        "",
        f"Command: `{command}` (preset `{cfg.preset}`); machine: {platform.machine()}, "
        f"{extras.get('cpu_count')} CPU cores; this invocation took {result['seconds'] / 60:.1f} min (steps found in the cache "
        f"are reused); lerobot-train time of all stages {extras.get('train_minutes', float('nan')):.1f} min.",
        "",
        f"Observation: both cameras at {cfg.image_size}×{cfg.image_size} + "
        + ("proprio with the object poses appended (`pixels_agent_pos_objects`)" if cfg.obs_type == "pixels_agent_pos_objects" else "proprio (`pixels_agent_pos`)")
        + f". Base: a {extras.get('base_parameters', '?'):,}-parameter LeRobot X-VLA warmed up {cfg.warmup_steps} steps on the warm-up tasks. "
        f"Per skill: {cfg.episodes} training demos, {cfg.heldout_episodes} held-out demos, {cfg.stage_steps} lerobot-train steps "
        f"(batch {cfg.batch_size}, lr {cfg.lr}, LoRA rank {cfg.lora_rank}); {cfg.eval_rollouts} sim rollouts per skill and stage "
        f"(seeds {cfg.eval_seed}…); held-out error on {cfg.heldout_frames} frames per skill.",
        f"Orderings: {', '.join(' → '.join(o) for o in cfg.orderings)}.",
        "",
        "## Main table (sim success; mean ± std over orderings)",
        "",
        "| method | FWT ↑ | NBT ↓ | AUC ↑ | Final SR (%) ↑ | Final SR 95 % interval | final held-out FVU ↓ | FVU rise of old skills ↓ |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, entry in methods.items():
        if "metrics" in entry:
            m, r = entry["metrics"], entry["retention"]
            lines.append(f"| {entry['label']} | {_pm(m['fwt'])} | {_pm(m['nbt'])} | {_pm(m['auc'])} | {_pm(m['final_sr'], True)} | "
                         f"{_ci(entry['final_sr_ci'])} | {r['final_fvu']['mean']:.3f} | {r['mean_increase']['mean']:+.3f} |")  # fmt: skip
    for name, entry in methods.items():
        if "final_sr" in entry:
            lines.append(f"| {entry['label']} | — | — | — | {100 * entry['final_sr']:.2f} | {_ci(entry['final_sr_ci'])} | "
                         f"{entry['final_fvu']:.3f} | — |")  # fmt: skip
    lines += ["", "FWT, NBT, AUC and Final SR are the paper's definitions (`lerobot_orthoskill.metrics`) on the sim success "
              "matrix. The interval is the 95 % Wilson interval of the last stage's rollouts taken together (scipy's "
              "`binomtest(...).proportion_ci`). The last two columns come from the offline retention matrix: the held-out "
              "action error as the fraction of the expert actions' variance left unexplained (FVU; 0 exact, 1 = predicting "
              "their mean) — its last row's mean, and the mean rise of each earlier skill's error from right after learning "
              "it to the end.", ""]
    pairs = separated_pairs(methods)
    lines += ["**Differences outside the intervals** (Final SR, 95 % Wilson intervals that do not overlap): "
              + ("; ".join(f"{methods[a]['label']} > {methods[b]['label']}" for a, b in pairs) if pairs else "none")
              + ". Every other pair of methods is not separated at this number of rollouts.", ""]
    cells = [(t, d, n) for (t, d), n in ABLATION_CELLS.items() if n in methods and "metrics" in methods[n]]
    if cells:
        lines += ["## Ablation: threshold × decoder", "", "| threshold | decoder | FWT ↑ | NBT ↓ | AUC ↑ | Final SR (%) ↑ | final held-out FVU ↓ |", "|---|---|---|---|---|---|---|"]
        for threshold, decoder, name in cells:
            m, r = methods[name]["metrics"], methods[name]["retention"]
            lines.append(f"| {threshold} | {decoder} | {_pm(m['fwt'])} | {_pm(m['nbt'])} | {_pm(m['auc'])} | {_pm(m['final_sr'], True)} | {r['final_fvu']['mean']:.3f} |")
        lines.append("")
    sor_rows = [(n, e) for n, e in methods.items() if e.get("sor_curves") and e["sor_curves"][0]]
    if sor_rows:
        lines += ["## Thresholds and subspace occupancy (after the last skill, first ordering)", "",
                  "| method | ε_VLM | ε_Head | Final SR (%) | final SOR VLM (%) | final SOR ActionHead (%) |", "|---|---|---|---|---|---|"]  # fmt: skip
        for name, entry in sor_rows:
            method, curves = METHODS[name], entry["sor_curves"][0]
            lines.append(f"| {entry['label']} | {method.eps_vlm} | {method.eps_head} | {100 * entry['metrics']['final_sr']['mean']:.2f} | "
                         f"{100 * curves.get('vlm', [NAN])[-1]:.2f} | {100 * curves.get('action_head', [NAN])[-1]:.2f} |")  # fmt: skip
        lines.append("")
    lines += ["## Success and retention matrices (first ordering)", ""]
    for name, entry in methods.items():
        if "success_matrices" in entry:
            order = entry["orderings"][0]
            lines += [f"**{entry['label']}** — sim success", "", *_matrix_table(entry["success_matrices"][0], order, "{:.0%}", entry["cell_ci95"][0]), ""]
            lines += ["held-out action FVU (lower is better)", "", *_matrix_table(entry["retention_matrices"][0], order, "{:.3f}"), ""]
    for name, entry in methods.items():
        if "per_skill_sr" in entry:
            ci = entry["per_skill_ci95"]
            lines.append(f"**{entry['label']}**: sim success "
                         + ", ".join(f"{s} {v:.0%} [{ci[s][0]:.0%}, {ci[s][1]:.0%}]" for s, v in entry["per_skill_sr"].items())
                         + "; held-out FVU " + ", ".join(f"{s} {v:.3f}" for s, v in entry["per_skill_fvu"].items()) + ".")  # fmt: skip
    lines.append("")
    routed = [(n, e) for n, e in methods.items() if "routing_confusion" in e]
    if routed:
        lines += ["## Router", ""]
        for name, entry in routed:
            order = entry["orderings"][0]
            lines += [f"**{entry['label']}**: share of decoder calls (all denoising steps) of each skill's episodes sent to each "
                      f"expert after the last skill; mean diagonal {entry['routing_accuracy']:.1%}. "
                      f"Router Final SR {100 * entry['metrics']['final_sr']['mean']:.2f} % vs oracle routing "
                      f"{100 * entry['oracle_final_sr']['mean']:.2f} %.", ""]  # fmt: skip
            lines += ["| skill \\ expert | " + " | ".join(order) + " |", "|---" * (len(order) + 1) + "|"]
            for skill, row in zip(order, entry["routing_confusion"][0], strict=True):
                lines.append(f"| {skill} | " + " | ".join(f"{v:.1%}" for v in row) + " |")
            lines.append("")
    foot = [(n, e) for n, e in methods.items() if "floats_per_skill" in e]
    if foot or "latency" in extras:
        lines += ["## Footprint and latency", ""]
        for name, entry in foot:
            lines.append(f"- {entry['label']}: {entry['floats_per_skill']:,} floats added per skill at inference "
                         f"({entry['floats_per_skill'] / entry['base_parameters']:.2%} of the {entry['base_parameters']:,}-parameter base); "
                         f"subspace bases (training-time state, not needed at inference): {entry['subspace_basis_floats']:,} floats.")  # fmt: skip
        if "latency" in extras:
            lat = extras["latency"]
            lines.append(f"- `predict_action_chunk`, orthoskill checkpoint ({extras.get('latency_skills')} experts) vs its base, "
                         f"median of {lat['reps']} interleaved calls, batch 1: {lat['wrapped_ms']:.1f} ms vs {lat['base_ms']:.1f} ms "
                         f"(median per-pair ratio {lat['ratio']:.3f}; `benchmarks/inference_overhead.py` measures it at K = 0–16).")  # fmt: skip
        lines.append("")
    if plots:
        lines += ["## Plots", "", *[f"![{p}]({p})" for p in plots], ""]
    if extras.get("rerun"):
        lines += [f"Sample rollouts with the routed expert: `{extras['rerun']}` (open with `rerun {extras['rerun']}`).", ""]
    lines += ["## Reading this report", "", *extras.get("notes", []), ""]
    report = out / "report.md"
    tmp = report.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines))
    tmp.replace(report)
    results = out / "results.json"
    results.write_text(json.dumps({"config": cfg.to_dict(), "summary": summary, "extras": extras, "raw": result}, indent=2, default=float))
    return report
