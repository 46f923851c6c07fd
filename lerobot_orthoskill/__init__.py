"""OrthoSkillVLA core: continual skill learning for flow-matching VLAs, in pure torch.

Nothing here imports LeRobot; the LeRobot policy plugin is the ``lerobot_policy_orthoskill`` package. The names
below load on first use, so ``lerobot_orthoskill.options`` (the enums, dependency-free) imports without torch or peft.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name → the module that defines it
_EXPORTS = {
    "DECODER_EXPERT_KEY": "adapter",
    "OrthoSkillAdapter": "adapter",
    "SkillRecord": "adapter",
    "FeatureAwareMoEDecoder": "decoder",
    "RoutingDecision": "decoder",
    "accumulate_gradients": "gradients",
    "OrthogonalLoraLinear": "lora",
    "RoutedLoraLinear": "bank",
    "orthogonal_lora_init": "lora",
    "area_under_curve": "metrics",
    "continual_metrics": "metrics",
    "final_success_rate": "metrics",
    "forward_transfer": "metrics",
    "negative_backward_transfer": "metrics",
    "BasisSource": "options",
    "Recipe": "options",
    "SkillAdapters": "options",
    "LoraInitSvd": "options",
    "ROUTER_RULES": "options",
    "RoutingFeatures": "options",
    "RoutingRule": "options",
    "DEFAULT_THRESHOLDS": "roles",
    "BudgetConfig": "roles",
    "LayerSpec": "roles",
    "Role": "roles",
    "RoleMap": "roles",
    "discover_layers": "roles",
    "FeatureMoments": "routing",
    "affine_scores": "routing",
    "route": "routing",
    "routing_basis_from_gradient": "routing",
    "routing_energies": "routing",
    "GrowthReport": "subspace",
    "SkillSubspace": "subspace",
    "SubspaceCapacityWarning": "subspace",
    "energy_rank": "subspace",
    "input_space_gradient": "subspace",
    "project_off": "subspace",
    "subspace_occupancy_ratio": "subspace",
}

__all__ = [
    "DECODER_EXPERT_KEY",
    "DEFAULT_THRESHOLDS",
    "ROUTER_RULES",
    "BasisSource",
    "BudgetConfig",
    "FeatureAwareMoEDecoder",
    "FeatureMoments",
    "GrowthReport",
    "LayerSpec",
    "LoraInitSvd",
    "OrthoSkillAdapter",
    "OrthogonalLoraLinear",
    "Recipe",
    "Role",
    "RoleMap",
    "RoutedLoraLinear",
    "RoutingDecision",
    "RoutingFeatures",
    "RoutingRule",
    "SkillAdapters",
    "SkillRecord",
    "SkillSubspace",
    "SubspaceCapacityWarning",
    "accumulate_gradients",
    "affine_scores",
    "area_under_curve",
    "continual_metrics",
    "discover_layers",
    "energy_rank",
    "final_success_rate",
    "forward_transfer",
    "input_space_gradient",
    "negative_backward_transfer",
    "orthogonal_lora_init",
    "project_off",
    "route",
    "routing_basis_from_gradient",
    "routing_energies",
    "subspace_occupancy_ratio",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'lerobot_orthoskill' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


if TYPE_CHECKING:
    from .adapter import DECODER_EXPERT_KEY, OrthoSkillAdapter, SkillRecord
    from .bank import RoutedLoraLinear
    from .decoder import FeatureAwareMoEDecoder, RoutingDecision
    from .gradients import accumulate_gradients
    from .lora import OrthogonalLoraLinear, orthogonal_lora_init
    from .metrics import (
        area_under_curve,
        continual_metrics,
        final_success_rate,
        forward_transfer,
        negative_backward_transfer,
    )
    from .options import ROUTER_RULES, BasisSource, LoraInitSvd, Recipe, RoutingFeatures, RoutingRule, SkillAdapters
    from .roles import DEFAULT_THRESHOLDS, BudgetConfig, LayerSpec, Role, RoleMap, discover_layers
    from .routing import FeatureMoments, affine_scores, route, routing_basis_from_gradient, routing_energies
    from .subspace import (
        GrowthReport,
        SkillSubspace,
        SubspaceCapacityWarning,
        energy_rank,
        input_space_gradient,
        project_off,
        subspace_occupancy_ratio,
    )
