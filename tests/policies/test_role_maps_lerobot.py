"""Role maps checked on LeRobot 0.6.1's own SmolVLA, pi0 and pi0.5 module trees.

SmolVLA, pi0 and pi0.5 are built as tiny random-init instances on CPU (see other_bases.py: a local
tiny SmolVLM folder; pi0's hard-coded Gemma/SigLIP sizes shrunk while constructing), where adapters
are inserted and the wrapped forward is compared with the bare one. The real-size pi0 and pi0.5
(~4 B parameters) are built on the ``meta`` device to check which of their layers are eligible.
"""

import copy

import pytest
import torch
from torch import nn

from lerobot_orthoskill import FeatureAwareMoEDecoder, OrthoSkillAdapter, Role
from lerobot_orthoskill.lora import OrthogonalLoraLinear
from lerobot_policy_orthoskill.role_maps import BUILTIN_ROLES, resolve_roles
from orthoskill_bench.fixtures.other_bases import build_pi0, build_pi05, build_tiny_smolvla, random_batch


@pytest.fixture(scope="module")
def tiny_bases(tmp_path_factory):
    torch.manual_seed(0)
    return {
        "smolvla": build_tiny_smolvla(tmp_path_factory.mktemp("smolvla")),
        "pi0": build_pi0("cpu"),
        "pi05": build_pi05("cpu"),
    }


@pytest.mark.parametrize("kind", ["smolvla", "pi0", "pi05"])
def test_adapters_insert_and_wrapping_is_exact(tiny_bases, kind):
    policy = copy.deepcopy(tiny_bases[kind]).eval()
    bare = copy.deepcopy(policy)
    role_map, min_dims = resolve_roles(kind, policy)
    adapter = OrthoSkillAdapter.from_role_map(policy, role_map, min_dims, rank=4)
    roles = {role: [layer.name for layer in adapter.layers if layer.role is role] for role in Role}
    assert roles[Role.VLM] and roles[Role.ACTION_HEAD]
    assert all(n.startswith(role_map.vlm) for n in roles[Role.VLM])
    assert not any("lm_head" in layer.name for layer in adapter.layers)
    assert isinstance(policy.model.action_out_proj, FeatureAwareMoEDecoder)
    assert type(policy.model.action_out_proj.base) is nn.Linear

    grads = {name: torch.randn_like(p, dtype=torch.float32) for name, p in adapter.pre_skill_targets().items()}
    adapter.begin_skill("s", grads)
    assert sum(isinstance(m, OrthogonalLoraLinear) for m in policy.modules()) == len(adapter.layers)
    batch = random_batch(policy)
    torch.manual_seed(7)
    wrapped = policy.forward(batch)[0]
    torch.manual_seed(7)
    reference = bare.forward(batch)[0]
    # Bit-identity is asserted on X-VLA (test_xvla.py); Gemma's kernels here may pick another
    # summation order once the layer output is a fresh tensor, so allow float round-off.
    torch.testing.assert_close(wrapped, reference, rtol=1e-6, atol=1e-6)
    wrapped.backward()
    # The action expert reads the VLM's keys/values at every layer, so the VLM's *last* layer's
    # attention output and MLP never reach the action loss: those adapters get no gradient (and so
    # never move). Every other adapter and the expert must receive one.
    no_grad = [n for n, p in adapter.trainable_parameters().items() if p.grad is None]
    vlm_layers = sorted({int(n.split(".layers.")[1].split(".")[0]) for n in roles[Role.VLM] if ".layers." in n})
    assert all(n.startswith(role_map.vlm) and f".layers.{vlm_layers[-1]}." in n for n in no_grad), no_grad


def test_smolvla_roles_use_each_parts_own_width(tiny_bases):
    policy = copy.deepcopy(tiny_bases["smolvla"])
    _, min_dims = resolve_roles("smolvla", policy)
    assert min_dims[Role.VLM] == policy.model.vlm_with_expert.config.text_config.hidden_size
    assert min_dims[Role.ACTION_HEAD] == policy.model.vlm_with_expert.expert_hidden_size < min_dims[Role.VLM]


def test_pi05_has_no_state_projection():
    head = BUILTIN_ROLES["pi05"].role_map.action_head
    assert "model.state_proj" not in head and "model.time_mlp_in" in head


@pytest.mark.parametrize("kind,build", [("pi0", build_pi0), ("pi05", build_pi05)])
def test_real_size_pi_eligibility_on_meta(kind, build):
    from lerobot_orthoskill import discover_layers

    policy = build("meta")
    role_map, min_dims = resolve_roles(kind, policy)
    assert min_dims == {Role.VLM: 2048, Role.ACTION_HEAD: 1024}
    layers = discover_layers(policy, role_map, min_dims)
    vlm = [layer for layer in layers if layer.role is Role.VLM]
    head = [layer for layer in layers if layer.role is Role.ACTION_HEAD]
    # Gemma-2B: 18 layers × (q, o, gate, up, down); k/v (2048→256) and SigLIP (1152 wide) are too narrow.
    assert len(vlm) == 18 * 5 and not any("vision_tower" in layer.name or "k_proj" in layer.name for layer in vlm)
    assert all(
        layer.name.startswith("model.paligemma_with_expert.gemma_expert") or layer.name.startswith("model.")
        for layer in head
    )
    assert not any("lm_head" in layer.name for layer in layers)
    decoder = policy.get_submodule(role_map.decoder)
    assert (decoder.in_features, decoder.out_features) == (1024, 32)
