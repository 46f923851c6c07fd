"""Feature-aware MoE decoder and the training-free router."""

import pytest
import torch
from torch import nn

from lerobot_orthoskill.decoder import FeatureAwareMoEDecoder
from lerobot_orthoskill.routing import route, routing_basis_from_gradient, routing_energies


class DomainLinear(nn.Module):
    """Shaped like X-VLA's DomainAwareLinear: per-domain weights, forward(x, domain_id)."""

    def __init__(self, input_size, output_size, num_domains=3):
        super().__init__()
        self.input_size, self.output_size = input_size, output_size
        self.fc = nn.Embedding(num_domains, input_size * output_size)
        self.bias = nn.Embedding(num_domains, output_size)

    def forward(self, x, domain_id):
        w = self.fc(domain_id).view(-1, self.input_size, self.output_size)
        return torch.matmul(x, w) + self.bias(domain_id).view(-1, 1, self.output_size)


def skill_subspaces(dim=32, n=3, skills=3, seed=0):
    q = torch.linalg.qr(torch.randn(dim, n * skills, generator=torch.Generator().manual_seed(seed))).Q
    return [q[:, i * n : (i + 1) * n] for i in range(skills)]


def test_no_expert_is_exactly_the_base():
    base = DomainLinear(16, 4)
    decoder = FeatureAwareMoEDecoder(base)
    x, dom = torch.randn(5, 7, 16), torch.tensor([0, 1, 2, 0, 1])
    assert torch.equal(decoder(x, dom), base(x, dom))
    assert not any(p.requires_grad for p in decoder.parameters())


def test_zero_expert_is_exactly_the_base_and_only_the_expert_trains():
    base = nn.Linear(16, 4)
    decoder = FeatureAwareMoEDecoder(base, n_basis=2)
    idx = decoder.add_expert()
    decoder.active_expert = idx
    decoder.experts[idx].requires_grad_(True)
    x = torch.randn(3, 16)
    assert torch.equal(decoder(x), base(x))
    decoder(x).sum().backward()
    assert decoder.experts[idx].grad is not None
    assert base.weight.grad is None


def test_router_picks_the_expert_whose_subspace_generated_x():
    dim, skills = 32, 3
    subspaces = skill_subspaces(dim, 3, skills)
    decoder = FeatureAwareMoEDecoder(nn.Linear(dim, 4), n_basis=3, rule="paper")
    for k in range(skills):
        decoder.add_expert()
        # The expert gradient of skill k is x_kᵀ δ with x_k in its subspace: (d_out, d_in) torch layout.
        x_k = torch.randn(200, 3) @ subspaces[k].T
        grad = (torch.randn(200, 4).T @ x_k) / 200
        decoder.bind_routing_basis(k, grad)
    for k in range(skills):
        x = torch.randn(10, 6, 3) @ subspaces[k].T + 0.05 * torch.randn(10, 6, dim)
        decoder(x)
        assert torch.equal(decoder.last_decision.experts, torch.full((10,), k))


def test_routing_is_per_sample_and_pools_energy_over_tokens():
    bases = torch.stack(list(skill_subspaces(16, 2, 2)))
    x = torch.stack([torch.randn(5, 2) @ bases[0].T, torch.randn(5, 2) @ bases[1].T])  # (2, 5, 16)
    assert route(x, bases).tolist() == [0, 1]
    energies = routing_energies(x, bases)
    per_token = torch.einsum("btd,kdn->btkn", x, bases).square().sum(-1).sum(1)
    torch.testing.assert_close(energies, per_token)


def test_mixed_batch_applies_each_samples_expert():
    dim = 8
    decoder = FeatureAwareMoEDecoder(nn.Linear(dim, 3), n_basis=2, rule="paper")
    subspaces = skill_subspaces(dim, 2, 2)
    for k in range(2):
        decoder.add_expert()
        with torch.no_grad():
            decoder.experts[k].normal_()
        decoder.bind_routing_basis(k, torch.randn(3, 2) @ subspaces[k].T)
    x = torch.stack([torch.randn(4, 2) @ subspaces[0].T, torch.randn(4, 2) @ subspaces[1].T])
    out = decoder(x)
    for b in range(2):
        expected = decoder.base(x[b]) + x[b] @ decoder.experts[b].T
        torch.testing.assert_close(out[b], expected)


def test_oracle_overrides_router_and_checks_range():
    decoder = FeatureAwareMoEDecoder(nn.Linear(8, 3), n_basis=1, rule="paper")
    for k in range(2):
        decoder.add_expert()
        decoder.bind_routing_basis(k, torch.randn(3, 8))
    x = torch.randn(4, 8)
    with decoder.oracle(torch.tensor([1, 0, 1, 0])):
        decoder(x)
        assert decoder.last_decision.experts.tolist() == [1, 0, 1, 0] and decoder.last_decision.forced
    with decoder.oracle(5), pytest.raises(ValueError, match="out of range"):
        decoder(x)
    decoder(x)
    assert not decoder.last_decision.forced


def test_record_routing_logs_every_call():
    decoder = FeatureAwareMoEDecoder(nn.Linear(8, 3), n_basis=1, rule="paper")
    decoder.add_expert()
    decoder.bind_routing_basis(0, torch.randn(3, 8))
    with decoder.record_routing() as log:
        for _ in range(4):
            decoder(torch.randn(2, 8))
    assert len(log) == 4 and log[0].experts.shape == (2,)


def test_routing_basis_drops_directions_without_signal():
    grad = torch.outer(torch.randn(10), torch.randn(4))  # rank 1, paper layout (d_in × d_out)
    basis = routing_basis_from_gradient(grad, 3)
    assert basis.shape == (10, 3)
    assert (basis.norm(dim=0) > 0).tolist() == [True, False, False]


def test_n_basis_is_bounded_by_action_dim():
    with pytest.raises(ValueError, match="n_basis"):
        FeatureAwareMoEDecoder(nn.Linear(8, 3), n_basis=4)


def test_decoder_dims_must_be_readable():
    with pytest.raises(TypeError, match="in_features"):
        FeatureAwareMoEDecoder(nn.Identity())


def _reference(decoder, features):
    """The straightforward MoE decoder: energies per expert from routing_energies, stacked-bank einsum."""
    bound = torch.nonzero(decoder.has_routing_basis).flatten()
    choice = bound[routing_energies(features, decoder.routing_bases[bound]).argmax(dim=-1)]
    weights = torch.stack(list(decoder.experts))[choice]
    x = features if features.ndim == 3 else features.unsqueeze(1)
    delta = torch.einsum("bti,boi->bto", x, weights)
    return choice, decoder.base(features) + (delta if features.ndim == 3 else delta.squeeze(1))


def trained_bank(experts: int, retired: int, seed: int) -> FeatureAwareMoEDecoder:
    """A 16 → 4 decoder with random experts and routing bases, one of them retired (out of routing)."""
    torch.manual_seed(seed)
    decoder = FeatureAwareMoEDecoder(nn.Linear(16, 4), n_basis=2, rule="paper")
    for k in range(experts):
        decoder.add_expert()
        with torch.no_grad():
            decoder.experts[k].normal_()
        decoder.bind_routing_basis(k, torch.randn(4, 16))
    decoder.has_routing_basis[retired] = False
    return decoder


@pytest.mark.parametrize("shape", [(6, 5, 16), (6, 16), (1, 5, 16)])
def test_fast_routing_and_expert_paths_match_the_straightforward_ones(shape):
    decoder = trained_bank(experts=5, retired=3, seed=0)
    features = torch.randn(*shape)
    choice, expected = _reference(decoder, features)
    out = decoder(features)
    assert torch.equal(decoder.last_decision.experts, choice)
    torch.testing.assert_close(out, expected)
    bound = torch.nonzero(decoder.has_routing_basis).flatten()
    torch.testing.assert_close(decoder.last_decision.energies, routing_energies(features, decoder.routing_bases[bound]))
    # the cached routing matrix follows changes of the bases
    decoder.bind_routing_basis(0, torch.randn(4, 16))
    decoder.has_routing_basis[3] = True
    choice, expected = _reference(decoder, features)
    torch.testing.assert_close(decoder(features), expected)
    assert torch.equal(decoder.last_decision.experts, choice)
    decoder.add_expert()
    decoder.bind_routing_basis(5, torch.randn(4, 16))
    choice, expected = _reference(decoder, features)
    torch.testing.assert_close(decoder(features), expected)
    assert torch.equal(decoder.last_decision.experts, choice)


def test_routing_cache_follows_load_state_dict_and_dtype_moves():
    torch.manual_seed(1)
    make = lambda: FeatureAwareMoEDecoder(nn.Linear(16, 4), n_basis=2, rule="paper")  # noqa: E731
    source, target = make(), make()
    for decoder in (source, target):
        for k in range(3):
            decoder.add_expert()
            decoder.bind_routing_basis(k, torch.randn(4, 16))
    features = torch.randn(8, 3, 16)
    target(features)  # fills target's cache with its own bases
    target.load_state_dict(source.state_dict())
    torch.testing.assert_close(target(features), source(features))
    assert torch.equal(target.last_decision.experts, source.last_decision.experts)
    doubled = target.double()
    assert doubled(features.double()).dtype == torch.float64
    assert torch.equal(doubled.last_decision.experts, source.last_decision.experts)


@pytest.mark.parametrize("shape", [(6, 5, 16), (1, 5, 16), (4, 16)])
def test_router_and_experts_compile_as_one_graph_and_match_eager(shape):
    """torch.compile(fullgraph=True) captures the wrapped decoder whole (no graph break, no host sync) and gives
    the eager outputs and choices, a retired (unbound) expert included. backend="eager" checks the capture
    without building kernels."""
    decoder = trained_bank(experts=4, retired=1, seed=2)
    features = torch.randn(*shape)
    with torch.no_grad():
        expected = decoder(features)
        choice = decoder.last_decision.experts.clone()
        torch._dynamo.reset()
        compiled = torch.compile(decoder, backend="eager", fullgraph=True)
        torch.testing.assert_close(compiled(features), expected)
    assert torch.equal(decoder.last_decision.experts, choice) and 1 not in choice.tolist()
