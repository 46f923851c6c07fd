"""Skill subspaces: the orthonormal basis M of input directions used by past skills (paper Sec. 4.1).

Layout convention. The paper writes a linear layer as ``y = x W`` with ``W ∈ R^{d_in × d_out}``; torch
stores ``weight`` as ``(d_out, d_in)``. Every function here takes gradients in the *paper* layout,
``G ∈ R^{d_in × d_out}`` (i.e. ``weight.grad.T``), so left singular vectors live in the input space.
:func:`input_space_gradient` converts a torch weight gradient.

All linear algebra runs in float32 whatever the model dtype: bf16 SVDs lose the tail of the spectrum
that the energy criterion (Eq. 2) needs, and the bases are reused for the whole life of the model.
"""

from __future__ import annotations

import functools
import logging
import math
import warnings
from dataclasses import dataclass, field

import torch
from torch import Tensor

logger = logging.getLogger(__name__)

# A column that keeps less than this fraction of its norm after projection off M is mostly inside
# M already: it is not a new direction and is dropped rather than re-normalized into noise.
_NEW_DIRECTION_MIN_NORM = 0.5
#: Orthonormality drift above this (max-abs of MᵀM − I) triggers a full re-orthonormalization.
ORTHONORMAL_TOL = 1e-5


#: The randomized SVD serves matrices whose smaller side is at least this (below it the exact SVD is as fast, and the
#: small bases of the tests and the CPU benchmark keep it) and whose sketch is at most this share of that side.
RANDOMIZED_MIN_SIDE = 512
RANDOMIZED_MAX_SKETCH_SHARE = 1 / 4
#: The growth's first sketch: Eq. 2's ``m`` is a handful of directions per layer and skill (7 median, 16 at most on
#: the real-size SmolVLA's gradients, perf/real_size.json), which this settles in 158 of 163 layers there; a larger
#: ``m`` takes a sketch of :data:`RANDOMIZED_MAX_SKETCH_SHARE` of the smaller side, then the full spectrum.
GROWTH_FIRST_SKETCH = 64
#: Power iterations of the randomized range finder (accumulated gradients' spectra decay fast: perf/real_size.json).
RANDOMIZED_POWER_ITERATIONS = 2


def randomized_applies(shape: tuple[int, ...], sketch: int) -> bool:
    """Whether a ``sketch``-column randomized SVD pays on a matrix of ``shape`` (see :data:`RANDOMIZED_MIN_SIDE`)."""
    smaller = min(shape)
    return smaller >= RANDOMIZED_MIN_SIDE and sketch <= RANDOMIZED_MAX_SKETCH_SHARE * smaller


def all_finite(tensor: Tensor) -> bool:
    """Whether every entry of ``tensor`` is finite. A NaN or inf entry makes the sum non-finite, and one sum runs
    at memory speed where ``isfinite().all()`` writes a mask first (20× slower on a 960 × 2560 gradient); only a
    non-finite sum, which finite entries can also give by overflowing, is checked entry by entry."""
    return bool(torch.isfinite(tensor.sum())) or bool(torch.isfinite(tensor).all())


def squared_norm(matrix: Tensor) -> Tensor:
    """``‖matrix‖²_F`` as a float64 scalar tensor, without a float64 copy of the matrix."""
    matrix = matrix.to(torch.float32)
    # float32 column (or row) norms along the side contiguous in memory, one pass without a temporary, then their
    # squares summed in float64: ~4e-8 relative on the real-size gradients, 3-20x faster than squaring then summing
    # (which wrote a copy, and along the strided side of a transposed gradient took 27 ms for 12288 x 960)
    along = 0 if matrix.stride(0) <= matrix.stride(1) else 1
    return torch.linalg.vector_norm(matrix, dim=along).to(torch.float64).square().sum()


def orthonormal_rows(rows: Tensor, passes: int = 2) -> tuple[Tensor, Tensor]:
    """``(Q, R)`` with ``rows = Rᵀ Q``: float32 rows spanning those of ``rows`` (q × d, q ≤ d), orthonormal to
    round-off with the default two passes, and the q × q upper-triangular ``R`` (float64) of the QR of ``rowsᵀ``.

    Cholesky QR, GEMM-shaped where Householder QR works column by column (3–5× faster on a 136 × 2048 sketch). The
    first pass factors the float64 Gram matrix and leaves an orthonormality error of about 1e-16·cond(rows)²: enough
    to keep a power iteration's sketch well conditioned (``passes=1``). The second pass (CholeskyQR2, Fukaya et al.
    2014) removes it; the Gram matrix it factors is near the identity, so float32 serves. Rows too ill-conditioned
    for the float64 Gram (a gradient of lower rank than the sketch, or a power iteration's steep spectrum: condition
    1e10–1e11 on the real-size gradients, where about half the factorizations fail) take Householder QR; where the
    first factorization succeeds that far out, the second pass still returns rows orthonormal to 2e-6 there."""
    wide = rows.to(torch.float64)
    factor, failed = torch.linalg.cholesky_ex(wide @ wide.T)  # lower: Gram = L Lᵀ, so rows = L Q
    if not failed:
        q = torch.linalg.solve_triangular(factor, wide, upper=False).to(torch.float32)
        if passes == 1:
            return q, factor.T
        second, failed = torch.linalg.cholesky_ex(q @ q.T)
        if not failed:
            return torch.linalg.solve_triangular(second, q, upper=False), second.T.to(torch.float64) @ factor.T
    householder_q, householder_r = torch.linalg.qr(rows.T)
    return householder_q.T, householder_r.to(torch.float64)


@functools.lru_cache(maxsize=8)
def _gaussian_sketch(length: int, sketch: int, seed: int, device: torch.device) -> Tensor:
    """The seeded ``length × sketch`` Gaussian that starts a randomized SVD. Every layer of a shape draws the same
    one, so it is drawn once (1 ms a layer at real size); callers only read it."""
    generator = torch.Generator(device=device).manual_seed(seed)
    return torch.randn(length, sketch, generator=generator, device=device, dtype=torch.float32)


def randomized_svd(
    matrix: Tensor,
    sketch: int,
    power_iterations: int = RANDOMIZED_POWER_ITERATIONS,
    seed: int = 0,
    energy: Tensor | float | None = None,
    basis: Tensor | None = None,
) -> tuple[Tensor, Tensor, float | None]:
    """``(U (d × sketch), σ (sketch,), outside)``: the top left singular vectors and values of ``matrix`` (d × n,
    float32) from a seeded Gaussian sketch (Halko et al.'s range finder with power iterations, then Rayleigh-Ritz),
    and ``outside``, the energy the sketch's span misses (0 when it holds the whole range), computed from ``energy``
    (the matrix's ``‖·‖²_F``, which the caller has summed); ``None`` when no ``energy`` is given.

    Subspace iteration on the Gram matrix of the smaller side (``M Mᵀ`` for a wide matrix, ``Mᵀ M`` for a tall
    one): only that side's sketch is orthonormalized, once a pass (:func:`orthonormal_rows`), and a tall matrix's
    ``U`` takes one more of ``M V`` at the end. The sketches are kept as rows (sketch × d, sketch × n), so every
    product is a short-wide matrix times the big one, which BLAS runs 1.2–1.6× faster than the big one times a
    tall-thin matrix when the big one is a transposed view (as a torch weight gradient in the paper's layout is).
    The small ``sketch × sketch`` decomposition runs in float64, so its smallest values keep their precision. Matrix
    products do the work: the flop count is ``2·(2·power_iterations + 2)·d·n·sketch``.

    ``basis`` (d × m, orthonormal): decompose ``(I − basis basisᵀ) matrix`` without forming it, the projection
    applied to the thin sketches instead (``4·m·d·sketch`` flops a pass, against ``4·m·d·n`` once for the projected
    matrix); ``energy`` is then the projected matrix's."""
    matrix = matrix.to(torch.float32)
    if basis is not None and basis.shape[1] == 0:
        basis = None
    if basis is not None:
        basis = basis.to(device=matrix.device, dtype=torch.float32)

    def off_basis(rows: Tensor) -> Tensor:  # (I − M Mᵀ) on the d side, applied to sketch rows
        return rows if basis is None else rows - (rows @ basis) @ basis.T

    def gaussian(length: int) -> Tensor:  # the draws of a (length × sketch) Gaussian, as rows
        return _gaussian_sketch(length, sketch, seed, matrix.device).T

    d, n = matrix.shape
    transposed = matrix.T

    # a pass's sketch only has to stay well conditioned; the last one's rows must be orthonormal for Rayleigh-Ritz
    def passes(iteration: int) -> int:
        return 2 if iteration == power_iterations else 1

    if d <= n:  # iterate on the d side: the rows of q span the top left singular subspace
        q = orthonormal_rows(off_basis(gaussian(n) @ transposed), passes(0))[0]
        for iteration in range(1, power_iterations + 1):
            q = orthonormal_rows(off_basis((q @ matrix) @ transposed), passes(iteration))[0]
        q = off_basis(q)  # in the projection's range to round-off already; kept there exactly enough
        projected = (q @ matrix).to(torch.float64)  # sketch × n
        eigenvalues, eigenvectors = torch.linalg.eigh(projected @ projected.T)  # ascending
        eigenvalues, eigenvectors = eigenvalues.flip(0).clamp_min(0.0), eigenvectors.flip(1)
        u, sigma = (eigenvectors.T.to(torch.float32) @ q).T, eigenvalues.sqrt()
    else:  # tall: iterate on the n side (the rows of v span the top right singular subspace), then U from M v = Q R
        v = orthonormal_rows(off_basis(gaussian(d)) @ matrix, passes(0))[0]
        for iteration in range(1, power_iterations + 1):
            v = orthonormal_rows(off_basis(v @ transposed) @ matrix, passes(iteration))[0]
        projected = off_basis(v @ transposed)  # sketch × d: (M v)ᵀ
        q, r = orthonormal_rows(projected)  # M v = qᵀ r, so its left singular vectors are qᵀ times r's
        eigenvalues, left = torch.linalg.eigh(r @ r.T)  # r's left singular vectors, σ² ascending
        sigma, left = eigenvalues.flip(0).clamp_min(0.0).sqrt(), left.flip(1)
        u = (left.T.to(torch.float32) @ q).T
    outside = None if energy is None else float((energy - projected.to(torch.float64).square().sum()).clamp_min(0.0))
    return u.contiguous(), sigma.to(torch.float32), outside


def exact_svd(matrix: Tensor, columns: int | None = None) -> tuple[Tensor, Tensor]:
    """``(U, σ)`` of ``matrix`` (float32), every singular value and the first ``columns`` left vectors (default:
    all). At or above :data:`RANDOMIZED_MIN_SIDE` from the float64 Gram matrix of the smaller side and its symmetric
    eigendecomposition (several times faster than LAPACK's SVD there, and σ keeps float64 precision); below it,
    ``torch.linalg.svd``."""
    if min(matrix.shape) < RANDOMIZED_MIN_SIDE:
        u, s, _ = torch.linalg.svd(matrix.to(torch.float32), full_matrices=False)
        return (u if columns is None else u[:, :columns]), s
    wide = matrix.to(torch.float64)
    if wide.shape[0] <= wide.shape[1]:
        eigenvalues, eigenvectors = torch.linalg.eigh(wide @ wide.T)
        s = eigenvalues.flip(0).clamp_min(0.0).sqrt()
        u = eigenvectors.flip(1)[:, : columns or None]
    else:  # tall: the right vectors from the small Gram, then U = M V / σ for the columns asked for
        eigenvalues, eigenvectors = torch.linalg.eigh(wide.T @ wide)
        s = eigenvalues.flip(0).clamp_min(0.0).sqrt()
        k = s.numel() if columns is None else min(columns, s.numel())
        live = s[:k] > s[0] * 1e-12 if s.numel() else s[:k] > 0
        u = torch.zeros(wide.shape[0], k, dtype=torch.float64, device=wide.device)
        u[:, live] = (wide @ eigenvectors.flip(1)[:, :k][:, live]) / s[:k][live]
    return u.to(torch.float32), s.to(torch.float32)


class SubspaceCapacityWarning(UserWarning):
    """A layer's input space is full: later skills have no direction left to adapt it."""


def input_space_gradient(weight_grad: Tensor) -> Tensor:
    """Torch weight gradient ``(d_out, d_in)`` → paper-layout gradient ``(d_in, d_out)`` in float32."""
    if weight_grad.ndim != 2:
        raise ValueError(f"expected a 2-D weight gradient, got shape {tuple(weight_grad.shape)}")
    return weight_grad.detach().to(torch.float32).T


def project_off(matrix: Tensor, basis: Tensor) -> Tensor:
    """``(I − M Mᵀ) X``: the part of ``matrix`` (d_in × n) orthogonal to ``basis`` (d_in × m)."""
    matrix = matrix.to(torch.float32)
    if basis.shape[1] == 0:
        return matrix.clone()
    basis = basis.to(device=matrix.device, dtype=torch.float32)
    return matrix - basis @ (basis.T @ matrix)


def energy_share(matrix: Tensor, basis: Tensor, total: Tensor | None = None) -> float:
    """``‖Mᵀ X‖² / ‖X‖²``: the share of ``matrix``'s energy (d_in × n) inside ``span(basis)`` (orthonormal
    columns); 0 for an empty basis or a zero matrix. ``total``: ``‖X‖²`` where the caller has summed it."""
    matrix = matrix.to(torch.float32)
    total = squared_norm(matrix) if total is None else total
    if basis.shape[1] == 0 or total <= 0:
        return 0.0
    basis = basis.to(device=matrix.device, dtype=torch.float32)
    return float(squared_norm(basis.T @ matrix) / total)


def orthonormalize_against(columns: Tensor, basis: Tensor, min_norm: float = _NEW_DIRECTION_MIN_NORM) -> Tensor:
    """Orthonormal columns spanning the part of ``columns`` outside ``basis``.

    Two projection passes ("twice is enough") make the result orthogonal to ``basis`` to machine
    precision even when ``basis`` is large; columns that were mostly inside ``basis`` (norm below
    ``min_norm`` after projection, for unit input columns) are dropped, so the result may have fewer
    columns than the input.
    """
    columns = columns.to(torch.float32)
    if columns.shape[1] == 0:
        return columns
    residual = project_off(project_off(columns, basis), basis)
    keep = residual.norm(dim=0) >= min_norm * columns.norm(dim=0).clamp_min(torch.finfo(torch.float32).tiny)
    residual = residual[:, keep]
    if residual.shape[1] == 0:
        return residual
    q, r = torch.linalg.qr(residual)
    # QR can still meet dependent columns (two picks pointing the same way): drop them.
    independent = r.diagonal().abs() > 1e-4 * r.diagonal().abs().max()
    q = q[:, independent]
    return project_off(q, basis) if basis.shape[1] else q


def orthonormality_error(basis: Tensor) -> float:
    """max |MᵀM − I|; 0 for an empty basis."""
    if basis.shape[1] == 0:
        return 0.0
    gram = basis.T @ basis
    return (gram - torch.eye(gram.shape[0], device=gram.device, dtype=gram.dtype)).abs().max().item()


def orthonormality_defect(basis: Tensor, probes: int = 8, seed: int = 0) -> float:
    """How far ``basis`` is from orthonormal columns, in O(d·r·probes) instead of the O(d·r²) of forming MᵀM.

    The larger of the columns' ``max |‖m_j‖² − 1|`` and ``max ‖(MᵀM − I) v‖ / ‖v‖`` over ``probes`` fixed random
    vectors ``v``: about 1e-6 for a float32 basis grown here, 1 or more for a damaged one. One pass over ``basis``
    in cache-sized row blocks, so every load of a billion-parameter checkpoint can afford it
    (``python -m orthoskill_bench.perf.checkpoint_integrity``).
    """
    if basis.shape[1] == 0:
        return 0.0
    basis = basis.to(torch.float32)
    rank = basis.shape[1]
    generator = torch.Generator(device="cpu").manual_seed(seed)
    v = torch.randn(rank, probes, generator=generator).to(basis.device)
    gram_v = torch.zeros_like(v)
    squared_norms = torch.zeros(rank, device=basis.device)
    for block in basis.split(max(1, (1 << 18) // rank)):
        gram_v.addmm_(block.T, block @ v)
        squared_norms.add_((block * block).sum(dim=0))
    column_defect = (squared_norms - 1).abs().max().item()
    probe_defect = ((gram_v - v).norm(dim=0) / v.norm(dim=0)).max().item()
    defect = max(column_defect, probe_defect)
    return defect if math.isfinite(defect) else math.inf  # (NaN compares False with any tolerance)


def energy_rank(gradient: Tensor, basis: Tensor, threshold: float) -> tuple[int, Tensor, Tensor, float]:
    """Eq. 2: the fewest new directions ``m`` such that

    ``(‖Proj_{U_{1:m}}(Ĝ)‖² + ‖Proj_M(G)‖²) / ‖G‖² ≥ threshold``, with ``Ĝ = (I − MMᵀ) G``.

    Returns ``(m, U, captured_energy, energy_already_in_basis)`` where ``U`` holds the top left singular vectors of
    Ĝ (descending σ; at least ``m`` of them) and ``captured_energy[j]`` is the left-hand side with ``m = j``
    (``captured_energy[0]`` is the energy M already holds).

    Layers whose smaller side is at least :data:`RANDOMIZED_MIN_SIDE` first try randomized SVDs (a
    :data:`GROWTH_FIRST_SKETCH`-column sketch, then a larger one if ``m`` lies beyond it): the Ritz values bound
    the exact captured energy from below, and with the energy the sketch misses from above (Ky Fan), so when that
    bracket leaves one ``m``, it is the exact one. Otherwise, and on small layers, the whole spectrum
    (:func:`exact_svd`).
    """
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"energy threshold must be in (0, 1], got {threshold}")
    gradient = gradient.to(torch.float32)
    if not all_finite(gradient):
        raise ValueError("accumulated gradient has non-finite entries; check the loss and the data (NaN/inf)")
    if min(gradient.shape) >= RANDOMIZED_MIN_SIDE:
        return _energy_rank_large(gradient, basis, threshold)
    # small layers: float32 throughout, as every basis of the tests and the CPU benchmark was grown
    residual = project_off(gradient, basis)
    total = gradient.square().sum()
    u, s, _ = torch.linalg.svd(residual, full_matrices=False)
    if total <= 0:
        zero = torch.zeros(1, dtype=torch.float32, device=gradient.device)
        return 0, u, zero, 1.0
    in_basis = (total - residual.square().sum()).clamp_min(0.0)
    captured = torch.cat([in_basis.reshape(1), in_basis + torch.cumsum(s.square(), 0)]) / total
    reached = torch.nonzero(captured >= threshold)
    # float32 round-off can leave the full spectrum a hair under a threshold near 1: take it all.
    m = int(reached[0, 0]) if reached.numel() else s.numel()
    return m, u, captured, float(captured[0])


def _energy_rank_large(gradient: Tensor, basis: Tensor, threshold: float) -> tuple[int, Tensor, Tensor, float]:
    """:func:`energy_rank` at or above :data:`RANDOMIZED_MIN_SIDE`: energies summed in float64, the randomized
    bracket first, the float64 Gram spectrum when the bracket does not settle ``m``. The projection off ``basis``
    is applied to the sketches (:func:`randomized_svd`), and ``Ĝ`` is formed only for the full spectrum: a copy of
    the layer's size and two passes over it that a later skill's growth otherwise paid on every layer."""
    total = squared_norm(gradient)
    if total <= 0:  # a layer the skill's loss never reached: nothing to add, and no spectrum to take
        no_directions = torch.zeros(gradient.shape[0], 0, dtype=torch.float32, device=gradient.device)
        return 0, no_directions, torch.zeros(1, dtype=torch.float32, device=gradient.device), 1.0
    if basis.shape[1] == 0:
        in_basis, basis = torch.zeros((), dtype=torch.float64, device=gradient.device), None
    else:
        basis = basis.to(device=gradient.device, dtype=torch.float32)
        in_basis = squared_norm(basis.T @ gradient).clamp_max(total)  # ‖Proj_M G‖² = ‖Mᵀ G‖², M orthonormal
    residual_energy = total - in_basis  # ‖Ĝ‖²

    def cumulative(s: Tensor) -> Tensor:
        return torch.cat([in_basis.reshape(1), in_basis + torch.cumsum(s.to(torch.float64).square(), 0)]) / total

    largest = int(RANDOMIZED_MAX_SKETCH_SHARE * min(gradient.shape))
    for sketch in sorted({min(GROWTH_FIRST_SKETCH, largest), largest}):
        u, s, outside = randomized_svd(gradient, sketch, energy=residual_energy, basis=basis)
        captured = cumulative(s)
        reached = torch.nonzero(captured >= threshold)
        if reached.numel():
            m = int(reached[0, 0])
            # exact captured[j] lies in [captured[j], captured[j] + outside / total]: one m fits both ends
            if m == 0 or float(captured[m - 1]) + outside / float(total) < threshold:
                return m, u, captured.to(torch.float32), float(captured[0])
            break  # the bracket is open inside this sketch: the full spectrum decides
    u, s = exact_svd(gradient if basis is None else project_off(gradient, basis))
    captured = cumulative(s)
    reached = torch.nonzero(captured >= threshold)
    m = int(reached[0, 0]) if reached.numel() else s.numel()
    return m, u, captured.to(torch.float32), float(captured[0])


@dataclass
class GrowthReport:
    """What one :meth:`SkillSubspace.grow` call did."""

    added: int
    requested: int
    energy_in_basis_before: float
    energy_captured_after: float
    rank_after: int
    saturated: bool


@dataclass
class SkillSubspace:
    """The orthonormal basis ``M`` (``dim × m``, float32) of one adapted layer's input space.

    ``skill_dims[k]`` is the number of directions skill ``k`` added (``m_k`` in the paper).
    """

    dim: int
    basis: Tensor = field(default=None)  # type: ignore[assignment]
    skill_dims: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.dim <= 0:
            raise ValueError(f"subspace dimension must be positive, got {self.dim}")
        if self.basis is None:
            self.basis = torch.zeros(self.dim, 0, dtype=torch.float32)
        if self.basis.ndim != 2 or self.basis.shape[0] != self.dim:
            raise ValueError(f"basis must be ({self.dim}, m), got {tuple(self.basis.shape)}")
        if self.basis.shape[1] > self.dim:
            raise ValueError(f"basis has {self.basis.shape[1]} columns but the space has only {self.dim} dimensions")
        self.basis = self.basis.to(torch.float32)
        if sum(self.skill_dims) != self.rank:
            raise ValueError(f"skill_dims {self.skill_dims} do not sum to the basis rank {self.rank}")

    @property
    def rank(self) -> int:
        return int(self.basis.shape[1])

    @property
    def capacity_left(self) -> int:
        return self.dim - self.rank

    @property
    def occupancy(self) -> float:
        """This layer's share of SOR: m / d_in."""
        return self.rank / self.dim

    def copy(self) -> SkillSubspace:
        return SkillSubspace(self.dim, self.basis.clone(), list(self.skill_dims))

    def grow(self, gradient: Tensor, threshold: float) -> GrowthReport:
        """Add the fewest directions of ``(I − MMᵀ)G`` that reach the energy ``threshold`` (Eq. 2).

        Never exceeds ``dim``: when the threshold takes every direction that is left, the subspace is
        full, a :class:`SubspaceCapacityWarning` is issued and the report says ``saturated``. The basis is kept
        orthonormal (re-orthonormalized if round-off drifts).
        """
        self._check_rows(gradient)
        basis = self.basis.to(gradient.device)
        requested, u, captured, before = energy_rank(gradient, basis, threshold)
        take = min(requested, self.capacity_left)
        # In exact arithmetic Ĝ has rank ≤ capacity_left, so "saturated" means: this skill used up
        # every direction left, and later skills get no room in this layer (their LoRA A is zero).
        saturated = requested > 0 and requested >= self.capacity_left
        if saturated:
            warnings.warn(
                f"subspace of dim {self.dim} is now full: the energy threshold {threshold} took all "
                f"{self.capacity_left} directions that were left, so later skills cannot adapt this layer; "
                "lower the threshold for this role or layer, or adapt fewer skills",
                SubspaceCapacityWarning,
                stacklevel=2,
            )
        new = orthonormalize_against(u[:, :take], basis)
        basis = torch.cat([basis, new], dim=1)
        if orthonormality_error(basis) > ORTHONORMAL_TOL:
            logger.debug("re-orthonormalizing a basis of rank %d after drift", basis.shape[1])
            basis = torch.linalg.qr(basis).Q
        self.basis = basis
        self.skill_dims.append(int(new.shape[1]))
        after = float(captured[min(take, captured.numel() - 1)])
        return GrowthReport(
            added=int(new.shape[1]),
            requested=requested,
            energy_in_basis_before=before,
            energy_captured_after=after,
            rank_after=self.rank,
            saturated=saturated,
        )

    def _check_rows(self, gradient: Tensor) -> None:
        if gradient.ndim != 2 or gradient.shape[0] != self.dim:
            raise ValueError(
                f"expected a gradient of shape ({self.dim}, d_out) in the paper's (d_in × d_out) layout, got "
                f"{tuple(gradient.shape)}; convert torch weight gradients with input_space_gradient()"
            )


def subspace_occupancy_ratio(subspaces: list[SkillSubspace] | tuple[SkillSubspace, ...]) -> float:
    """SOR = Σ_ℓ Σ_k m_k^ℓ / Σ_ℓ d_in^ℓ over the given layers (0 when there are none)."""
    total = sum(s.dim for s in subspaces)
    return sum(s.rank for s in subspaces) / total if total else 0.0
