"""The decoder router's rules: the paper's energy rule and the affine-subspace rule (the default)."""

from __future__ import annotations

import json

import pytest
import safetensors.torch
import torch
from torch import nn
from xvla_helpers import start_flip, xvla_batch

from lerobot_orthoskill import FeatureAwareMoEDecoder, OrthoSkillAdapter
from lerobot_orthoskill.adapter import ROUTING_AFFINE_BASIS_KEY, ROUTING_MEAN_KEY
from lerobot_orthoskill.routing import FeatureMoments, affine_scores
from lerobot_orthoskill.state import AdapterState

DIM, ACTION, TOKENS = 16, 4, 5


def skill_features(skill: int, samples: int, generator: torch.Generator) -> torch.Tensor:
    """(samples, TOKENS, DIM) features: a direction every skill shares, 10× stronger than the skill's own
    (a small offset and a unit variation along the skill's own direction), plus small noise."""
    x = 0.05 * torch.randn(samples, TOKENS, DIM, generator=generator)
    x[..., 0] += 10.0
    x[..., 2 + skill] += 0.3 + torch.randn(samples, TOKENS, generator=generator)
    return x


def bound_decoder(skills: int, generator: torch.Generator, rule: str, n_basis: int = 1) -> FeatureAwareMoEDecoder:
    """A decoder with one expert per skill, bound as a finished skill is: the paper's basis from a gradient made
    of the skill's features, the affine statistics from its features' moments."""
    decoder = FeatureAwareMoEDecoder(nn.Linear(DIM, ACTION), n_basis=n_basis, rule=rule)
    for skill in range(skills):
        index = decoder.add_expert()
        x = skill_features(skill, 64, generator)
        errors = torch.randn(64, TOKENS, ACTION, generator=generator)
        gradient = torch.einsum("bta,btd->ad", errors, x) / 64  # torch layout (d_out, d_in), as ∂L/∂W_k
        decoder.bind_routing_basis(index, gradient)
        moments = FeatureMoments(DIM)
        moments.add(x)
        decoder.set_routing_stats(index, *moments.affine_subspace(n_basis))
    return decoder


def accuracy(decoder: FeatureAwareMoEDecoder, skills: int, generator: torch.Generator) -> list[float]:
    out = []
    for skill in range(skills):
        x = skill_features(skill, 100, generator)
        out.append(float((decoder.select_experts(x).experts == skill).float().mean()))
    return out


def test_a_shared_dominant_direction_defeats_the_paper_rule_but_not_the_affine_one():
    generator = torch.Generator().manual_seed(0)
    paper = accuracy(bound_decoder(3, torch.Generator().manual_seed(1), "paper"), 3, generator)
    affine = accuracy(bound_decoder(3, torch.Generator().manual_seed(1), "affine"), 3, generator)
    assert min(affine) == 1.0
    # the energies follow how much of the shared direction each expert's basis caught, not the skill
    assert min(paper) < 0.5


def test_affine_rule_separates_skills_of_equal_norm_and_near_duplicates():
    generator = torch.Generator().manual_seed(2)
    decoder = FeatureAwareMoEDecoder(nn.Linear(DIM, ACTION), n_basis=2, rule="affine")
    # equal norms: every feature on the unit sphere, skills differ in direction only
    centres = torch.eye(DIM)[:3]
    for centre in centres:
        index = decoder.add_expert()
        x = torch.nn.functional.normalize(centre + 0.1 * torch.randn(200, DIM, generator=generator), dim=-1)
        moments = FeatureMoments(DIM)
        moments.add(x)
        decoder.bind_routing_basis(index, torch.randn(ACTION, DIM, generator=generator))
        decoder.set_routing_stats(index, *moments.affine_subspace(2))
    for skill, centre in enumerate(centres):
        x = torch.nn.functional.normalize(centre + 0.1 * torch.randn(100, DIM, generator=generator), dim=-1)
        assert (decoder.select_experts(x).experts == skill).float().mean() > 0.95
    # near-duplicates: the same mean, different directions of variation
    twins = FeatureAwareMoEDecoder(nn.Linear(DIM, ACTION), n_basis=1, rule="affine")
    for axis in (1, 2):
        index = twins.add_expert()
        x = torch.zeros(200, DIM)
        x[:, 0] = 1.0
        x[:, axis] = 3.0 * torch.randn(200, generator=generator)
        moments = FeatureMoments(DIM)
        moments.add(x + 0.01 * torch.randn(200, DIM, generator=generator))
        twins.bind_routing_basis(index, torch.randn(ACTION, DIM, generator=generator))
        twins.set_routing_stats(index, *moments.affine_subspace(1))
    probe = torch.zeros(2, DIM)
    probe[:, 0] = 1.0
    probe[0, 1], probe[1, 2] = 2.0, 2.0
    assert twins.select_experts(probe).experts.tolist() == [0, 1]


@pytest.mark.parametrize("form", ["quadratic", "per_token"])
def test_affine_scores_equal_the_direct_residual(form, monkeypatch):
    import lerobot_orthoskill.routing as routing

    if form == "per_token":  # the wide-feature form, forced on narrow features
        monkeypatch.setattr(routing, "QUADRATIC_FORM_MAX_FLOATS", 0)
    generator = torch.Generator().manual_seed(3)
    x = torch.randn(4, TOKENS, DIM, generator=generator)
    means = torch.randn(3, DIM, generator=generator)
    bases = torch.linalg.qr(torch.randn(3, DIM, 2, generator=generator)).Q
    bases[1, :, 1] = 0.0  # a skill whose features had rank 1: a zero column adds nothing
    assert routing.affine_terms(means, bases)[0] == form
    direct = torch.stack(
        [-((x - m) - (x - m) @ v @ v.T).square().sum(-1).mean(-1) for m, v in zip(means, bases, strict=True)],
        dim=-1,
    )
    torch.testing.assert_close(affine_scores(x, means, bases), direct, rtol=1e-4, atol=1e-4)


def test_feature_moments_give_the_mean_and_the_principal_directions():
    generator = torch.Generator().manual_seed(4)
    x = torch.randn(5000, DIM, generator=generator) * 0.01
    x[:, 3] += 5.0 * torch.randn(5000, generator=generator)
    x += torch.arange(DIM, dtype=torch.float32)
    moments = FeatureMoments(DIM)
    for part in x.split(700):  # in pieces, as the pass sees batches
        moments.add(part)
    mean, basis = moments.affine_subspace(2)
    torch.testing.assert_close(mean, x.mean(0), rtol=1e-5, atol=1e-4)
    assert abs(float(basis[3, 0])) > 0.999
    torch.testing.assert_close(basis.T @ basis, torch.eye(2), rtol=1e-5, atol=1e-5)


def test_the_affine_rule_without_statistics_names_the_fix():
    decoder = FeatureAwareMoEDecoder(nn.Linear(DIM, ACTION), n_basis=2, rule="affine")
    decoder.add_expert()
    decoder.bind_routing_basis(0, torch.randn(ACTION, DIM))
    with pytest.raises(RuntimeError, match="the paper's rule"):
        decoder.select_experts(torch.randn(2, DIM))
    decoder.rule = "paper"
    assert decoder.select_experts(torch.randn(2, DIM)).experts.tolist() == [0, 0]
    with pytest.raises(ValueError, match="routing rule must be one of"):
        decoder.rule = "nearest"


def test_compiled_affine_router_matches_eager():
    decoder = bound_decoder(3, torch.Generator().manual_seed(5), "affine").eval()
    x = torch.cat([skill_features(s, 3, torch.Generator().manual_seed(6)) for s in range(3)])
    x[..., 2:5] += 3.0 * torch.eye(3).repeat_interleave(3, 0)[:, None, :]  # unambiguous samples
    eager = decoder(x)
    chosen = decoder.last_decision.experts.clone()
    compiled = torch.compile(decoder, fullgraph=True, backend="eager")
    torch.testing.assert_close(compiled(x), eager)
    assert chosen.tolist() == [0] * 3 + [1] * 3 + [2] * 3


class TwoLayer(nn.Module):
    def __init__(self):
        super().__init__()
        self.body = nn.Linear(DIM, DIM)
        self.head = nn.Linear(DIM, ACTION)

    def forward(self, x):
        return self.head(torch.relu(self.body(x)))


def test_the_post_skill_pass_measures_the_statistics_and_the_state_keeps_them():
    from lerobot_orthoskill.roles import LayerSpec, Role

    torch.manual_seed(0)
    model = TwoLayer()
    adapter = OrthoSkillAdapter(
        model, [LayerSpec("body", Role.VLM, DIM, DIM, 0.99)], "head", rank=2, n_basis=2, routing_features="decoder"
    )
    assert adapter.decoder.rule == "affine"
    batches = [torch.randn(8, DIM) for _ in range(3)]
    loss = lambda x: model(x).square().mean()  # noqa: E731
    adapter.begin_skill(
        "a",
        lora_inits=dict(adapter.lora_inits(adapter.learn_skill_gradients("pre", batches, loss)).items()),
    )
    adapter.merge_adapters()
    gradients = adapter.learn_skill_gradients("post", batches, loss, progress=False)
    features = torch.relu(model.body(torch.cat(batches))).detach()
    torch.testing.assert_close(gradients[ROUTING_MEAN_KEY], features.mean(0), rtol=1e-5, atol=1e-5)
    consolidation = adapter.consolidate(gradients)
    state = AdapterState.capture(adapter, consolidation)
    assert "consolidated/routing_mean" in state.tensors and "consolidated/routing_affine_basis" in state.tensors
    adapter.apply_consolidation(consolidation)
    assert adapter.decoder.has_routing_stats.tolist() == [True]
    torch.testing.assert_close(adapter.decoder.routing_affine_bases[0], gradients[ROUTING_AFFINE_BASIS_KEY])


@pytest.fixture(scope="module")
def skill_checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("routing")
    start_flip(root, recipe="paper")[2].save_pretrained(root / "ckpt")  # (the old test rebuilds a paper-era file)
    return root / "ckpt"


def test_a_new_checkpoint_routes_by_the_affine_rule(skill_checkpoint):
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    policy = OrthoSkillPolicy.from_pretrained(skill_checkpoint)
    assert policy.config.routing == "affine" and policy.adapter.decoder.rule == "affine"
    assert policy.adapter.decoder.has_routing_stats.tolist() == [True]
    assert float(policy.adapter.decoder.routing_means[0].abs().sum()) > 0


def test_a_checkpoint_from_before_the_affine_rule_loads_and_keeps_the_paper_rule(skill_checkpoint, tmp_path):
    """As written before: config routing 'router', no statistics buffers, no consolidated statistics."""
    import shutil

    from lerobot_orthoskill.state import STATE_JSON, STATE_TENSORS
    from lerobot_policy_orthoskill.checkpoint import MODEL_FILE
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    old = tmp_path / "old"
    shutil.copytree(skill_checkpoint, old)
    config = json.loads((old / "config.json").read_text())
    config["routing"] = "router"
    for field in ("routing_features", "routing_probe", "recipe", "skill_adapters", "skill_adapter_rank"):  # since
        config.pop(field)
    (old / "config.json").write_text(json.dumps(config))
    state = json.loads((old / STATE_JSON).read_text())
    state["fingerprint"].pop("routing_probe")  # states written before frozen routing features lack it
    state.pop("integrity")  # and were format 1, without digests
    state["format_version"] = 1
    (old / STATE_JSON).write_text(json.dumps(state))
    for name, dropped in (
        (MODEL_FILE, (".routing_means", ".routing_affine_bases", ".has_routing_stats")),
        (STATE_TENSORS, ("routing_mean", "routing_affine_basis")),
    ):
        with safetensors.safe_open(old / name, framework="pt") as handle:
            metadata = handle.metadata()
        tensors = safetensors.torch.load_file(old / name)
        kept = {k: v for k, v in tensors.items() if not k.endswith(dropped)}
        assert len(kept) < len(tensors)
        safetensors.torch.save_file(kept, old / name, metadata=metadata)
    policy = OrthoSkillPolicy.from_pretrained(old)
    assert policy.config.routing == "paper" and policy.adapter.decoder.rule == "paper"
    fresh = OrthoSkillPolicy.from_pretrained(skill_checkpoint)
    torch.testing.assert_close(policy.adapter.decoder.routing_bases, fresh.adapter.decoder.routing_bases)
    # asking for the affine rule, which these experts have no statistics for, is refused at load, naming the fix
    config["routing"] = "affine"
    (old / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"without the affine rule's feature statistics.*--policy.routing=paper"):
        OrthoSkillPolicy.from_pretrained(old)


def test_the_paper_rule_is_the_energy_rule_bit_for_bit():
    from lerobot_orthoskill.routing import routing_energies

    decoder = bound_decoder(3, torch.Generator().manual_seed(7), "paper", n_basis=2)
    x = torch.cat([skill_features(s, 4, torch.Generator().manual_seed(8)) for s in range(3)])
    decision = decoder.select_experts(x)
    assert torch.equal(decision.energies, routing_energies(x, decoder.routing_bases))
    assert torch.equal(decision.experts, routing_energies(x, decoder.routing_bases).argmax(-1))


def test_a_mixed_batch_gives_each_sample_its_own_experts_output():
    decoder = bound_decoder(3, torch.Generator().manual_seed(9), "affine").eval()
    for index, expert in enumerate(decoder.experts):
        expert.data = torch.full_like(expert, float(index + 1))  # distinguishable experts
    x = torch.cat([skill_features(s, 2, torch.Generator().manual_seed(10)) for s in range(3)])
    x[..., 2:5] += 3.0 * torch.eye(3).repeat_interleave(2, 0)[:, None, :]
    mixed = decoder(x)
    assert decoder.last_decision.experts.tolist() == [0, 0, 1, 1, 2, 2]
    one_by_one = torch.cat([decoder(x[i : i + 1]) for i in range(len(x))])
    torch.testing.assert_close(mixed, one_by_one)


def test_the_affine_cache_follows_new_statistics_and_experts():
    decoder = bound_decoder(2, torch.Generator().manual_seed(11), "affine")
    x = skill_features(1, 8, torch.Generator().manual_seed(12))
    x[..., 3] += 3.0
    assert decoder.select_experts(x).experts.tolist() == [1] * 8
    decoder.set_routing_stats(0, decoder.routing_means[1].clone(), decoder.routing_affine_bases[1].clone())
    decoder.set_routing_stats(1, torch.full((DIM,), 50.0), decoder.routing_affine_bases[1].clone())
    assert decoder.select_experts(x).experts.tolist() == [0] * 8  # the cached terms were rebuilt
    index = decoder.add_expert()
    with pytest.raises(RuntimeError, match="no feature statistics"):
        decoder.bind_routing_basis(index, torch.randn(ACTION, DIM))
        decoder.select_experts(x)


# ---------------------------------------------------------------------- frozen routing features
class StemModel(nn.Module):
    """A frozen stem (never adapted: narrower than the adapted layers' threshold in a real base), then two adapted
    layers and the decoder: the first adapted layer's input is a function of the stem alone."""

    def __init__(self):
        super().__init__()
        self.stem = nn.Linear(DIM, DIM)
        self.body = nn.Linear(DIM, DIM)
        self.neck = nn.Linear(DIM, DIM)
        self.head = nn.Linear(DIM, ACTION)

    def forward(self, x):
        return self.head(torch.relu(self.neck(torch.relu(self.body(torch.tanh(self.stem(x)))))))


def _learn(adapter, model, name, inputs, targets, steps=200):
    loss = lambda batch: (model(batch[0]) - batch[1]).square().mean()  # noqa: E731
    batches = [(inputs[i : i + 16], targets[i : i + 16]) for i in range(0, len(inputs), 16)]
    adapter.begin_skill(name, adapter.learn_skill_gradients("pre", batches, loss, progress=False))
    optimizer = torch.optim.Adam(adapter.trainable_parameters().values(), lr=3e-2)
    for step in range(steps):
        optimizer.zero_grad()
        loss(batches[step % len(batches)]).backward()
        optimizer.step()
    adapter.merge_adapters()
    adapter.end_skill(adapter.learn_skill_gradients("post", batches, loss, progress=False))


def test_frozen_routing_features_stay_put_when_a_later_skill_moves_the_decoders_input():
    """Skill b retrains the adapted layers hard on inputs that overlap skill a's: the decoder's input for a's
    frames moves, the probe's (the first adapted layer's input) does not, and a's frames still route to a."""
    from lerobot_orthoskill.roles import LayerSpec, Role

    torch.manual_seed(0)
    model = StemModel()
    layers = [LayerSpec("body", Role.VLM, DIM, DIM, 0.5), LayerSpec("neck", Role.ACTION_HEAD, DIM, DIM, 0.5)]
    adapter = OrthoSkillAdapter(model, layers, "head", rank=4, n_basis=2, routing_features="probe")
    assert adapter.routing_probe == "body" and adapter.decoder.routing_features == "probe"
    g = torch.Generator().manual_seed(1)
    a_in, b_in = 0.1 * torch.randn(2, 64, DIM, generator=g)  # each skill varies along its own two directions
    a_in[:, :2] += 2.0 + 0.5 * torch.randn(64, 2, generator=g)
    b_in[:, 2:4] += 2.0 + 0.5 * torch.randn(64, 2, generator=g)
    _learn(adapter, model, "a", a_in, torch.randn(64, ACTION, generator=g))

    seen = []
    hook = model.body.register_forward_pre_hook(lambda module, args: seen.append(args[0].clone()))
    decoder_in = []
    hook2 = adapter.decoder.register_forward_hook(lambda module, args, output: decoder_in.append(args[0].clone()))
    with torch.no_grad():
        model(a_in)
    hook.remove(), hook2.remove()
    _learn(adapter, model, "b", b_in, 5 * torch.randn(64, ACTION, generator=g))
    after, decoder_after = [], []
    hook = get_probe(adapter).register_forward_pre_hook(lambda module, args: after.append(args[0].clone()))
    hook2 = adapter.decoder.register_forward_hook(lambda module, args, output: decoder_after.append(args[0].clone()))
    with torch.no_grad():
        model(a_in)
        routed_a = adapter.decoder.last_decision.experts
        model(b_in)
        routed_b = adapter.decoder.last_decision.experts
    hook.remove(), hook2.remove()
    assert torch.equal(after[0], seen[0])  # bit-identical: nothing upstream of the probe is trained
    assert (decoder_after[0] - decoder_in[0]).norm() > 1e-3 * decoder_in[
        0
    ].norm()  # ... while the decoder's input moved
    assert routed_a.tolist() == [0] * 64 and routed_b.tolist() == [1] * 64


def get_probe(adapter):
    from lerobot_orthoskill.surgery import get_submodule

    return get_submodule(adapter.model, adapter.routing_probe)


def external_decoder(skills: int, generator: torch.Generator) -> FeatureAwareMoEDecoder:
    """Affine statistics on external features of width DIM + 3, the decoder itself DIM wide."""
    decoder = FeatureAwareMoEDecoder(
        nn.Linear(DIM, ACTION), n_basis=1, rule="affine", routing_features="probe", routing_dim=DIM + 3, routing_rank=2
    )
    for skill in range(skills):
        index = decoder.add_expert()
        decoder.bind_routing_basis(index, torch.randn(ACTION, DIM, generator=generator))
        moments = FeatureMoments(DIM + 3)
        moments.add(torch.nn.functional.pad(skill_features(skill, 64, generator), (0, 3)))
        decoder.set_routing_stats(index, *moments.affine_subspace(2))
    return decoder


def test_external_features_are_decided_once_per_context_and_checked():
    g = torch.Generator().manual_seed(13)
    decoder = external_decoder(3, g).eval()
    with pytest.raises(RuntimeError, match="none were set"):
        decoder(torch.randn(2, TOKENS, DIM))
    context = torch.nn.functional.pad(torch.cat([skill_features(s, 2, g) for s in range(3)]), (0, 3))
    context[..., 2:5] += 3.0 * torch.eye(3).repeat_interleave(2, 0)[:, None, :]
    decoder.set_routing_context(context)
    with decoder.record_routing() as log:
        for _ in range(4):  # four denoising steps of one chunk, whatever the decoder's own input
            decoder(torch.randn(6, TOKENS, DIM, generator=g))
    assert all(d.experts.tolist() == [0, 0, 1, 1, 2, 2] for d in log)
    decoder.set_routing_context(context.flip(0))  # the next chunk: decided anew
    decoder(torch.randn(6, TOKENS, DIM))
    assert decoder.last_decision.experts.tolist() == [2, 2, 1, 1, 0, 0]
    with pytest.raises(RuntimeError, match="batch of 6"):
        decoder(torch.randn(2, TOKENS, DIM))
    with pytest.raises(ValueError, match=r"have 16 dims, the router.s statistics 19"):
        decoder.set_routing_context(torch.randn(2, DIM))
    compiled = torch.compile(decoder, fullgraph=True, backend="eager")
    x = torch.randn(6, TOKENS, DIM)
    decoder.set_routing_context(context)
    eager = decoder(x)
    decoder.set_routing_context(context)
    torch.testing.assert_close(compiled(x), eager)


def test_a_policy_routes_on_its_text_encoders_first_layer_once_per_chunk(skill_checkpoint, monkeypatch):
    import lerobot_orthoskill.decoder as decoder_module
    from lerobot_policy_orthoskill.cli import checkpoint_summary
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    policy = OrthoSkillPolicy.from_pretrained(skill_checkpoint)
    adapter = policy.adapter
    # the first query projection of the text encoder: the first adapted module to run, reading images and instruction
    assert adapter.routing_probe == "model.vlm.language_model.encoder.layers.0.self_attn.q_proj"
    assert (
        adapter.routing_probe in {layer.name for layer in adapter.layers} and policy.config.routing_features == "probe"
    )
    assert adapter.decoder.routing_dim == adapter.layers[0].in_features
    state = json.loads((skill_checkpoint / "orthoskill_state.json").read_text())
    assert state["fingerprint"]["routing_probe"] == [adapter.routing_probe, adapter.decoder.routing_dim]
    summary = checkpoint_summary(skill_checkpoint)
    assert summary["expert_bank"]["routing_features"] == f"input of {adapter.routing_probe}"
    fires, scored = [], []
    handle = get_probe(adapter).register_forward_pre_hook(lambda module, args: fires.append(1))
    score = decoder_module.affine_scores_from_terms
    monkeypatch.setattr(decoder_module, "affine_scores_from_terms", lambda *a: scored.append(1) or score(*a))
    batch = {k: v for k, v in xvla_batch(policy.base, batch_size=2).items() if k != "action"}
    with torch.no_grad(), adapter.decoder.record_routing() as log:
        policy.predict_action_chunk(batch)
    handle.remove()
    # the probe ran once (the VLM's pass), the router scored once, and every denoising step used that decision
    assert len(fires) == 1 and len(scored) == 1 and len(log) == policy.base.config.num_denoising_steps > 1


def test_a_checkpoint_routed_on_decoder_features_keeps_them(skill_checkpoint, tmp_path):
    """Written by the affine rule before frozen features existed: no routing_features in config.json, no probe in
    the state's fingerprint. It loads routing on the decoder's input (what its statistics were taken on)."""
    import shutil

    from lerobot_orthoskill.state import STATE_JSON
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    old = tmp_path / "decoder_features"
    shutil.copytree(skill_checkpoint, old)
    config = json.loads((old / "config.json").read_text())
    for field in ("routing_features", "routing_probe"):
        config.pop(field)
    (old / "config.json").write_text(json.dumps(config))
    state = json.loads((old / STATE_JSON).read_text())
    state["fingerprint"].pop("routing_probe")
    state.pop("integrity")  # (format 1 then: no digests)
    state["format_version"] = 1
    (old / STATE_JSON).write_text(json.dumps(state))
    policy = OrthoSkillPolicy.from_pretrained(old)
    assert policy.config.routing_features == "decoder" and policy.adapter.routing_probe is None
    assert policy.adapter.decoder.routing_features == "decoder" and policy.adapter.decoder.rule == "affine"
    batch = {k: v for k, v in xvla_batch(policy.base, batch_size=2).items() if k != "action"}
    with torch.no_grad(), policy.record_routing() as log:
        policy.predict_action_chunk(batch)
    assert len(log) == policy.base.config.num_denoising_steps and all(d.experts.tolist() == [0, 0] for d in log)


def test_a_load_that_asks_for_other_routing_features_is_refused_naming_both(skill_checkpoint):
    """The checkpoint's routing features are the checkpoint's: a flag that asks for others is an error, and the
    config is never rewritten behind the user's back."""
    from lerobot.configs import PreTrainedConfig

    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    config = PreTrainedConfig.from_pretrained(skill_checkpoint, cli_overrides=["--routing_features=decoder"])
    assert config.routing_features == "decoder"
    with pytest.raises(ValueError, match=r"routes on the input of .*--policy.routing_features=decoder cannot apply"):
        OrthoSkillPolicy.from_pretrained(skill_checkpoint, config=config)
    config = PreTrainedConfig.from_pretrained(skill_checkpoint, cli_overrides=["--routing_probe=model.nowhere"])
    with pytest.raises(ValueError, match=r"--policy.routing_probe=model.nowhere cannot apply"):
        OrthoSkillPolicy.from_pretrained(skill_checkpoint, config=config)
    # the rule is a choice at load: the paper's rule and the oracle load the same bank
    for rule in ("paper", "oracle"):
        config = PreTrainedConfig.from_pretrained(skill_checkpoint, cli_overrides=[f"--routing={rule}"])
        policy = OrthoSkillPolicy.from_pretrained(skill_checkpoint, config=config)
        assert policy.config.routing == rule and policy.adapter.decoder.rule == rule


def test_old_option_spellings_still_decode():
    from lerobot_orthoskill.options import RoutingFeatures, RoutingRule, choice
    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig

    assert RoutingRule("router") is RoutingRule.PAPER and RoutingFeatures("frozen") is RoutingFeatures.PROBE
    assert OrthoSkillConfig(routing_features="frozen", routing="router").routing_features is RoutingFeatures.PROBE
    with pytest.raises(ValueError, match="routing_features must be one of 'probe' or 'decoder', got 'nope'"):
        choice(RoutingFeatures, "nope", "routing_features")


def test_the_oracle_rule_serves_only_with_skill_ids():
    decoder = bound_decoder(2, torch.Generator().manual_seed(3), "oracle", n_basis=2)
    x = torch.randn(2, 4, decoder.in_features)
    with pytest.raises(RuntimeError, match=r"'oracle'.*decoder\.oracle"):
        decoder(x)
    with decoder.oracle(torch.tensor([1, 0])):
        decoder(x)
    assert decoder.last_decision.experts.tolist() == [1, 0] and decoder.last_decision.forced


def chunk_context(generator: torch.Generator) -> torch.Tensor:
    """External features of six samples, two per skill, that the affine rule routes to [0, 0, 1, 1, 2, 2]."""
    context = torch.nn.functional.pad(torch.cat([skill_features(s, 2, generator) for s in range(3)]), (0, 3))
    context[..., 2:5] += 3.0 * torch.eye(3).repeat_interleave(2, 0)[:, None, :]
    return context


def test_a_chunks_later_calls_are_served_by_its_plan_until_anything_changes(monkeypatch):
    g = torch.Generator().manual_seed(17)
    decoder = external_decoder(3, g).eval()
    for expert in decoder.experts:
        nn.init.normal_(expert, generator=g)
    selections = []
    select = decoder.select_experts
    monkeypatch.setattr(decoder, "select_experts", lambda x: selections.append(1) or select(x))
    context, x = chunk_context(g), torch.randn(6, TOKENS, DIM, generator=g)
    routed = [0, 0, 1, 1, 2, 2]
    expected = decoder.base(x) + torch.stack([x[b] @ decoder.experts[k].T for b, k in enumerate(routed)])
    decoder.set_routing_context(context)
    with torch.no_grad():
        outputs = [decoder(x) for _ in range(4)]  # one chunk's denoising steps
        assert len(selections) == 1 and decoder.last_decision.experts.tolist() == routed
        for out in outputs:
            torch.testing.assert_close(out, expected)
        decoder.set_routing_context(context)  # the same tensor again (a probe outside the denoising loop)
        decoder(x)
        assert len(selections) == 1
        context.mul_(1.0)  # written in place: decided anew
        decoder.set_routing_context(context)
        decoder(x)
        assert len(selections) == 2
        with decoder.oracle(1):  # forcing an expert bypasses the plan
            torch.testing.assert_close(decoder(x), decoder.base(x) + x @ decoder.experts[1].T)
        torch.testing.assert_close(decoder(x), expected)  # ... and the chunk's plan serves again after it
        assert len(selections) == 3
        decoder.experts[2].mul_(2.0)  # a weight the plan read changed: served anew
        doubled = expected.clone()
        doubled[4:] = decoder.base(x[4:]) + x[4:] @ decoder.experts[2].T
        torch.testing.assert_close(decoder(x), doubled)
        assert len(selections) == 4
    with decoder.record_routing() as log, torch.no_grad():
        decoder(x), decoder(x)
    assert len(log) == 2 and len(selections) == 6  # a routing log records every call: no call is served by a plan
    torch.testing.assert_close(decoder(x), doubled)  # autograd on: the two-term path
    assert len(selections) == 7


def test_a_later_chunk_decided_upstream_on_the_same_expert_is_served_by_the_kept_plan():
    g = torch.Generator().manual_seed(21)
    decoder = external_decoder(3, g).eval()
    for expert in decoder.experts:
        nn.init.normal_(expert, generator=g)
    context = chunk_context(g)[2:4]  # two samples of skill 1: one expert for the batch
    x = torch.randn(2, TOKENS, DIM, generator=g)
    expected = decoder.base(x) + x @ decoder.experts[1].T
    with torch.no_grad():
        decoder.set_routing_context(context)
        torch.testing.assert_close(decoder(x), expected)
        plan = decoder._plan
        assert plan is not None and plan.single == 1
        # the next chunk: new features, decided before the decoder runs (as routed skill adapters do)
        decoder.set_routing_context(context.clone())
        upstream = decoder.select_experts(context)
        assert upstream is not plan.decision and upstream.single_expert() == 1
        torch.testing.assert_close(decoder(x), expected)
        assert decoder._plan is plan and plan.decision is upstream and decoder.last_decision is upstream
        decoder.set_routing_context(chunk_context(g)[4:6])  # a chunk of skill 2: not the kept plan's expert
        decoder.select_experts(context).single_expert()
        torch.testing.assert_close(decoder(x), decoder.base(x) + x @ decoder.experts[2].T)
        assert decoder._plan is not plan


def test_the_standing_decision_is_the_contexts_only_while_nothing_forces_an_expert():
    g = torch.Generator().manual_seed(22)
    decoder = external_decoder(3, g).eval()
    decoder.set_routing_context(chunk_context(g)[2:4])
    assert decoder.standing_decision is None  # nothing decided yet
    decided = decoder.select_experts(torch.zeros(2, TOKENS, DIM))
    assert decoder.standing_decision is decided
    with decoder.oracle(0):
        assert decoder.standing_decision is None
    assert decoder.standing_decision is decided
    with decoder.base_only():
        assert decoder.standing_decision is None
    decoder.active_expert = 2
    assert decoder.standing_decision is None
    decoder.active_expert = None
    assert decoder.standing_decision is decided
    decoder.set_routing_context(None)
    assert decoder.standing_decision is None


def test_one_expert_for_the_batch_is_folded_into_the_base_at_inference_only():
    from lerobot_orthoskill.decoder import FOLDS

    g = torch.Generator().manual_seed(18)
    base = nn.Linear(DIM, ACTION)
    decoder = FeatureAwareMoEDecoder(base, n_basis=1)
    index = decoder.add_expert()
    nn.init.normal_(decoder.experts[index], generator=g)
    decoder.active_expert = index
    x = torch.randn(3, TOKENS, DIM, generator=g)
    # training: the two terms, bit for bit what the optimizer always saw
    assert torch.equal(decoder(x), base(x) + nn.functional.linear(x, decoder.experts[index]))
    with torch.no_grad():
        torch.testing.assert_close(decoder(x), base(x) + x @ decoder.experts[index].T)
        assert "torch.nn.modules.linear.Linear" in FOLDS and decoder._folded is not None
        base.weight.add_(0.5)  # the folded copy follows in-place writes of either weight
        decoder.experts[index].mul_(-1.0)
        torch.testing.assert_close(decoder(x), base(x) + x @ decoder.experts[index].T)
