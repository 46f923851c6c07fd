"""Training-free routing rules for the decoder-expert bank: which skill's expert serves a sample.

The router's two rules (the functions that score features, and the statistics behind them), both built from one
skill's own data only (nothing replayed), both O(d · n) per skill:

* ``paper`` (the paper's, Sec. 4.3): ``k* = argmax_i Σ_t ‖x_t U_i‖²`` with ``U_i`` the top left singular vectors of
  the expert's accumulated gradient. Raw energies: a feature direction every skill shares (a bias, a large common
  mean) dominates them, and on a narrow base nothing is left to separate skills with.
* ``affine`` (the default): each skill is an affine subspace of the decoder's input space, its features' mean
  ``μ_i`` plus the top ``n`` principal directions ``V_i`` of its centred features; a sample goes to the skill whose
  subspace is nearest, ``k* = argmin_i Σ_t ‖(x_t − μ_i) − V_i V_iᵀ (x_t − μ_i)‖²``. Centring removes what all skills
  share; the residual (not the energy) compares skills of different spread fairly.

The ``affine`` statistics come from the same post-skill pass that computes ``G_k`` (a forward hook collects
:class:`FeatureMoments`), so they cost no extra pass over the data. The decoder that serves the chosen expert is
:class:`~lerobot_orthoskill.decoder.FeatureAwareMoEDecoder`. Everything here is pure torch.
"""

from __future__ import annotations

import torch
from torch import Tensor


# ---------------------------------------------------------------- the paper's rule
def routing_basis_from_gradient(gradient: Tensor, n_basis: int, rel_tol: float = 1e-6) -> Tensor:
    """Top-``n_basis`` left singular vectors of the expert gradient (paper layout ``d_in × d_out``).

    Directions whose singular value is below ``rel_tol·σ_max`` carry no skill signal; they are zeroed
    rather than kept as arbitrary unit vectors that would add spurious routing energy.
    """
    gradient = gradient.to(torch.float32)
    if not torch.isfinite(gradient).all():
        raise ValueError("decoder expert gradient has non-finite entries; check the loss and the data")
    u, s, _ = torch.linalg.svd(gradient, full_matrices=False)
    basis = torch.zeros(gradient.shape[0], n_basis, dtype=torch.float32, device=gradient.device)
    k = min(n_basis, s.numel())
    if k and s[0] > 0:
        keep = s[:k] > rel_tol * s[0]
        basis[:, :k] = u[:, :k] * keep
    return basis


def routing_energies(features: Tensor, bases: Tensor) -> Tensor:
    """Per-sample routing energies ``Σ_t ‖x_t U_i‖²`` → ``(B, K)``.

    ``features``: ``(B, d)`` or ``(B, T, d)``; ``bases``: ``(K, d, n)`` (zero columns add nothing).
    """
    num_experts, dim, n = bases.shape
    return routing_energies_side_by_side(
        features, bases.to(torch.float32).permute(1, 0, 2).reshape(dim, num_experts * n), n
    )


def routing_energies_side_by_side(features: Tensor, side_by_side: Tensor, n_basis: int) -> Tensor:
    """``Σ_t ‖x_t U_i‖²`` → ``(B, K)`` from the bases side by side, ``(d, K·n)``: one matmul for every expert.
    ``features``: ``(B, d)`` (one token) or ``(B, T, d)``."""
    batch = features.shape[0]
    projections = features.reshape(batch, -1, side_by_side.shape[0]).to(torch.float32) @ side_by_side
    return projections.view(batch, projections.shape[1], -1, n_basis).square().sum(dim=(1, 3))


def route(features: Tensor, bases: Tensor) -> Tensor:
    """``k* = argmax_i Σ_t ‖x_t U_i‖²`` per sample → ``(B,)`` long."""
    return routing_energies(features, bases).argmax(dim=-1)


# ---------------------------------------------------------------- the affine rule
class FeatureMoments:
    """Running first and second moments of feature vectors (float64), over every token of every sample seen."""

    def __init__(self, dim: int, device: torch.device | str | None = None) -> None:
        self.dim = dim
        self.count = 0
        self.sum = torch.zeros(dim, dtype=torch.float64, device=device)
        self.outer = torch.zeros(dim, dim, dtype=torch.float64, device=device)

    @torch.no_grad()
    def add(self, features: Tensor) -> None:
        if features.shape[-1] != self.dim:
            raise ValueError(f"features have {features.shape[-1]} dims, the moments {self.dim}")
        x = features.detach().reshape(-1, self.dim).to(self.sum.device, torch.float64)
        if not torch.isfinite(x).all():
            raise ValueError("decoder input features are not finite; check the data and the base")
        self.count += x.shape[0]
        self.sum += x.sum(0)
        self.outer += x.T @ x

    def affine_subspace(self, n_basis: int) -> tuple[Tensor, Tensor]:
        """``(μ (d,), V (d, n_basis))`` float32: the mean and the top principal directions of the centred features
        (columns beyond the data's rank are zero)."""
        if self.count == 0:
            raise ValueError("no decoder features were collected: the post-skill pass saw no batch")
        mean = self.sum / self.count
        covariance = self.outer / self.count - torch.outer(mean, mean)
        eigenvalues, eigenvectors = torch.linalg.eigh((covariance + covariance.T) / 2)  # ascending
        order = eigenvalues.flip(0)[:n_basis]
        basis = torch.zeros(self.dim, n_basis, dtype=torch.float64, device=mean.device)
        k = min(n_basis, self.dim)
        keep = order[:k] > max(float(eigenvalues[-1]), 0.0) * 1e-9
        basis[:, :k] = eigenvectors.flip(1)[:, :k] * keep
        return mean.to(torch.float32), basis.to(torch.float32)


#: The router scores narrow features through each skill's quadratic form, a ``(d+1)² × K`` matrix, when it holds at
#: most this many floats (d ≤ 255 at K = 16): four ops per chunk, where the per-token form takes a dozen and a small
#: base's router pays in dispatches, not arithmetic. Wider features use the per-token form (memory ~ d·K·n).
QUADRATIC_FORM_MAX_FLOATS = 1 << 20


def affine_terms(means: Tensor, bases: Tensor) -> tuple:
    """What :func:`affine_scores` needs of the statistics, precomputed once (the decoder caches it), float32.

    ``("quadratic", Q)`` for narrow features: the residual is the quadratic form
    ``(x − μ_i)ᵀ(I − V_iV_iᵀ)(x − μ_i) = x̃ᵀ Q_i x̃`` of ``x̃ = [x, 1]``, and ``Q`` holds every ``Q_i`` flattened side by
    side, ``((d+1)², K)``, so the token average is one Gram matrix and one matmul. Otherwise ``("per_token",
    [μᵀ | V_1 … V_K], μ_i V_i, ‖μ_i‖²)``: ``(d, K + K·n)``, ``(K, n)`` and ``(K,)``, one matmul of every token against
    every skill's mean and basis."""
    num_skills, dim, n = bases.shape
    means, bases = means.to(torch.float32), bases.to(torch.float32)
    if (dim + 1) ** 2 * num_skills <= QUADRATIC_FORM_MAX_FLOATS:
        projector = torch.eye(dim, dtype=torch.float32, device=bases.device) - bases @ bases.transpose(1, 2)
        shift = -torch.einsum("kde,ke->kd", projector, means)  # −(I − V Vᵀ) μ
        forms = torch.zeros(num_skills, dim + 1, dim + 1, dtype=torch.float32, device=bases.device)
        forms[:, :dim, :dim] = projector
        forms[:, :dim, dim] = shift
        forms[:, dim, :dim] = shift
        forms[:, dim, dim] = -(means * shift).sum(-1)  # μᵀ(I − V Vᵀ)μ
        return ("quadratic", forms.reshape(num_skills, -1).T.contiguous())
    side_by_side = torch.cat([means.T, bases.permute(1, 0, 2).reshape(dim, num_skills * n)], dim=1).contiguous()
    return ("per_token", side_by_side, torch.einsum("kd,kdn->kn", means, bases), means.square().sum(-1))


def affine_scores_from_terms(features: Tensor, terms: tuple) -> Tensor:
    """:func:`affine_scores` from :func:`affine_terms` (the router runs it once per chunk, in few ops)."""
    x = features.to(torch.float32)
    if x.ndim == 2:
        x = x.unsqueeze(1)
    if terms[0] == "quadratic":
        # −(1/T) Σ_t x̃_tᵀ Q_i x̃_t = −⟨Σ_t x̃_t x̃_tᵀ, Q_i⟩ / T
        augmented = torch.nn.functional.pad(x, (0, 1), value=1.0)
        gram = torch.bmm(augmented.transpose(1, 2), augmented)
        return torch.mm(gram.view(x.shape[0], -1), terms[1]).div_(-x.shape[1])
    _, side_by_side, offsets, mean_sq = terms
    num_skills, n = offsets.shape
    projected = x @ side_by_side  # (B, T, K + K·n)
    deviation = projected[..., num_skills:].unflatten(-1, (num_skills, n)) - offsets  # (x_t − μ_i)V_i
    # per token ‖(x_t − μ_i)V_i‖² + 2 x_t·μ_i − ‖x_t‖², then −‖μ_i‖²: −(‖x_t − μ_i‖² − ‖(x_t − μ_i)V_i‖²) averaged
    kept = torch.add(torch.linalg.vecdot(deviation, deviation), projected[..., :num_skills], alpha=2)
    return (kept - torch.linalg.vecdot(x, x).unsqueeze(-1)).mean(dim=1) - mean_sq


def affine_scores(features: Tensor, means: Tensor, bases: Tensor) -> Tensor:
    """``-Σ_t ‖(x_t − μ_i) − V_i V_iᵀ (x_t − μ_i)‖² / T`` per sample and skill → ``(B, K)`` float32 (higher is nearer).

    ``features`` ``(B, d)`` or ``(B, T, d)``; ``means`` ``(K, d)``; ``bases`` ``(K, d, n)`` with orthonormal (or
    zero) columns. Expanded so that it costs two matmuls, with no ``(B, T, K, d)`` intermediate:
    ``‖x − μ‖² − ‖(x − μ)V‖²`` with ``(x − μ)V = xV − μV``."""
    return affine_scores_from_terms(features, affine_terms(means, bases))
