"""The core on a real (tiny, random-init, offline) LeRobot X-VLA — the paper's base model."""

import copy

import torch
from xvla_helpers import xvla_batch

from lerobot_orthoskill import FeatureAwareMoEDecoder, OrthoSkillAdapter, Role
from lerobot_orthoskill.lora import OrthogonalLoraLinear
from lerobot_policy_orthoskill.role_maps import resolve_roles


def adapter_for(policy, rank=4):
    role_map, min_dims = resolve_roles("xvla", policy)
    return OrthoSkillAdapter.from_role_map(policy, role_map, min_dims, rank=rank, n_basis=4)


def seeded(fn, seed=123):
    torch.manual_seed(seed)
    return fn()


def policy_loss(policy):
    return lambda batch: policy.forward(batch)[0]


def test_role_discovery_finds_the_expected_layers(tiny_xvla):
    adapter = adapter_for(tiny_xvla)
    by_role = {role: [layer.name for layer in adapter.layers if layer.role is role] for role in Role}
    # Florence-2's BART encoder (d_model 64 = hidden) is VLM; the DaViT vision tower (width 32) is too narrow.
    assert by_role[Role.VLM] == [
        f"model.vlm.language_model.encoder.layers.0.{n}"
        for n in ("self_attn.k_proj", "self_attn.v_proj", "self_attn.q_proj", "self_attn.out_proj", "fc1", "fc2")
    ]
    blocks = [
        f"model.transformer.blocks.{i}.{n}" for i in range(2) for n in ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")
    ]
    assert by_role[Role.ACTION_HEAD] == [*blocks, "model.transformer.vlm_proj", "model.transformer.aux_visual_proj"]
    assert not any("action_decoder" in layer.name or "vision_tower" in layer.name for layer in adapter.layers)
    decoder = tiny_xvla.model.transformer.action_decoder
    assert isinstance(decoder, FeatureAwareMoEDecoder)
    assert type(decoder.base).__name__ == "DomainAwareLinear"
    assert (decoder.in_features, decoder.out_features) == (64, tiny_xvla.model.dim_action)


def test_wrapping_is_bit_identical_with_zero_experts_and_with_b_zero(tiny_xvla):
    bare = copy.deepcopy(tiny_xvla)
    batch = xvla_batch(tiny_xvla)
    infer = {k: v for k, v in batch.items() if k != "action"}
    ref_loss = seeded(lambda: bare.forward(batch)[0])
    ref_chunk = seeded(lambda: bare.predict_action_chunk(infer))

    adapter = adapter_for(tiny_xvla)  # decoder wrapped, no expert yet
    assert torch.equal(seeded(lambda: tiny_xvla.forward(batch)[0]), ref_loss)
    assert torch.equal(seeded(lambda: tiny_xvla.predict_action_chunk(infer)), ref_chunk)

    grads = adapter.learn_skill_gradients("pre", [batch], policy_loss(tiny_xvla), progress=False)
    adapter.begin_skill("pick", grads)  # LoRA with B = 0 and a zero expert
    assert sum(isinstance(m, OrthogonalLoraLinear) for m in tiny_xvla.modules()) == len(adapter.layers)
    assert torch.equal(seeded(lambda: tiny_xvla.forward(batch)[0]), ref_loss)
    assert torch.equal(seeded(lambda: tiny_xvla.predict_action_chunk(infer)), ref_chunk)


def test_one_sgd_step_on_b_moves_only_allowed_directions(tiny_xvla):
    adapter = adapter_for(tiny_xvla)
    loss = policy_loss(tiny_xvla)
    data_a = [xvla_batch(tiny_xvla, seed=s, tasks=["flip the cup upright"] * 4) for s in range(2)]
    data_b = [xvla_batch(tiny_xvla, seed=10 + s, tasks=["push the tripod onto the sponge"] * 4) for s in range(2)]

    adapter.begin_skill("flip", adapter.learn_skill_gradients("pre", data_a, loss, progress=False))
    opt = torch.optim.SGD(adapter.trainable_parameters().values(), lr=0.05)
    for batch in data_a:
        opt.zero_grad()
        loss(batch).backward()
        opt.step()
    adapter.merge_adapters()
    record = adapter.end_skill(adapter.learn_skill_gradients("post", data_a, loss, progress=False))
    assert record.added_dims_by_role["vlm"] > 0 and record.added_dims_by_role["action_head"] > 0
    assert all(s.rank <= s.dim for s in adapter.subspaces.values())

    bases = {name: s.basis.clone() for name, s in adapter.subspaces.items()}
    adapter.begin_skill("push", adapter.learn_skill_gradients("pre", data_b, loss, progress=False))
    old_expert = adapter.decoder.experts[0].detach().clone()
    before = {
        layer.name: tiny_xvla.get_submodule(layer.name).base_layer.weight.detach().clone() for layer in adapter.layers
    }
    opt = torch.optim.SGD(adapter.trainable_parameters().values(), lr=0.05)
    opt.zero_grad()
    loss(data_b[0]).backward()
    opt.step()
    moved = 0
    for layer in adapter.layers:
        module = tiny_xvla.get_submodule(layer.name)
        assert torch.equal(module.base_layer.weight, before[layer.name])  # base frozen
        delta = module.delta_weight().detach()  # (d_out, d_in)
        moved += int(delta.abs().max() > 0)
        if bases[layer.name].shape[1]:
            # x ΔW = 0 for every x in span(M) of the first skill.
            assert (delta @ bases[layer.name]).abs().max() <= 1e-6 * max(1.0, float(delta.abs().max())), layer.name
    assert moved > 0
    assert torch.equal(adapter.decoder.experts[0], old_expert)
    assert adapter.decoder.experts[1].abs().max() > 0


def test_an_expert_folded_into_x_vlas_domain_aware_decoder_equals_the_two_terms(tiny_xvla):
    import lerobot_policy_orthoskill.role_maps  # noqa: F401  (registers the fold)

    base = copy.deepcopy(tiny_xvla.model.transformer.action_decoder)
    decoder = FeatureAwareMoEDecoder(base, n_basis=2)
    index = decoder.add_expert()
    torch.nn.init.normal_(decoder.experts[index], generator=torch.Generator().manual_seed(5))
    decoder.active_expert = index
    domains = torch.tensor([0, 1, 0])
    for x in (torch.randn(3, base.input_size), torch.randn(3, 7, base.input_size)):
        with torch.no_grad():
            folded = decoder(x, domains)
        two_terms = base(x, domains) + torch.nn.functional.linear(x, decoder.experts[index])
        torch.testing.assert_close(folded, two_terms)
    assert decoder._folded is not None  # served by the DomainAwareLinear fold, not the two-term fallback


def bind_random_experts(decoder, skills, rank=2, seed=0):
    """``decoder`` with ``skills`` experts bound to random routing bases and affine statistics, as after that many
    skills; returns it."""
    generator = torch.Generator().manual_seed(seed)
    for _ in range(skills):
        index = decoder.add_expert()
        decoder.set_routing_basis(
            index, torch.linalg.qr(torch.randn(decoder.in_features, rank, generator=generator))[0]
        )
        directions = torch.linalg.qr(torch.randn(decoder.routing_dim, rank, generator=generator))[0]
        decoder.set_routing_stats(index, torch.randn(decoder.routing_dim, generator=generator), directions)
    return decoder


def test_a_vlm_too_narrow_to_adapt_routes_on_its_output_once_per_chunk(tmp_path):
    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla

    policy = build_tiny_xvla(tmp_path, hidden_size=128).eval()  # the head is wider than Florence's 64
    role_map, min_dims = resolve_roles("xvla", policy)
    adapter = OrthoSkillAdapter.from_role_map(
        policy, role_map, min_dims, rank=4, n_basis=2, routing_features="probe", routing_rank=2
    )
    assert adapter.layers[0].role is Role.ACTION_HEAD and adapter.routing_probe == "model.transformer.vlm_proj"
    decoder = bind_random_experts(adapter.decoder, 2)
    decisions = []
    handle = decoder.register_forward_hook(lambda module, args, out: decisions.append(id(module.last_decision)))
    batch = {k: v for k, v in xvla_batch(policy, batch_size=2).items() if k != "action"}
    with torch.no_grad():
        policy.predict_action_chunk(batch)
    handle.remove()
    # vlm_proj runs at every denoising step on the same VLM output: one decision serves the chunk
    assert len(decisions) == policy.config.num_denoising_steps > 1 and len(set(decisions)) == 1


def test_a_vision_tower_wide_enough_to_adapt_leaves_the_router_on_the_text_encoder(tmp_path):
    """At X-VLA-0.9B's sizes Florence's vision tower is as wide as the head, so its window attention is the first
    adapted layer. That layer sees a row per image window, not per sample: the default probe must be the text
    encoder's first layer, and a chunk must route on it (a window-attention probe failed the first chunk)."""
    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, tiny_florence_config

    policy = build_tiny_xvla(tmp_path, florence_config=tiny_florence_config(vision_dim=64)).eval()
    role_map, min_dims = resolve_roles("xvla", policy)
    adapter = OrthoSkillAdapter.from_role_map(policy, role_map, min_dims, rank=4, n_basis=2, routing_rank=2)
    assert adapter.layers[0].name.startswith("model.vlm.vision_tower.")
    assert adapter.routing_probe == "model.vlm.language_model.encoder.layers.0.self_attn.q_proj"
    decoder = bind_random_experts(adapter.decoder, 2)
    batch = {k: v for k, v in xvla_batch(policy, batch_size=3).items() if k != "action"}
    with torch.no_grad(), decoder.record_routing() as log:
        actions = policy.predict_action_chunk(batch)
    assert actions.shape[0] == 3 and torch.isfinite(actions).all()
    assert log and all(decision.experts.shape == (3,) for decision in log)
