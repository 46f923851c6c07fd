"""Routed skill adapters (lerobot_orthoskill.bank) in the adapter's lifecycle, on the pure-torch toy VLA."""

import pytest
import torch
from test_adapter import ROLE_MAP, ToyVLA, loss_fn, skill_data, train

from lerobot_orthoskill import OrthoSkillAdapter, Role
from lerobot_orthoskill.bank import RoutedLoraLinear


def make(routed_roles, **kwargs):
    torch.manual_seed(0)
    model = ToyVLA()
    adapter = OrthoSkillAdapter.from_role_map(
        model, ROLE_MAP, min_dim=16, rank=4, n_basis=2, routed_roles=routed_roles, routed_rank=3, **kwargs
    )
    return model, adapter


def apart(data, shift):
    """Skill data whose inputs sit ``shift`` away from the others' (so that the router tells the skills apart)."""
    return [(x + shift, y) for x, y in data]


def learn(model, adapter, name, data, steps=10):
    adapter.begin_skill(name, adapter.learn_skill_gradients("pre", data, loss_fn(model), progress=False))
    train(model, adapter, data, steps=steps)
    adapter.merge_adapters()
    return adapter.end_skill(adapter.learn_skill_gradients("post", data, loss_fn(model), progress=False))


def test_routed_layers_wrap_the_roles_asked_for_and_train_only_the_skills_own_b():
    model, adapter = make((Role.ACTION_HEAD,))
    assert [layer.name for layer in adapter.routed_layers] == ["head.0", "head.2"]
    assert [layer.name for layer in adapter.layers] == ["vlm.0", "vlm.2", "vlm.4"]  # orthogonal, merged
    assert set(adapter.subspaces) == {"vlm.0", "vlm.2", "vlm.4"}
    assert all(isinstance(model.get_submodule(n), RoutedLoraLinear) for n in ("head.0", "head.2"))
    data = skill_data(0)
    x = data[0][0]
    before = model(x)
    adapter.begin_skill("a", adapter.learn_skill_gradients("pre", data, loss_fn(model), progress=False))
    assert torch.equal(model(x), before)  # every new B is zero
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable == {
        *(f"{n}.lora_B.orthoskill.weight" for n in ("vlm.0", "vlm.2", "vlm.4")),
        "head.0.lora_B.0",
        "head.2.lora_B.0",
        "decoder.experts.0",
    }
    assert set(adapter.trainable_parameters().values()) == {p for p in model.parameters() if p.requires_grad}
    # A of a routed adapter: orthonormal top directions of the skill's own gradient
    down = model.get_submodule("head.0").lora_A[0]
    assert down.shape == (3, 16) and not down.requires_grad
    assert torch.allclose(down @ down.T, torch.eye(3), atol=1e-5)


def test_a_routed_bank_leaves_every_earlier_skill_exactly_as_it_was_and_routes_without_a_skill_id():
    model, adapter = make((Role.VLM, Role.ACTION_HEAD))
    data_a, data_b = apart(skill_data(0), -3.0), apart(skill_data(1), 3.0)
    learn(model, adapter, "a", data_a)
    shared = {n: p.detach().clone() for n, p in model.named_parameters() if "lora" not in n and "experts" not in n}
    with torch.no_grad(), adapter.decoder.oracle(0):
        after_a = model(data_a[0][0])
    learn(model, adapter, "b", data_b)
    for name, param in model.named_parameters():
        if name in shared:
            assert torch.equal(param, shared[name]), name  # nothing shared is ever written
    with torch.no_grad():
        with adapter.decoder.oracle(0):
            assert torch.equal(model(data_a[0][0]), after_a)  # skill a computes exactly what it did
        routed_a = model(data_a[0][0])
        assert adapter.decoder.last_decision.experts.tolist() == [0] * 8
        routed_b = model(data_b[0][0])
        assert adapter.decoder.last_decision.experts.tolist() == [1] * 8
        with adapter.decoder.oracle(1):
            assert torch.equal(model(data_b[0][0]), routed_b)
    assert torch.equal(routed_a, after_a)


def test_folded_inference_equals_the_factored_form_and_mixed_batches_serve_each_sample_its_own_skill():
    model, adapter = make((Role.ACTION_HEAD,))
    data_a, data_b = skill_data(0), skill_data(1)
    learn(model, adapter, "a", data_a)
    learn(model, adapter, "b", data_b)
    x = torch.cat([data_a[0][0][:4], data_b[0][0][:4]])
    ids = torch.tensor([0] * 4 + [1] * 4)
    with torch.no_grad(), adapter.decoder.oracle(ids):
        mixed = model(x)
    with torch.no_grad():
        for skill in (0, 1):
            with adapter.decoder.oracle(skill):
                folded = model(x)
            with torch.enable_grad(), adapter.decoder.oracle(skill):
                factored = model(x).detach()  # training keeps x W + s·(x A) B
            assert torch.allclose(folded, factored, atol=1e-5)
            rows = ids == skill
            assert torch.allclose(mixed[rows], folded[rows], atol=1e-5)
    layer = model.get_submodule("head.0")
    with torch.no_grad(), adapter.decoder.oracle(1):
        model(x)
        kept = layer._folded[1]
        model(x)
        assert layer._folded[1] is kept  # folded once per slot and weight version
        layer.lora_B[1].add_(1.0)
        model(x)
        assert layer._folded[1] is not kept


def test_routed_adapters_are_refused_where_they_cannot_be_routed():
    with pytest.raises(ValueError, match="MoE decoder"):
        make((Role.ACTION_HEAD,), decoder_experts=False)
    with pytest.raises(ValueError, match="routing_features='probe'"):
        make((Role.ACTION_HEAD,), routing_features="decoder")
    model, adapter = make((Role.ACTION_HEAD,))
    learn(model, adapter, "a", skill_data(0))
    adapter.decoder.rule = "paper"
    with pytest.raises(RuntimeError, match="rule 'affine'"), torch.no_grad():
        model(skill_data(0)[0][0])


def test_a_routed_adapter_that_runs_before_the_probe_is_refused_not_served_a_stale_decision():
    model, adapter = make((Role.VLM, Role.ACTION_HEAD), routing_probe="head.0")
    data = apart(skill_data(0), 3.0)
    learn(model, adapter, "a", data)
    learn(model, adapter, "b", apart(skill_data(1), -3.0))
    with torch.no_grad():
        adapter.forget_routing_context()
        with pytest.raises(RuntimeError, match="routed skill adapters must run after it"):
            model(data[0][0])


def test_a_pass_whose_routed_layers_run_before_the_probe_reads_the_probe_first_without_drawing_rng():
    model, adapter = make((Role.VLM, Role.ACTION_HEAD), routing_probe="head.0")
    data = apart(skill_data(0), 3.0)
    learn(model, adapter, "a", data)
    learn(model, adapter, "b", apart(skill_data(1), -3.0))
    x = data[0][0]
    with torch.no_grad(), adapter.decoder.oracle(0):
        expected = model(x)
    torch.manual_seed(3)
    reference = torch.rand(1)
    torch.manual_seed(3)
    adapter.read_routing_context(lambda: (torch.rand(1), model(x)))
    assert torch.equal(torch.rand(1), reference)  # the pass drew from a forked RNG
    with torch.no_grad():
        assert torch.equal(model(x), expected)  # the VLM's routed layers, before the probe, served skill a


def test_a_chunk_is_routed_once_and_a_later_chunk_on_the_same_skill_reuses_its_folded_weight(monkeypatch):
    model, adapter = make((Role.ACTION_HEAD,))
    data_a, data_b = apart(skill_data(0), -3.0), apart(skill_data(1), 3.0)
    learn(model, adapter, "a", data_a)
    learn(model, adapter, "b", data_b)
    layer = model.get_submodule("head.0")
    routes = []
    route = layer.route
    monkeypatch.setitem(layer.__dict__, "route", lambda x: routes.append(1) or route(x))
    xa, xb = data_a[0][0], data_b[0][0]
    with torch.no_grad():
        with adapter.decoder.oracle(0):
            expected_a = model(xa)
        with adapter.decoder.oracle(1):
            expected_b = model(xb)
        routes.clear()
        assert torch.equal(model(xa), expected_a) and routes == [1]
        kept = layer._plan
        assert torch.equal(model(xa + 0.0), expected_a)  # a new chunk (new features): decided anew, on skill a again
        assert routes == [1, 1] and layer._plan is kept  # ... whose plan still serves: nothing folded again
        assert torch.equal(layer(xa[:, :16]), layer(xa[:, :16]))  # a later call of the chunk: served by the plan
        assert len(routes) == 2
        assert torch.allclose(model(xb), expected_b) and layer._plan is not kept  # another skill: its own plan
        layer.lora_B[1].add_(1.0)  # a weight the plan read, written in place mid-chunk: served anew
        changed = layer(xb[:, :16])
        assert len(routes) == 4
        torch.testing.assert_close(
            changed, layer.base_layer(xb[:, :16]) + layer.scaling * xb[:, :16] @ (layer.lora_B[1] @ layer.lora_A[1]).T
        )
    with torch.no_grad(), adapter.decoder.oracle(0):
        model(xa)  # a forced expert is never served from a plan
        model(xa)
    assert len(routes) == 6


def test_eval_walks_a_routed_layer_as_one_module_and_sets_every_flag(monkeypatch):
    model, adapter = make((Role.ACTION_HEAD,))
    learn(model, adapter, "a", skill_data(0))
    calls = []
    train = torch.nn.ParameterList.train
    monkeypatch.setattr(torch.nn.ParameterList, "train", lambda self, mode=True: calls.append(1) or train(self, mode))
    for mode in (False, True, False):
        model.train(mode)
        assert all(module.training is mode for module in model.modules())
    assert calls == []  # the parameter lists' flags are set directly, not by a train() call each
    with pytest.raises(ValueError, match="boolean"):
        model.get_submodule("head.0").train("no")


def test_an_empty_bank_computes_the_base_layer_bit_for_bit():
    model, _ = make((Role.ACTION_HEAD,))
    layer = model.get_submodule("head.0")
    x = torch.randn(4, 16)
    assert layer.num_slots == 0
    for grad in (False, True):
        with torch.set_grad_enabled(grad):
            assert torch.equal(layer(x), layer.base_layer(x))
