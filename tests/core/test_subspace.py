"""Properties of the skill subspace (Eq. 1–2) on random data."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from lerobot_orthoskill.subspace import (
    SkillSubspace,
    SubspaceCapacityWarning,
    energy_rank,
    input_space_gradient,
    orthonormality_defect,
    orthonormality_error,
    project_off,
    subspace_occupancy_ratio,
)


def random_orthonormal(dim, m, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.linalg.qr(torch.randn(dim, m, generator=g)).Q


def low_rank_gradient(dim, d_out, rank, seed, decay=0.5):
    g = torch.Generator().manual_seed(seed)
    u = torch.linalg.qr(torch.randn(dim, rank, generator=g)).Q
    v = torch.linalg.qr(torch.randn(d_out, rank, generator=g)).Q
    s = decay ** torch.arange(rank, dtype=torch.float32)
    return u @ torch.diag(s) @ v.T


@settings(max_examples=25, deadline=None)
@given(dim=st.integers(4, 40), m=st.integers(0, 40), d_out=st.integers(1, 30), seed=st.integers(0, 10_000))
def test_projection_is_idempotent_and_orthogonal_to_basis(dim, m, d_out, seed):
    m = min(m, dim)
    basis = random_orthonormal(dim, m, seed) if m else torch.zeros(dim, 0)
    x = torch.randn(dim, d_out, generator=torch.Generator().manual_seed(seed + 1))
    once = project_off(x, basis)
    twice = project_off(once, basis)
    torch.testing.assert_close(twice, once, atol=1e-5, rtol=1e-5)
    if m:
        assert (basis.T @ once).abs().max() < 1e-4


@settings(max_examples=25, deadline=None)
@given(
    dim=st.integers(8, 48),
    skills=st.integers(1, 4),
    threshold=st.sampled_from([0.5, 0.9, 0.99, 0.9999]),
    seed=st.integers(0, 10_000),
)
def test_growth_keeps_basis_orthonormal_and_meets_energy_bound(dim, skills, threshold, seed):
    space = SkillSubspace(dim)
    for k in range(skills):
        grad = low_rank_gradient(dim, 12, rank=min(6, dim), seed=seed + k)
        report = space.grow(grad, threshold)
        assert orthonormality_error(space.basis) < 1e-5
        assert space.rank <= dim
        if not report.saturated:
            # Eq. 2 holds for the grown basis: the energy of G captured by M_k reaches the threshold.
            captured = (space.basis.T @ grad).square().sum() / grad.square().sum()
            assert captured >= threshold - 1e-4
    assert sum(space.skill_dims) == space.rank


def test_energy_rank_counts_energy_already_in_the_basis():
    # G lies wholly inside M: no new direction is needed, however strict the threshold.
    basis = random_orthonormal(10, 3, 0)
    grad = basis @ torch.randn(3, 5)
    m, _, captured, before = energy_rank(grad, basis, 0.9999)
    assert m == 0
    assert before == pytest.approx(1.0, abs=1e-5)
    assert captured[0] == pytest.approx(1.0, abs=1e-5)


def test_energy_rank_is_the_fewest_directions():
    # Singular values 8, 4, 2, 1 (energies 64, 16, 4, 1 of 85): 0.9 needs 2 directions, 0.99 needs 4.
    u = random_orthonormal(20, 4, 1)
    v = random_orthonormal(6, 4, 2)
    grad = u @ torch.diag(torch.tensor([8.0, 4.0, 2.0, 1.0])) @ v.T
    empty = torch.zeros(20, 0)
    assert energy_rank(grad, empty, 0.75)[0] == 1
    assert energy_rank(grad, empty, 0.9)[0] == 2
    assert energy_rank(grad, empty, 0.99)[0] == 4


def test_grow_is_float32_whatever_the_gradient_dtype():
    space = SkillSubspace(16)
    space.grow(low_rank_gradient(16, 8, 4, 0).to(torch.bfloat16), 0.99)
    assert space.basis.dtype == torch.float32


def test_capacity_is_never_exceeded_and_says_so():
    dim = 6
    g = torch.Generator().manual_seed(0)
    space = SkillSubspace(dim, basis=random_orthonormal(dim, 4, 1), skill_dims=[4])
    with pytest.warns(SubspaceCapacityWarning, match="full"):
        # A full-rank gradient with a strict threshold takes the two directions left.
        report = space.grow(torch.randn(dim, 20, generator=g), 1.0)
    assert report.saturated and report.added == 2 and space.rank == dim
    # Once full, growth adds nothing and the basis stays square orthonormal.
    report = space.grow(torch.randn(dim, 20, generator=g), 0.99)
    assert report.added == 0 and space.rank == dim
    assert orthonormality_error(space.basis) < 1e-5
    with pytest.raises(ValueError, match="only 6 dimensions"):
        SkillSubspace(dim, basis=torch.zeros(dim, 7), skill_dims=[7])


def test_gradient_layout_is_checked():
    space = SkillSubspace(8)
    with pytest.raises(ValueError, match="input_space_gradient"):
        space.grow(torch.randn(3, 8), 0.9)
    assert input_space_gradient(torch.randn(3, 8)).shape == (8, 3)


def test_non_finite_gradient_is_a_clear_error():
    with pytest.raises(ValueError, match="non-finite"):
        SkillSubspace(4).grow(torch.full((4, 2), float("nan")), 0.9)


def test_sor_is_dims_over_inputs():
    a, b = SkillSubspace(10), SkillSubspace(30)
    a.grow(low_rank_gradient(10, 5, 2, 0, decay=1.0), 0.999)
    b.grow(low_rank_gradient(30, 5, 4, 1, decay=1.0), 0.999)
    assert subspace_occupancy_ratio([a, b]) == pytest.approx((a.rank + b.rank) / 40)
    assert (a.rank, b.rank) == (2, 4)


@pytest.mark.parametrize(("dim", "m"), [(64, 1), (64, 29), (300, 300), (2048, 5)])
def test_the_probe_orthonormality_check_passes_bases_and_catches_damage(dim, m):
    basis = random_orthonormal(dim, m, seed=dim + m)
    assert orthonormality_defect(basis) < 1e-5
    damaged = basis.clone()
    damaged[3, m // 2] = 2.4e5  # a flipped byte in the middle of a basis tensor
    assert orthonormality_defect(damaged) > 1e3
    stretched = basis.clone()
    stretched[:, -1] *= 1.01  # one column off unit norm by 1 %
    assert orthonormality_defect(stretched) > 1e-2
    if m > 1:  # two columns tilted towards each other: unit norms, not orthogonal
        tilted = basis.clone()
        tilted[:, 0] = (basis[:, 0] + 0.1 * basis[:, 1]) / (1 + 0.01) ** 0.5
        assert orthonormality_error(tilted) > 0.09 and orthonormality_defect(tilted) > 1e-2
    nan = basis.clone()
    nan[0, 0] = float("nan")
    assert orthonormality_defect(nan) == float("inf")
    assert orthonormality_defect(torch.zeros(dim, 0)) == 0.0


def _float64_reference(gradient, basis, threshold):
    """Eq. 2 in float64 with LAPACK's SVD: the reference the large-layer path must agree with."""
    g = gradient.double()
    residual = g - basis.double() @ (basis.double().T @ g)
    u, s, _ = torch.linalg.svd(residual, full_matrices=False)
    total = g.square().sum()
    captured = torch.cat(
        [(total - residual.square().sum()).reshape(1), total - residual.square().sum() + s.square().cumsum(0)]
    )
    return int(torch.nonzero(captured / total >= threshold)[0, 0]), u


@pytest.mark.parametrize("kind", ["low_rank", "mid_rank", "flat"])
def test_large_layers_grow_by_the_exact_rule(kind, monkeypatch):
    """At or above RANDOMIZED_MIN_SIDE the growth takes a randomized SVD and keeps its m only when the Ky Fan bracket
    proves it exact: the first, small sketch for the few directions of an accumulated gradient, a larger one when m
    lies beyond it; a flat spectrum leaves the bracket open and falls back to the float64 Gram spectrum. Either way
    m and the directions are the float64 reference's."""
    import lerobot_orthoskill.subspace as subspace
    from lerobot_orthoskill.subspace import GROWTH_FIRST_SKETCH, RANDOMIZED_MIN_SIDE, randomized_svd

    g = torch.Generator().manual_seed(3)
    d_in, d_out = RANDOMIZED_MIN_SIDE + 88, 2 * RANDOMIZED_MIN_SIDE
    if kind == "low_rank":  # an accumulated gradient: a fast-decaying spectrum over a few dozen directions
        gradient = (
            torch.randn(d_in, 40, generator=g)
            @ torch.diag(torch.logspace(1, -2, 40))
            @ torch.randn(40, d_out, generator=g)
        )
    elif kind == "mid_rank":  # more directions than the first sketch holds, fewer than a quarter of the side
        gradient = (
            torch.randn(d_in, 110, generator=g)
            @ torch.diag(torch.logspace(0, -0.5, 110))
            @ torch.randn(110, d_out, generator=g)
        )
    else:  # every direction alike: no sketch of a quarter of the side can hold 99 % of it
        gradient = torch.randn(d_in, d_out, generator=g)
    basis = torch.linalg.qr(torch.randn(d_in, 32, generator=g)).Q
    sketches = []
    original = subspace.randomized_svd
    monkeypatch.setattr(subspace, "randomized_svd", lambda m, q, **k: sketches.append(q) or original(m, q, **k))
    if kind != "flat":  # the bracket settles m: the full spectrum is never taken, nor the projected copy it needs
        monkeypatch.setattr(subspace, "exact_svd", lambda *a, **k: pytest.fail("fell back to the full spectrum"))
        monkeypatch.setattr(subspace, "project_off", lambda *a, **k: pytest.fail("formed (I - MMᵀ)G"))
    for threshold in (0.99, 0.9999):
        sketches.clear()
        m, u, captured, _ = energy_rank(gradient, basis, threshold)
        if kind == "low_rank":
            assert sketches == [GROWTH_FIRST_SKETCH]
        elif kind == "mid_rank":
            assert m > GROWTH_FIRST_SKETCH and sketches == [GROWTH_FIRST_SKETCH, d_in // 4]
        expected, reference = _float64_reference(gradient, basis, threshold)
        assert m == expected and captured[m] >= threshold - 1e-6 and (m == 0 or captured[m - 1] < threshold)
        assert torch.linalg.svdvals(reference[:, :m].float().T @ u[:, :m]).min() > 0.9999
    energy = float(gradient.double().square().sum())
    assert randomized_svd(gradient, 64)[2] is None  # no energy given: nothing to bracket, no pass over it
    _, _, outside = randomized_svd(gradient, 64, energy=energy)
    if kind == "low_rank":
        assert outside < 1e-6 * energy  # the sketch holds the whole range
    elif kind == "mid_rank":
        assert 1e-3 * energy < outside < 0.5 * energy  # most of it, not all: m lies beyond this sketch
    else:
        assert outside > 0.5 * energy


@pytest.mark.parametrize("layout", ["contiguous", "transposed_view"])
def test_squared_norm_matches_float64_in_either_layout(layout):
    """The growth's energies: a paper-layout gradient is a transposed view of torch's weight gradient, and the
    norm runs along whichever side is contiguous."""
    from lerobot_orthoskill.subspace import squared_norm

    g = torch.Generator().manual_seed(6)
    weight_grad = torch.randn(700, 300, generator=g) * torch.logspace(0, -4, 300)
    matrix = weight_grad.T.contiguous() if layout == "contiguous" else weight_grad.T
    reference = weight_grad.double().square().sum()
    assert squared_norm(matrix).dtype == torch.float64
    assert abs(float(squared_norm(matrix) / reference) - 1) < 1e-6


def test_exact_svd_of_large_matrices_matches_lapack():
    from lerobot_orthoskill.subspace import RANDOMIZED_MIN_SIDE, exact_svd

    g = torch.Generator().manual_seed(4)
    for shape in ((RANDOMIZED_MIN_SIDE, RANDOMIZED_MIN_SIDE + 100), (RANDOMIZED_MIN_SIDE + 300, RANDOMIZED_MIN_SIDE)):
        matrix = torch.randn(*shape, generator=g) @ torch.diag(torch.logspace(0, -3, shape[1]))
        u, s = exact_svd(matrix, columns=10)
        u_ref, s_ref, _ = torch.linalg.svd(matrix.double(), full_matrices=False)
        torch.testing.assert_close(s.double(), s_ref, rtol=1e-5, atol=1e-6 * float(s_ref[0]))
        assert u.shape == (shape[0], 10)
        assert torch.linalg.svdvals(u_ref[:, :10].float().T @ u).min() > 0.9999


@pytest.mark.parametrize("kind", ["well_conditioned", "decaying", "dependent", "zero"])
def test_orthonormal_rows_factor_the_sketch(kind):
    """The randomized SVD's orthonormalization: rows = Rᵀ Q with orthonormal rows Q and upper-triangular R, for a
    sketch of a fast-decaying spectrum (cond 1e6, the Cholesky path) and for dependent or zero rows (a gradient of
    lower rank than the sketch: Cholesky fails, Householder QR takes over). One pass keeps the span."""
    from lerobot_orthoskill.subspace import orthonormal_rows

    g = torch.Generator().manual_seed(5)
    q, d = 40, 700
    rows = torch.randn(q, d, generator=g)
    if kind == "decaying":
        rows = torch.diag(torch.logspace(0, -6, q)) @ torch.linalg.qr(rows.T).Q.T
    elif kind == "dependent":
        rows[q // 2 :] = rows[: q - q // 2] * 3.0
    elif kind == "zero":
        rows.zero_()
    orthonormal, r = orthonormal_rows(rows)
    assert orthonormal.dtype == torch.float32 and r.dtype == torch.float64
    assert (orthonormal @ orthonormal.T - torch.eye(q)).abs().max() < 1e-5
    assert torch.equal(r, r.triu())
    scale = max(float(rows.abs().max()), 1.0)
    assert (r.T.float() @ orthonormal - rows).abs().max() < 1e-5 * scale
    if kind in ("well_conditioned", "decaying"):
        once, _ = orthonormal_rows(rows, passes=1)
        span = torch.linalg.qr(rows.double().T).Q
        assert (once.double().T - span @ (span.T @ once.double().T)).abs().max() < 1e-5  # same row span


@pytest.mark.parametrize("decades", [8, 11, 14])
def test_orthonormal_rows_stay_orthonormal_past_cholesky_qr_s_range(decades):
    """A power iteration steepens the sketch (condition 1e10-1e11 on the real-size gradients), past where
    CholeskyQR2's bound holds (1e8): whether the float64 factorization fails (Householder) or succeeds with a far
    from orthonormal first pass, the rows that come back are orthonormal, which Rayleigh-Ritz and the growth's
    energy bracket rely on."""
    from lerobot_orthoskill.subspace import orthonormal_rows

    g = torch.Generator().manual_seed(decades)
    q, d = 40, 700
    for _ in range(5):
        frame = torch.linalg.qr(torch.randn(d, q, generator=g, dtype=torch.float64)).Q.T
        mix = torch.linalg.qr(torch.randn(q, q, generator=g, dtype=torch.float64)).Q
        rows = (mix @ torch.diag(torch.logspace(0, -decades, q, dtype=torch.float64)) @ frame).float()
        rows_q, _ = orthonormal_rows(rows)
        assert (rows_q.double() @ rows_q.double().T - torch.eye(q, dtype=torch.float64)).abs().max() < 1e-5


def test_a_layer_without_gradient_grows_nothing_and_takes_no_spectrum(monkeypatch):
    """A large layer the skill's loss never reached (all-zero G, as SmolVLA's unused last VLM layers are) adds no
    direction, and the growth does not decompose the zero matrix."""
    import lerobot_orthoskill.subspace as subspace

    monkeypatch.setattr(subspace, "exact_svd", lambda *a, **k: pytest.fail("took the spectrum of a zero gradient"))
    monkeypatch.setattr(subspace, "randomized_svd", lambda *a, **k: pytest.fail("sketched a zero gradient"))
    space = SkillSubspace(subspace.RANDOMIZED_MIN_SIDE)
    report = space.grow(torch.zeros(subspace.RANDOMIZED_MIN_SIDE, 600), 0.99)
    assert report.added == 0 and space.rank == 0 and space.skill_dims == [0]
