"""Role maps of LeRobot 0.6.x flow-matching policies: where the VLM, ActionHead and decoder live.

Verified against LeRobot 0.6.1's module trees (``tests/test_role_maps_lerobot.py`` builds each base
offline and checks the names). Module names are those of ``policy.named_modules()``.

* **X-VLA** (``xvla``): ``model.vlm`` (Florence-2, text decoder deleted) → VLM; ``model.transformer``
  (SoftPromptedTransformer) → ActionHead; ``model.transformer.action_decoder`` (a
  ``DomainAwareLinear``, hidden → max_action_dim) → decoder. Hidden size: ``config.hidden_size`` for both. When
  the VLM is narrower than the head (no VLM layer adapted) the router reads ``model.transformer.vlm_proj``'s input,
  the VLM's output, instead of the first adapted layer's (which runs at every denoising step). Serving an expert
  folds it into the ``DomainAwareLinear``'s per-domain weights (a :class:`~lerobot_orthoskill.decoder.DecoderFold`).
* **SmolVLA** (``smolvla``): ``model.vlm_with_expert.vlm`` → VLM; the action expert
  ``model.vlm_with_expert.lm_expert`` plus ``model.state_proj``, ``model.action_in_proj``,
  ``model.action_time_mlp_in/out`` → ActionHead; ``model.action_out_proj`` → decoder. The expert is
  narrower than the VLM (``expert_width_multiplier``), so each role is compared to its own hidden size.
  The VLM's unused ``lm_head`` is excluded. The router reads the input of the text model's first query
  projection: the first adapted layer is the vision connector, which never sees the instruction.
* **pi0** (``pi0``): ``model.paligemma_with_expert.paligemma`` → VLM; ``...gemma_expert`` plus the
  same four projections → ActionHead; ``model.action_out_proj`` → decoder. Hidden sizes 2048 / 1024.
  Both unused ``lm_head`` layers (hidden → 257152 vocab) are excluded.
* **pi0.5** (``pi05``): like pi0, but it has no ``state_proj`` (state is tokenized into the prompt)
  and its time MLP is ``model.time_mlp_in/out``; the expert's adaRMS ``*.dense`` conditioning layers
  are linear layers of the ActionHead and are adapted when wide enough. Its bases grow from the layers' inputs
  (``basis_source="activation"``) unless told otherwise: its expert's inputs look alike for every skill, and
  gradient bases were measured to leave old skills exposed.

Noticed on SmolVLA and pi0/pi0.5: the action expert reads the VLM's keys/values at every layer, so
the VLM's last layer's attention output and MLP never reach the action loss. Their adapters get no
gradient and never move (harmless: no forgetting, no basis growth); they are left in the map so the
rule "every wide linear layer of the VLM" stays the paper's.

Any other policy: pass a custom map (``OrthoSkillConfig.role_map``), see :func:`role_map_from_dict`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from lerobot_orthoskill.decoder import DecoderFold, register_fold
from lerobot_orthoskill.options import BasisSource
from lerobot_orthoskill.roles import Role, RoleMap


@dataclass(frozen=True)
class BaseRoles:
    """A role map, how to read the base's hidden size(s) for layer eligibility, and what its bases grow from."""

    role_map: RoleMap
    hidden_sizes: Callable[[nn.Module], dict[Role, int]]
    #: ``--policy.basis_source`` when none is given: the paper's gradient bases, except where they were measured to
    #: leave old skills exposed (``orthoskill_bench.studies.base_protection``).
    basis_source: BasisSource = BasisSource.GRADIENT


def default_basis_source(policy_type: str, custom_role_map: bool) -> BasisSource:
    """What a base's subspace bases grow from when ``--policy.basis_source`` is not set."""
    if custom_role_map or policy_type not in BUILTIN_ROLES:
        return BasisSource.GRADIENT
    return BUILTIN_ROLES[policy_type].basis_source


def _same(size: int) -> dict[Role, int]:
    return {Role.VLM: int(size), Role.ACTION_HEAD: int(size)}


def _xvla_hidden(policy: nn.Module) -> dict[Role, int]:
    return _same(policy.config.hidden_size)


def _smolvla_hidden(policy: nn.Module) -> dict[Role, int]:
    vlm_with_expert = policy.model.vlm_with_expert
    return {
        Role.VLM: vlm_with_expert.config.text_config.hidden_size,
        Role.ACTION_HEAD: vlm_with_expert.expert_hidden_size,
    }


def _pi_hidden(policy: nn.Module) -> dict[Role, int]:
    pg = policy.model.paligemma_with_expert
    return {Role.VLM: pg.paligemma.config.text_config.hidden_size, Role.ACTION_HEAD: pg.gemma_expert.config.hidden_size}


def _domain_aware_folded_weight(base: nn.Module, expert: Tensor) -> Tensor:
    """Every domain's weight of X-VLA's ``DomainAwareLinear`` with the expert added, in its embedding's layout
    (``num_domains × (d_in·d_out)``, rows viewed as ``d_in × d_out``): ``W_domain + W_kᵀ``."""
    weight = base.fc.weight.view(-1, base.input_size, base.output_size)
    return (weight + expert.T.to(weight.dtype)).flatten(1)


def _domain_aware_forward(base: nn.Module, folded: Tensor, features: Tensor, domain_id: Tensor) -> Tensor:
    """``DomainAwareLinear.forward`` (LeRobot 0.6.1) on the folded weights, op for op."""
    batch = domain_id.shape[0]
    x = features.unsqueeze(1) if features.dim() == 2 else features
    weight = nn.functional.embedding(domain_id, folded).view(batch, base.input_size, base.output_size)
    bias = base.bias(domain_id).view(batch, 1, base.output_size)
    y = torch.matmul(x, weight) + bias
    return y.squeeze(1) if features.dim() == 2 else y


# By name: registering must not import X-VLA's modules (every lerobot-* command imports this plugin).
register_fold(
    "lerobot.policies.xvla.soft_transformer.DomainAwareLinear",
    DecoderFold(weight=_domain_aware_folded_weight, forward=_domain_aware_forward),
)


BUILTIN_ROLES: dict[str, BaseRoles] = {
    "xvla": BaseRoles(
        RoleMap(
            vlm=("model.vlm",),
            action_head=("model.transformer",),
            decoder="model.transformer.action_decoder",
            name="xvla",
            # Florence's text encoder reads the image tokens and the instruction's as one sequence per sample. At
            # X-VLA-0.9B's sizes the first adapted layer is a window attention of the vision tower, which sees one
            # row per image window, not per sample (the router cannot read it). The query projection runs first of
            # the layer's three, so routed skill adapters on the VLM come after the router's decision.
            routing_probe="model.vlm.language_model.encoder.layers.0.self_attn.q_proj",
            # With a VLM narrower than the action head nothing before the head is adapted, and the first adapted
            # layer (block 0's qkv) reads the noisy action tokens at every denoising step: route on the VLM's
            # output instead, which is frozen then and the same tensor at every step of a chunk.
            head_routing_probe="model.transformer.vlm_proj",
        ),
        _xvla_hidden,
    ),
    "smolvla": BaseRoles(
        RoleMap(
            vlm=("model.vlm_with_expert.vlm",),
            action_head=(
                "model.vlm_with_expert.lm_expert",
                "model.state_proj",
                "model.action_in_proj",
                "model.action_time_mlp_in",
                "model.action_time_mlp_out",
            ),
            decoder="model.action_out_proj",
            exclude=("*.lm_head",),
            name="smolvla",
            # The first adapted layer is the vision connector (images only); layer 0's query reads every prefix
            # token: images, the instruction and the state.
            routing_probe="model.vlm_with_expert.vlm.model.text_model.layers.0.self_attn.q_proj",
        ),
        _smolvla_hidden,
    ),
    "pi0": BaseRoles(
        RoleMap(
            vlm=("model.paligemma_with_expert.paligemma",),
            action_head=(
                "model.paligemma_with_expert.gemma_expert",
                "model.state_proj",
                "model.action_in_proj",
                "model.action_time_mlp_in",
                "model.action_time_mlp_out",
            ),
            decoder="model.action_out_proj",
            exclude=("*.lm_head",),
            name="pi0",
        ),
        _pi_hidden,
    ),
    "pi05": BaseRoles(
        RoleMap(
            vlm=("model.paligemma_with_expert.paligemma",),
            action_head=(
                "model.paligemma_with_expert.gemma_expert",
                "model.action_in_proj",
                "model.time_mlp_in",
                "model.time_mlp_out",
            ),
            decoder="model.action_out_proj",
            exclude=("*.lm_head",),
            name="pi05",
        ),
        _pi_hidden,
        # pi0.5's expert reads noisy actions and the flow time only, so every skill's inputs look alike there and
        # bases from the inputs protect old skills better than bases from G_k (benchmarks/results/base_protection.json)
        basis_source=BasisSource.ACTIVATION,
    ),
}

ROLE_MAP_HELP = (
    "write a role map for it: OrthoSkillConfig.role_map = {'vlm': [<module prefixes or globs>], "
    "'action_head': [...], 'decoder': '<module path of the final velocity decoder>', 'exclude': [...]} "
    '(on the command line: --policy.role_map=\'{"vlm": ["model.vlm"], "action_head": ["model.head"], '
    '"decoder": "model.head.out"}\') and set --policy.min_adapted_dim to the base\'s hidden size; '
    "print the module names with `for n, m in policy.named_modules(): print(n, type(m).__name__)`"
)


def role_map_from_dict(spec: Mapping[str, object], name: str = "custom") -> RoleMap:
    """Build a :class:`RoleMap` from ``{"vlm": [...], "action_head": [...], "decoder": "...", "exclude": [...]}``."""
    unknown = set(spec) - {"vlm", "action_head", "decoder", "exclude"}
    if unknown:
        raise ValueError(f"unknown role map keys {sorted(unknown)}; {ROLE_MAP_HELP}")

    def patterns(key: str) -> tuple[str, ...]:
        value = spec.get(key, ())
        if isinstance(value, str):
            return (value,)
        if not isinstance(value, Sequence) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"role map {key!r} must be a list of module patterns, got {value!r}")
        return tuple(value)

    decoder = spec.get("decoder")
    if isinstance(decoder, Sequence) and not isinstance(decoder, str) and len(decoder) == 1:
        decoder = decoder[0]
    if not isinstance(decoder, str) or not decoder:
        raise ValueError(f"role map needs 'decoder': the module path of the velocity decoder; {ROLE_MAP_HELP}")
    return RoleMap(
        vlm=patterns("vlm"),
        action_head=patterns("action_head"),
        decoder=decoder,
        exclude=patterns("exclude"),
        name=name,
    )


def resolve_roles(
    policy_type: str,
    policy: nn.Module,
    custom: Mapping[str, object] | None = None,
    min_dim: int | None = None,
) -> tuple[RoleMap, dict[Role, int]]:
    """The role map and per-role eligibility sizes for ``policy`` (a LeRobot policy of ``policy_type``)."""
    if custom:
        role_map = role_map_from_dict(custom, name=f"custom:{policy_type}")
        if min_dim is None and policy_type not in BUILTIN_ROLES:
            hidden = getattr(getattr(policy, "config", None), "hidden_size", None)
            if hidden is None:
                raise ValueError(f"custom role map for {policy_type!r}: set min_adapted_dim (its hidden size)")
            return role_map, _same(hidden)
    elif policy_type in BUILTIN_ROLES:
        role_map = BUILTIN_ROLES[policy_type].role_map
    else:
        raise ValueError(
            f"no built-in role map for base policy type {policy_type!r} (built in: {sorted(BUILTIN_ROLES)}); "
            + ROLE_MAP_HELP
        )
    if min_dim is not None:
        return role_map, _same(min_dim)
    return role_map, BUILTIN_ROLES[policy_type].hidden_sizes(policy)
