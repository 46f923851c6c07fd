"""Continual-learning metrics of the paper (Sec. 5.1), on a success matrix ``R``.

``R[i][j]`` is the success rate on skill ``j`` after training skill ``i`` (0-based here, ``K × K``);
entries above the diagonal (skills not learned yet) are ignored and may be NaN.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def _as_matrix(success: Sequence[Sequence[float]] | np.ndarray) -> np.ndarray:
    matrix = np.asarray(success, dtype=np.float64)
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1] or matrix.shape[0] == 0:
        raise ValueError(f"R must be a non-empty square K × K matrix, got shape {matrix.shape}")
    lower = np.tril(matrix)
    if not np.isfinite(lower[np.tril_indices_from(matrix)]).all():
        raise ValueError("R has non-finite entries on or below the diagonal (skills already learned)")
    return matrix


def forward_transfer(success) -> float:
    """FWT = 1/K Σ_k R_{k,k}."""
    matrix = _as_matrix(success)
    return float(np.mean(np.diag(matrix)))


def negative_backward_transfer(success) -> float:
    """NBT = 1/(K−1) Σ_{k<K} 1/(K−k) Σ_{i>k} (R_{k,k} − R_{i,k}); 0 for a single skill."""
    matrix = _as_matrix(success)
    k_total = matrix.shape[0]
    if k_total == 1:
        return 0.0
    per_skill = [np.mean(matrix[k, k] - matrix[k + 1 :, k]) for k in range(k_total - 1)]
    return float(np.mean(per_skill))


def area_under_curve(success) -> float:
    """AUC = 1/K Σ_k 1/(K−k+1) Σ_{i≥k} R_{i,k}."""
    matrix = _as_matrix(success)
    k_total = matrix.shape[0]
    return float(np.mean([np.mean(matrix[k:, k]) for k in range(k_total)]))


def final_success_rate(success) -> float:
    """Final SR: mean success over all skills after the last stage."""
    matrix = _as_matrix(success)
    return float(np.mean(matrix[-1]))


def continual_metrics(success) -> dict[str, float]:
    return {
        "fwt": forward_transfer(success),
        "nbt": negative_backward_transfer(success),
        "auc": area_under_curve(success),
        "final_sr": final_success_rate(success),
    }


def over_orderings(matrices: Sequence) -> dict[str, dict[str, float]]:
    """Each metric as mean, (population) std and count ``n`` over the success matrices of several skill orderings."""
    if not matrices:
        raise ValueError("no success matrices to summarize")
    values = [continual_metrics(m) for m in matrices]
    return {
        key: {
            "mean": float(np.mean([v[key] for v in values])),
            "std": float(np.std([v[key] for v in values])),
            "n": len(values),
        }
        for key in values[0]
    }


def routing_confusion(counts) -> np.ndarray:
    """Row-normalize routing counts: ``counts[i][k]`` = decoder calls on skill ``i``'s episodes sent to expert
    ``k``. Rows with no calls stay zero."""
    matrix = np.asarray(counts, dtype=np.float64)
    if matrix.ndim != 2:
        raise ValueError(f"routing counts must be a 2-D matrix, got shape {matrix.shape}")
    totals = matrix.sum(axis=1, keepdims=True)
    return np.divide(matrix, totals, out=np.zeros_like(matrix), where=totals > 0)
