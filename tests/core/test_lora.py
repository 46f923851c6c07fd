"""Orthogonal LoRA: A ⟂ M, x·ΔW = 0 on old features, exact merge (peft's lora.Linear underneath)."""

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from peft.tuners.lora import Linear as PeftLoraLinear
from torch import nn

from lerobot_orthoskill.lora import OrthogonalLoraLinear, orthogonal_lora_init
from lerobot_orthoskill.subspace import orthonormality_error


def orthonormal(dim, m, seed):
    return torch.linalg.qr(torch.randn(dim, m, generator=torch.Generator().manual_seed(seed))).Q


@settings(max_examples=25, deadline=None)
@given(
    dim=st.integers(8, 40),
    m=st.integers(0, 40),
    rank=st.integers(1, 16),
    d_out=st.integers(2, 24),
    seed=st.integers(0, 9999),
)
def test_down_projection_is_orthonormal_and_orthogonal_to_old_subspace(dim, m, rank, d_out, seed):
    m = min(m, dim)
    rank = min(rank, dim)
    basis = orthonormal(dim, m, seed) if m else torch.zeros(dim, 0)
    grad = torch.randn(dim, d_out, generator=torch.Generator().manual_seed(seed + 1))
    a = orthogonal_lora_init(grad, basis, rank)
    assert a.shape == (dim, rank)
    if m:
        assert (basis.T @ a).abs().max() < 1e-4
    live = a[:, a.norm(dim=0) > 0]
    assert orthonormality_error(live) < 1e-4
    # As many live columns as the free complement allows.
    assert live.shape[1] == min(rank, dim - m)


def test_down_projection_follows_the_projected_gradient():
    # The top direction of (I − MMᵀ)G′ must be A's first column (up to sign).
    dim = 12
    basis = orthonormal(dim, 3, 0)
    direction = torch.nn.functional.normalize(torch.randn(dim) - basis @ (basis.T @ torch.randn(dim)), dim=0)
    direction = direction - basis @ (basis.T @ direction)
    direction = direction / direction.norm()
    grad = 10 * torch.outer(direction, torch.randn(5)) + basis @ torch.randn(3, 5) * 100  # old directions dominate
    a = orthogonal_lora_init(grad, basis, 2)
    assert abs(float(a[:, 0] @ direction)) > 0.999


@pytest.mark.parametrize("d_in, d_out, m", [(256, 384, 40), (320, 200, 0), (200, 256, 190)])
def test_randomized_a_spans_the_exact_top_subspace(d_in, d_out, m):
    """The randomized SVD path for A (big layers) against the exact one, on a gradient shaped like accumulated ones
    (a few strong directions plus a noise floor): same subspace, still orthonormal and ⟂ M, and reproducible."""
    rank = 8
    generator = torch.Generator().manual_seed(d_in + m)
    basis = orthonormal(d_in, m, 3) if m else torch.zeros(d_in, 0)
    strong = (
        torch.randn(d_in, 12, generator=generator)
        @ torch.diag(torch.logspace(2, 0, 12))
        @ torch.randn(12, d_out, generator=generator)
    )
    grad = strong + 0.01 * torch.randn(d_in, d_out, generator=generator)
    exact = orthogonal_lora_init(grad, basis, rank, svd="exact")
    randomized = orthogonal_lora_init(grad, basis, rank, svd="randomized")
    live = min(rank, d_in - m)
    assert torch.linalg.svdvals(exact[:, :live].T @ randomized[:, :live]).min() > 0.999  # cosines of principal angles
    assert orthonormality_error(randomized[:, :live]) < 1e-4
    if m:
        assert (basis.T @ randomized).abs().max() < 1e-4
    assert torch.equal(randomized, orthogonal_lora_init(grad, basis, rank, svd="randomized"))
    with pytest.raises(ValueError, match="'auto', 'exact' or 'randomized'"):
        orthogonal_lora_init(grad, basis, rank, svd="fast")


def make_adapted_layer(d_in=16, d_out=12, m=5, rank=4, seed=0):
    torch.manual_seed(seed)
    base = nn.Linear(d_in, d_out)
    basis = orthonormal(d_in, m, seed)
    a = orthogonal_lora_init(torch.randn(d_in, d_out), basis, rank)
    return base, basis, OrthogonalLoraLinear(base, a)


def test_is_a_peft_lora_layer_with_only_b_trainable():
    _, _, layer = make_adapted_layer()
    assert isinstance(layer, PeftLoraLinear)
    trainable = [n for n, p in layer.named_parameters() if p.requires_grad]
    assert trainable == ["lora_B.orthoskill.weight"]
    assert torch.count_nonzero(layer.up_projection) == 0


def test_zero_b_is_bit_identical_to_base():
    base, _, layer = make_adapted_layer()
    x = torch.randn(7, 16)
    reference = nn.functional.linear(x, base.weight, base.bias)
    assert torch.equal(layer(x), reference)


def test_old_features_are_untouched_after_training_b():
    base, basis, layer = make_adapted_layer()
    frozen_weight = base.weight.detach().clone()
    opt = torch.optim.SGD([layer.up_projection], lr=0.5)
    for _ in range(20):  # train B on an arbitrary objective
        x = torch.randn(32, 16)
        loss = (layer(x) - torch.randn(32, 12)).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert torch.count_nonzero(layer.up_projection) > 0
    old_x = torch.randn(50, 5) @ basis.T  # features in span(M)
    delta = layer.delta_weight()  # (d_out, d_in)
    assert (old_x @ delta.T).abs().max() < 1e-5
    out = layer(old_x)
    torch.testing.assert_close(out, nn.functional.linear(old_x, frozen_weight, base.bias), atol=1e-5, rtol=0)


def test_merge_equals_unmerged_forward():
    _, _, layer = make_adapted_layer()
    with torch.no_grad():
        layer.up_projection.normal_()
    x = torch.randn(9, 16)
    unmerged = layer(x)
    merged = layer.merge_into_base()
    assert type(merged) is nn.Linear
    torch.testing.assert_close(merged(x), unmerged, atol=1e-5, rtol=1e-5)


def test_a_large_layer_whose_gradient_spans_few_directions_is_completed_off_the_basis():
    """Above RANDOMIZED_MIN_SIDE a low-rank gradient's A is completed with seeded random directions of the free
    complement (no d_in × d_in SVD): still rank columns, orthonormal, off the basis, the gradient's span first."""
    from lerobot_orthoskill.subspace import RANDOMIZED_MIN_SIDE, orthonormality_error

    g = torch.Generator().manual_seed(5)
    d_in, d_out, rank, live = RANDOMIZED_MIN_SIDE + 64, RANDOMIZED_MIN_SIDE * 2, 32, 5
    basis = torch.linalg.qr(torch.randn(d_in, 40, generator=g)).Q
    grad = torch.randn(d_in, live, generator=g) @ torch.randn(live, d_out, generator=g)
    a = orthogonal_lora_init(grad, basis, rank, svd="auto")
    assert a.shape == (d_in, rank) and orthonormality_error(a) < 1e-4 and (basis.T @ a).abs().max() < 1e-4
    span = torch.linalg.svd(grad - basis @ (basis.T @ grad), full_matrices=False)[0][:, :live]
    assert torch.linalg.svdvals(span.T @ a).min() > 0.9999  # the gradient's directions are all in A
    assert torch.equal(a, orthogonal_lora_init(grad, basis, rank, svd="auto"))  # seeded: the same A every run
