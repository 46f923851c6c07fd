"""Module roles and budgets (paper Sec. 4.1, "module-aware budgets").

A flow-matching VLA has three parts: the VLM, the ActionHead and the final velocity decoder. A
:class:`RoleMap` names them by module path; :func:`discover_layers` turns it into the list of adapted
layers, each with its role and its energy threshold:

* eligible layers are ``nn.Linear`` modules inside a VLM or ActionHead prefix whose input *and*
  output sizes are both ≥ the hidden size (paper App. A: "both ... no smaller than the hidden size");
* the decoder's subtree is never adapted (it gets the MoE experts instead);
* the threshold is ``ε_VLM`` or ``ε_Head`` by role, unless a per-layer override pattern matches.

Patterns. A role entry is either a dotted module prefix (``"model.vlm"`` matches ``model.vlm`` and
everything below it, not ``model.vlm2``) or a glob with ``*``/``?``/``[`` (``fnmatch`` on the full
module name). When a layer falls under both roles, the longer matching pattern wins. Override
patterns are globs on the full layer name; the first that matches wins.
"""

from __future__ import annotations

import enum
import fnmatch
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from torch import nn


class Role(enum.StrEnum):
    VLM = "vlm"
    ACTION_HEAD = "action_head"


DEFAULT_THRESHOLDS: Mapping[Role, float] = {Role.VLM: 0.99, Role.ACTION_HEAD: 0.9999}


@dataclass(frozen=True)
class RoleMap:
    """Where the three parts of a flow-matching policy live, by module path."""

    vlm: tuple[str, ...]
    action_head: tuple[str, ...]
    decoder: str
    name: str = "custom"
    #: Patterns of linear layers never adapted although they sit inside a role (e.g. unused LM heads).
    exclude: tuple[str, ...] = ()
    #: The layer whose input the frozen router reads when none is asked for (None: the first adapted layer). A base
    #: whose first adapted layer sees only the images (SmolVLA's vision connector) names one after the instruction's
    #: tokens join, so that skills sharing a scene are told apart by what they are asked to do.
    routing_probe: str | None = None
    #: The probe when the first adapted layer is an ActionHead layer (no VLM layer wide enough to adapt): a layer
    #: that reads the VLM's output alone. An ActionHead layer runs at every denoising step on tokens that change
    #: with the noise, so its input would make the router decide again at every step; the VLM's output is computed
    #: by frozen modules only and is the same at every step of a chunk (X-VLA's ``model.transformer.vlm_proj``).
    head_routing_probe: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "vlm", tuple(self.vlm))
        object.__setattr__(self, "action_head", tuple(self.action_head))
        object.__setattr__(self, "exclude", tuple(self.exclude))
        if not self.decoder:
            raise ValueError("a role map needs the module path of the velocity decoder (`decoder`)")
        if not self.vlm and not self.action_head:
            raise ValueError("a role map needs at least one VLM or ActionHead module pattern")

    def patterns(self) -> dict[Role, tuple[str, ...]]:
        return {Role.VLM: self.vlm, Role.ACTION_HEAD: self.action_head}


@dataclass(frozen=True)
class LayerSpec:
    """One adapted linear layer."""

    name: str
    role: Role
    in_features: int
    out_features: int
    threshold: float


@dataclass
class BudgetConfig:
    """Energy thresholds by role, with optional per-layer-pattern overrides."""

    thresholds: dict[Role, float] = field(default_factory=lambda: dict(DEFAULT_THRESHOLDS))
    overrides: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.thresholds = {Role(k): float(v) for k, v in self.thresholds.items()}
        for key, value in [*((str(k), v) for k, v in self.thresholds.items()), *self.overrides.items()]:
            if not 0.0 < value <= 1.0:
                raise ValueError(f"energy threshold for {key!r} must be in (0, 1], got {value}")
        missing = set(Role) - set(self.thresholds)
        if missing:
            raise ValueError(f"missing energy thresholds for roles {sorted(missing)}")

    def threshold_for(self, layer_name: str, role: Role) -> float:
        for pattern, value in self.overrides.items():
            if fnmatch.fnmatchcase(layer_name, pattern):
                return float(value)
        return self.thresholds[role]


def _is_glob(pattern: str) -> bool:
    return any(c in pattern for c in "*?[")


def pattern_matches(pattern: str, module_name: str) -> bool:
    if _is_glob(pattern):
        return fnmatch.fnmatchcase(module_name, pattern)
    return module_name == pattern or module_name.startswith(pattern + ".")


def _best_role(name: str, role_map: RoleMap) -> Role | None:
    best: tuple[int, Role] | None = None
    for role, patterns in role_map.patterns().items():
        for pattern in patterns:
            if pattern_matches(pattern, name) and (best is None or len(pattern) > best[0]):
                best = (len(pattern), role)
    return None if best is None else best[1]


def discover_layers(
    model: nn.Module,
    role_map: RoleMap,
    min_dim: int | Mapping[Role, int],
    budget: BudgetConfig | None = None,
) -> list[LayerSpec]:
    """Adapted layers of ``model`` under ``role_map``, in module order.

    ``min_dim`` is the hidden size a layer's in and out sizes must reach, one for all roles or one per
    role (bases whose VLM and action expert have different widths, like SmolVLA and pi0).
    Raises ``ValueError`` naming the pattern when a role pattern or the decoder path matches no module
    (a typo in a role map would otherwise silently adapt nothing).
    """
    budget = budget or BudgetConfig()
    min_dims = (
        {role: int(min_dim) for role in Role}
        if isinstance(min_dim, int)
        else {Role(k): int(v) for k, v in min_dim.items()}
    )
    if set(min_dims) != set(Role) or min(min_dims.values()) <= 0:
        raise ValueError(f"min_dim (the hidden size for eligibility) must be positive for every role, got {min_dim}")
    modules = dict(model.named_modules())
    if role_map.decoder not in modules:
        raise ValueError(
            f"role map {role_map.name!r}: decoder {role_map.decoder!r} is not a module of {type(model).__name__}; "
            f"top-level modules are {[n for n in modules if n and '.' not in n]}"
        )
    for role, patterns in role_map.patterns().items():
        for pattern in patterns:
            if not any(pattern_matches(pattern, n) for n in modules if n):
                raise ValueError(
                    f"role map {role_map.name!r}: {role.value} pattern {pattern!r} matches no module of "
                    f"{type(model).__name__}; check the module names with `model.named_modules()`"
                )
    layers = []
    for name, module in modules.items():
        if not isinstance(module, nn.Linear) or pattern_matches(role_map.decoder, name):
            continue
        if any(pattern_matches(pattern, name) for pattern in role_map.exclude):
            continue
        role = _best_role(name, role_map)
        if role is None or min(module.in_features, module.out_features) < min_dims[role]:
            continue
        layers.append(
            LayerSpec(
                name=name,
                role=role,
                in_features=module.in_features,
                out_features=module.out_features,
                threshold=budget.threshold_for(name, role),
            )
        )
    return layers


def layers_by_role(layers: Sequence[LayerSpec]) -> dict[Role, list[LayerSpec]]:
    grouped: dict[Role, list[LayerSpec]] = {role: [] for role in Role}
    for layer in layers:
        grouped[layer.role].append(layer)
    return grouped
