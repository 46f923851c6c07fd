"""The whole skill lifecycle of OrthoSkillAdapter on a small pure-torch 'VLA' (no LeRobot)."""

import pytest
import torch
from torch import nn

from lerobot_orthoskill import BudgetConfig, OrthoSkillAdapter, Role, RoleMap, discover_layers
from lerobot_orthoskill.lora import OrthogonalLoraLinear


class ToyVLA(nn.Module):
    def __init__(self, d=16, d_a=4):
        super().__init__()
        self.vlm = nn.Sequential(nn.Linear(d, d), nn.GELU(), nn.Linear(d, 2 * d), nn.GELU(), nn.Linear(2 * d, d))
        # head.3 (d→8) and head.5 (8→d) are narrower than the hidden size: not eligible.
        self.head = nn.Sequential(
            nn.Linear(d, d), nn.GELU(), nn.Linear(d, d), nn.Linear(d, 8), nn.GELU(), nn.Linear(8, d)
        )
        self.decoder = nn.Linear(d, d_a)

    def forward(self, x):
        return self.decoder(self.head(self.vlm(x)))


ROLE_MAP = RoleMap(vlm=("vlm",), action_head=("head",), decoder="decoder", name="toy")


def skill_data(seed, n=6, d=16):
    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(d, d, generator=g)
    return [(torch.randn(8, d, generator=g) @ mix, torch.randn(8, 4, generator=g)) for _ in range(n)]


def loss_fn(model):
    return lambda batch: (model(batch[0]) - batch[1]).square().mean()


def make():
    torch.manual_seed(0)
    model = ToyVLA()
    adapter = OrthoSkillAdapter.from_role_map(model, ROLE_MAP, min_dim=16, rank=4, n_basis=2)
    return model, adapter


def train(model, adapter, data, steps=10, lr=0.1):
    opt = torch.optim.SGD(adapter.trainable_parameters().values(), lr=lr)
    for step in range(steps):
        loss = loss_fn(model)(data[step % len(data)])
        opt.zero_grad()
        loss.backward()
        opt.step()


def learn(model, adapter, name, data):
    adapter.begin_skill(name, adapter.learn_skill_gradients("pre", data, loss_fn(model), progress=False))
    train(model, adapter, data)
    adapter.merge_adapters()
    return adapter.end_skill(adapter.learn_skill_gradients("post", data, loss_fn(model), progress=False))


def test_discovery_by_role_and_size():
    layers = discover_layers(ToyVLA(), ROLE_MAP, min_dim=16)
    assert [(layer.name, layer.role) for layer in layers] == [
        ("vlm.0", Role.VLM),
        ("vlm.2", Role.VLM),
        ("vlm.4", Role.VLM),
        ("head.0", Role.ACTION_HEAD),
        ("head.2", Role.ACTION_HEAD),
    ]
    assert {layer.threshold for layer in layers if layer.role is Role.VLM} == {0.99}
    assert {layer.threshold for layer in layers if layer.role is Role.ACTION_HEAD} == {0.9999}
    budget = BudgetConfig(overrides={"vlm.4": 0.5})
    assert {layer.name: layer.threshold for layer in discover_layers(ToyVLA(), ROLE_MAP, 16, budget)}["vlm.4"] == 0.5


def test_bad_role_maps_name_the_problem():
    with pytest.raises(ValueError, match="'vlmm' matches no module"):
        discover_layers(ToyVLA(), RoleMap(vlm=("vlmm",), action_head=("head",), decoder="decoder"), 16)
    with pytest.raises(ValueError, match="decoder 'dec'"):
        discover_layers(ToyVLA(), RoleMap(vlm=("vlm",), action_head=(), decoder="dec"), 16)
    with pytest.raises(ValueError, match="threshold"):
        BudgetConfig(thresholds={"vlm": 1.5, "action_head": 0.9})


def test_begin_skill_is_exact_and_freezes_all_but_b_and_expert():
    model, adapter = make()
    data = skill_data(0)
    x = data[0][0]
    before = model(x)
    adapter.begin_skill("a", adapter.learn_skill_gradients("pre", data, loss_fn(model), progress=False))
    assert torch.equal(model(x), before)  # B = 0 and a zero expert
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable == {n for n in trainable if "lora_B" in n or "experts.0" in n}
    assert set(adapter.trainable_parameters().values()) == {p for p in model.parameters() if p.requires_grad}
    assert len(trainable) == len(adapter.layers) + 1


def test_two_skills_protect_old_features_and_route():
    model, adapter = make()
    record_a = learn(model, adapter, "a", skill_data(0))
    assert record_a.added_dims_by_role["vlm"] > 0 and record_a.routing_rank > 0
    assert all(not isinstance(m, OrthogonalLoraLinear) for m in model.modules())
    bases = {name: s.basis.clone() for name, s in adapter.subspaces.items()}
    weights = {layer.name: model.get_submodule(layer.name).weight.detach().clone() for layer in adapter.layers}

    record_b = learn(model, adapter, "b", skill_data(1))
    # Every layer's update during skill b is orthogonal to the old subspace: (W_b − W_a) M_a = 0.
    for layer in adapter.layers:
        delta = model.get_submodule(layer.name).weight.detach() - weights[layer.name]
        assert (delta @ bases[layer.name]).abs().max() < 1e-5, layer.name
    assert [s.name for s in adapter.skills] == ["a", "b"]
    assert adapter.decoder.num_experts == 2 and bool(adapter.decoder.has_routing_basis.all())
    sor = adapter.occupancy_by_role()
    assert 0 < sor[Role.VLM] <= 1 and 0 < sor[Role.ACTION_HEAD] <= 1
    assert record_b.sor_by_role["vlm"] >= record_a.sor_by_role["vlm"]
    model(torch.randn(3, 16))
    assert adapter.decoder.last_decision is not None and not adapter.decoder.last_decision.forced


def test_lifecycle_misuse_is_refused():
    model, adapter = make()
    data = skill_data(0)
    learn(model, adapter, "a", data)
    with pytest.raises(ValueError, match="already learned"):
        adapter.begin_skill("a", {})
    with pytest.raises(RuntimeError, match="begin_skill"):
        adapter.end_skill({})
    adapter.begin_skill("b", adapter.learn_skill_gradients("pre", data, loss_fn(model), progress=False))
    with pytest.raises(RuntimeError, match="still being learned"):
        adapter.begin_skill("c", {})
    with pytest.raises(RuntimeError, match="merge_adapters"):
        adapter.end_skill(adapter.learn_skill_gradients("post", data, loss_fn(model), progress=False))


def test_consolidating_unmerged_equals_merged_and_changes_nothing():
    """G_k taken at W₀ inside an unmerged adapter equals G_k at the merged weight, so a checkpoint
    can be consolidated mid-stage; consolidate() leaves the adapter as it was."""
    model, adapter = make()
    data = skill_data(0)
    learn(model, adapter, "a", data)
    adapter.begin_skill("b", adapter.learn_skill_gradients("pre", skill_data(1), loss_fn(model), progress=False))
    train(model, adapter, skill_data(1))
    ranks = {n: s.rank for n, s in adapter.subspaces.items()}
    unmerged = adapter.learn_skill_gradients("post", skill_data(1), loss_fn(model), progress=False)
    preview = adapter.consolidate(unmerged)
    assert {n: s.rank for n, s in adapter.subspaces.items()} == ranks and adapter.in_skill
    adapter.merge_adapters()
    merged = adapter.learn_skill_gradients("post", skill_data(1), loss_fn(model), progress=False)
    for name in merged:
        torch.testing.assert_close(unmerged[name], merged[name], rtol=1e-4, atol=1e-6)
    record = adapter.apply_consolidation(preview)
    assert record.name == "b" and not adapter.in_skill and len(adapter.skills) == 2
    assert sum(record.added_dims.values()) == sum(s.rank for s in adapter.subspaces.values()) - sum(ranks.values())


def test_frozen_decoder_adds_no_expert_and_keeps_the_decoder_exact():
    torch.manual_seed(0)
    model = ToyVLA()
    adapter = OrthoSkillAdapter.from_role_map(model, ROLE_MAP, min_dim=16, rank=4, n_basis=2, decoder_experts=False)
    decoder_weight = adapter.decoder.base.weight.detach().clone()
    data = skill_data(0)
    adapter.begin_skill("a", adapter.learn_skill_gradients("pre", data, loss_fn(model), progress=False))
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable and all("lora_B" in n for n in trainable)  # only B: no expert
    train(model, adapter, data)
    adapter.merge_adapters()
    record = adapter.end_skill(adapter.learn_skill_gradients("post", data, loss_fn(model), progress=False))
    assert record.index is None and record.routing_rank == 0 and record.added_dims_by_role["vlm"] > 0
    assert adapter.decoder.num_experts == 0
    assert torch.equal(adapter.decoder.base.weight, decoder_weight)
    features = torch.randn(5, 16)
    assert torch.equal(adapter.decoder(features), adapter.decoder.base(features))
    learn(model, adapter, "b", skill_data(1))  # a second skill protects the first's bases the same way
    assert [s.index for s in adapter.skills] == [None, None]


def test_the_pre_skill_pass_takes_g_prime_where_the_new_skills_training_starts():
    """The new skill's expert is born zero, so training starts from the base decoder alone: G′ is taken there,
    not through whichever old expert the router would pick for the new skill's frames."""
    from lerobot_orthoskill.gradients import accumulate_gradients

    model, adapter = make()
    learn(model, adapter, "a", skill_data(1))
    assert adapter.decoder.experts[0].abs().sum() > 0  # the old expert changes the decoder's output
    data = skill_data(2)
    g_prime = adapter.learn_skill_gradients("pre", data, loss_fn(model), progress=False)
    targets = adapter.pre_skill_targets()
    with adapter.decoder.oracle(0):
        through_old_expert = accumulate_gradients(model, targets, data, loss_fn(model), progress=False)
    saved = adapter.decoder.experts[0].data.clone()
    adapter.decoder.experts[0].data.zero_()  # what the decoder computes once the new, zero expert is active
    at_start = accumulate_gradients(model, targets, data, loss_fn(model), progress=False)
    adapter.decoder.experts[0].data.copy_(saved)
    for name in targets:
        torch.testing.assert_close(g_prime[name], at_start[name])
    assert any(not torch.allclose(g_prime[n], through_old_expert[n]) for n in targets)


def low_rank_skill_data(seed, rank=3, n=6, d=16):
    """Inputs in a random ``rank``-dim subspace of R^d (as a skill whose inputs use few directions)."""
    g = torch.Generator().manual_seed(seed)
    span = torch.linalg.qr(torch.randn(d, rank, generator=g)).Q
    return [(torch.randn(8, rank, generator=g) @ span.T, torch.randn(8, 4, generator=g)) for _ in range(n)], span


@pytest.mark.filterwarnings("ignore::lerobot_orthoskill.subspace.SubspaceCapacityWarning")  # the toy head fills up
def test_activation_basis_covers_every_input_direction_of_the_skill():
    """``basis_source="activation"`` (GPM-style) grows M from the layer's inputs: the first layer's inputs lie in a
    3-dim subspace, so its basis is exactly that subspace at any threshold < 1, and the next skill's update leaves
    the old inputs' output of that layer unchanged (x·ΔW = 0 up to round-off), whatever the loss used of them."""
    torch.manual_seed(0)
    model = ToyVLA()
    adapter = OrthoSkillAdapter.from_role_map(model, ROLE_MAP, 16, rank=4, n_basis=2, basis_source="activation")
    old, span = low_rank_skill_data(1)
    record = learn(model, adapter, "a", old)
    basis = adapter.subspaces["vlm.0"].basis
    assert record.added_dims["vlm.0"] == 3
    assert torch.allclose(basis @ basis.T @ span, span, atol=1e-5)  # span(M) = the inputs' span
    x_old = torch.cat([x for x, _ in old])
    before = model.vlm[0](x_old).detach().clone()
    learn(model, adapter, "b", skill_data(2))
    assert torch.allclose(model.vlm[0](x_old), before, atol=1e-5)
    with pytest.raises(ValueError, match="basis_source"):
        OrthoSkillAdapter.from_role_map(ToyVLA(), ROLE_MAP, 16, rank=4, basis_source="weights")


@pytest.mark.filterwarnings("ignore::lerobot_orthoskill.subspace.SubspaceCapacityWarning")
def test_activation_bases_keep_gradient_bases_on_layers_too_wide_for_a_gram(monkeypatch):
    """A layer wider than ACTIVATION_MAX_INPUT_DIM grows from G_k, exactly as with basis_source="gradient"."""
    import lerobot_orthoskill.adapter as core

    data, _ = low_rank_skill_data(1)
    bases = {}
    for source, cap in (("gradient", 8192), ("activation", 31)):  # 31: the 32-wide vlm.4 is too wide
        monkeypatch.setattr(core, "ACTIVATION_MAX_INPUT_DIM", cap)
        torch.manual_seed(0)
        model = ToyVLA()
        adapter = OrthoSkillAdapter.from_role_map(model, ROLE_MAP, 16, rank=4, n_basis=2, basis_source=source)
        learn(model, adapter, "a", data)
        bases[source] = {name: s.basis.clone() for name, s in adapter.subspaces.items()}
    assert torch.equal(bases["gradient"]["vlm.4"], bases["activation"]["vlm.4"])
    narrow = ("vlm.0", "vlm.2", "head.0", "head.2")  # these did grow from their inputs
    assert any(bases["gradient"][n].shape != bases["activation"][n].shape for n in narrow)


def test_the_state_round_trips_with_its_own_save_id_and_refuses_damage(tmp_path):
    from lerobot_orthoskill.state import STATE_JSON, STATE_TENSORS, AdapterState, OrthoSkillStateError

    model, adapter = make()
    learn(model, adapter, "a", skill_data(0))
    AdapterState.capture(adapter).write(tmp_path)  # captured without a save id: the write gives it one
    state = AdapterState.read(tmp_path / STATE_JSON, tmp_path / STATE_TENSORS)
    assert len(state.meta["save_id"]) == 32 and state.meta["integrity"]["algorithm"] == "xxh3_128"
    assert max(state.check_bases().values()) < 1e-5
    restored = make()[1]
    restored.restore(state.decode(restored), keep_stage_open=False)
    assert [s.name for s in restored.skills] == ["a"]
    for name, subspace in adapter.subspaces.items():
        assert torch.equal(restored.subspaces[name].basis, subspace.basis)
    data = bytearray((tmp_path / STATE_TENSORS).read_bytes())
    data[-8] ^= 0x01  # one bit of the last basis entry: finite, still nearly orthonormal; only the digest tells
    (tmp_path / STATE_TENSORS).write_bytes(bytes(data))
    with pytest.raises(OrthoSkillStateError, match=f"{STATE_TENSORS} is corrupted: its content does not match"):
        AdapterState.read(tmp_path / STATE_JSON, tmp_path / STATE_TENSORS)


def test_gradient_headroom_says_how_much_of_a_new_skill_lies_in_old_subspaces():
    model, adapter = make()
    first = skill_data(0)
    learn(model, adapter, "first", first)
    # the same skill's data again: its gradient lies mostly where the first skill's bases are; fresh data less so
    again = adapter.learn_skill_gradients("pre", first, loss_fn(model), progress=False)
    other_data = [
        (x @ torch.linalg.qr(torch.randn(16, 16, generator=torch.Generator().manual_seed(5)))[0], y)
        for x, y in skill_data(1)
    ]
    other = adapter.learn_skill_gradients("pre", other_data, loss_fn(model), progress=False)
    same_room = adapter.gradient_headroom(again, adapter.lora_inits(again))
    other_room = adapter.gradient_headroom(other, adapter.lora_inits(other))
    assert set(same_room) == {"vlm", "action_head"}
    for role in same_room:
        assert 0.0 <= other_room[role]["in_old_subspaces"] < same_room[role]["in_old_subspaces"] <= 1.0
        # A is orthogonal to M, so the two shares never add up to more than the whole gradient
        assert same_room[role]["in_old_subspaces"] + same_room[role]["in_lora"] <= 1.0 + 1e-5
        assert other_room[role]["in_lora"] > 0.0
    fresh_model, fresh = make()  # no skill yet: nothing is taken away
    gradients = fresh.learn_skill_gradients("pre", first, loss_fn(fresh_model), progress=False)
    assert all(
        share["in_old_subspaces"] == 0.0
        for share in fresh.gradient_headroom(gradients, fresh.lora_inits(gradients)).values()
    )
