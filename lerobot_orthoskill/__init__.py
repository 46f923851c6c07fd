"""OrthoSkillVLA core: continual skill learning for flow-matching VLAs, in pure torch.

Nothing here imports LeRobot; the LeRobot policy plugin is the ``lerobot_policy_orthoskill`` package.
"""

from .decoder import FeatureAwareMoEDecoder, RoutingDecision, route, routing_basis_from_gradient, routing_energies
from .gradients import accumulate_gradients
from .lora import OrthogonalLoraLinear, orthogonal_lora_init
from .metrics import (
    area_under_curve,
    continual_metrics,
    final_success_rate,
    forward_transfer,
    negative_backward_transfer,
)
from .options import FeatureSource, LoraInitSvd, RoutingFeatures, RoutingRule
from .orthoskill import DECODER_EXPERT_KEY, ROUTING_FEATURES, OrthoSkillAdapter, SkillRecord
from .roles import DEFAULT_THRESHOLDS, BudgetConfig, LayerSpec, Role, RoleMap, discover_layers
from .routing import RULES as ROUTING_RULES
from .routing import FeatureMoments, affine_scores
from .subspace import (
    GrowthReport,
    SkillSubspace,
    SubspaceCapacityWarning,
    energy_rank,
    input_space_gradient,
    project_off,
    subspace_occupancy_ratio,
)

__version__ = "0.1.0"

__all__ = [
    "DECODER_EXPERT_KEY",
    "DEFAULT_THRESHOLDS",
    "ROUTING_FEATURES",
    "ROUTING_RULES",
    "BudgetConfig",
    "FeatureAwareMoEDecoder",
    "FeatureMoments",
    "FeatureSource",
    "GrowthReport",
    "LayerSpec",
    "LoraInitSvd",
    "OrthoSkillAdapter",
    "OrthogonalLoraLinear",
    "Role",
    "RoleMap",
    "RoutingDecision",
    "RoutingFeatures",
    "RoutingRule",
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
