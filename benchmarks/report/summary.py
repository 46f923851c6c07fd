"""The numbers of a benchmark run: Wilson intervals, the success / retention / routing matrices, the paper's
metrics over orderings, and the plain statements they support. Every number is read from the pipeline's result."""

from __future__ import annotations

from typing import Any

import numpy as np

from lerobot_orthoskill.metrics import over_orderings, routing_confusion

from ..methods import METHODS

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
                # a few skills' errors far above 1 dominate a mean: the verdicts compare medians over the cells
                "final_fvu_median": float(np.median(np.concatenate([m[-1] for m in retention]))),
                "mean_increase": _mean_std([_forgetting(m) for m in retention]),
            },
            "success_matrices": [m.tolist() for m in matrices],
            "retention_matrices": [m.tolist() for m in retention],
            "orderings": [c["ordering"] for c in chains],
            "sor_curves": [sor_curves(c) for c in chains],
            "train_seconds": sum(s["train_seconds"] for c in chains for s in c["stages"]),
            "final_sr_ci": _pooled([c["stages"][-1]["eval"]["sim"][s] for c in chains for s in c["ordering"]]),
            "cell_ci95": [
                [
                    [
                        list(
                            wilson_interval(
                                sum(st["eval"]["sim"][s]["successes"]), len(st["eval"]["sim"][s]["successes"])
                            )
                        )
                        for s in c["ordering"][: i + 1]
                    ]
                    for i, st in enumerate(c["stages"])
                ]
                for c in chains
            ],
        }
        conf = [confusion(c) for c in chains]
        if all(c is not None for c in conf):
            entry["routing_confusion"] = [c.tolist() for c in conf]
            entry["routing_accuracy"] = float(np.mean([np.mean(np.diag(c)) for c in conf]))
            oracle = [c["stages"][-1]["eval"].get("oracle") for c in chains]
            if all(oracle):
                entry["oracle_final_sr"] = _mean_std(
                    [float(np.mean([o[s]["success_rate"] for s in o])) for o in oracle]
                )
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
            "per_skill_ci95": {
                s: list(wilson_interval(sum(c["successes"]), len(c["successes"]))) for s, c in ev["sim"].items()
            },
            "final_sr_ci": _pooled(list(ev["sim"].values())),
            "final_fvu": float(np.mean(list(ev["heldout_fvu"].values()))),
            "per_skill_fvu": dict(ev["heldout_fvu"]),
            "train_seconds": single["train_seconds"],
        }
    return summary


def _mean_std(values: list[float]) -> dict[str, float]:
    return {"mean": float(np.mean(values)), "std": float(np.std(values)), "n": len(values)}


def _forgetting(mse: np.ndarray) -> float:
    """Mean rise of each earlier skill's held-out error from right after learning it to the end (the
    retention-matrix analogue of NBT; > 0 is forgetting)."""
    k = mse.shape[0]
    if k == 1:
        return 0.0
    return float(np.mean([mse[-1, j] - mse[j, j] for j in range(k - 1)]))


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
            notes.append(
                f"- The joint multi-task upper bound reaches ≥ 80 % sim success on every skill "
                f"(lowest: {weakest} {joint['per_skill_sr'][weakest]:.0%})."
            )
    ours = methods.get("orthoskill")
    if ours is not None and "metrics" in ours:

        def verdict(d: float, what: str) -> str:
            # means of equal counts can differ in the last float bit: below 1e-9 is a tie
            return f"{'ties' if abs(d) < 1e-9 else 'beats' if d > 0 else 'does worse than'} it on {what}"

        for name, other in methods.items():
            if name == "orthoskill" or "metrics" not in other:
                continue
            sr = ours["metrics"]["final_sr"]["mean"] - other["metrics"]["final_sr"]["mean"]
            mse = other["retention"]["final_fvu_median"] - ours["retention"]["final_fvu_median"]
            rise = other["retention"]["mean_increase"]["mean"] - ours["retention"]["mean_increase"]["mean"]
            (lo_a, hi_a), (lo_b, hi_b) = ours["final_sr_ci"]["ci95"], other["final_sr_ci"]["ci95"]
            if lo_a > hi_b or lo_b > hi_a:
                on_sr = f"{verdict(sr, 'Final SR')} ({sr * 100:+.1f} points, outside the 95 % intervals)"
            else:  # overlapping intervals: the rollouts cannot tell the two apart, whatever the sign
                on_sr = f"cannot be told apart from it on Final SR ({sr * 100:+.1f} points, within the 95 % intervals)"
            frozen = (
                f" {other['label']} keeps the base's velocity decoder frozen, so a skill whose actions that decoder "
                "cannot express is never learned by it: its gap rests on that, not on forgetting."
                if METHODS[name].decoder == "frozen"
                else ""
            )
            notes.append(
                f"- OrthoSkill vs {other['label']}: {on_sr}, "
                f"{verdict(mse, 'the median final held-out FVU')} ({-mse:+.4g}), "
                f"{verdict(rise, 'forgetting of old skills (mean FVU rise)')} ({-rise:+.4g}).{frozen}"
            )
    return notes


def summary_train_minutes(result: dict) -> float:
    """lerobot-train time of every distinct run (a shared stage counts once)."""
    runs = {
        str(s["checkpoint"]): s["train_seconds"]
        for chains in result["continual"].values()
        for c in chains
        for s in c["stages"]
    }
    runs.update({str(s["checkpoint"]): s["train_seconds"] for s in result["single"].values()})
    return sum(runs.values()) / 60
