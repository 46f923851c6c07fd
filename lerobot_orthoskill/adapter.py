"""The OrthoSkill skill lifecycle on any torch model (Algorithm 1), without LeRobot.

:class:`OrthoSkillAdapter` owns the bookkeeping of one model: the adapted layers and their subspaces,
the MoE decoder it installs in place of the base decoder, and the record of learned skills. A skill is
learned in three moves, each usable on its own so a trainer (LeRobot's, accelerate's, a test's loop)
stays in charge of the data and the optimizer:

1. :meth:`begin_skill` — from the pre-skill gradients ``G′`` (see :meth:`pre_skill_targets`), set each
   LoRA ``A`` to the top-r directions of ``(I − MMᵀ)G′``, freeze it, add the skill's zero expert and
   leave only ``B`` and that expert trainable (:meth:`trainable_parameters`);
2. the caller trains;
3. :meth:`merge_adapters`, then :meth:`end_skill` with the post-skill gradients ``G_k`` (see
   :meth:`post_skill_targets`): grow every layer's basis by its role's energy threshold and bind the
   expert's routing basis. The model is then a plain model again, plus the expert bank.

:meth:`learn_skill_gradients` runs the two gradient passes for you given a loss function and data.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import Tensor, nn
from torch.profiler import record_function

from .bank import RoutedLoraLinear
from .decoder import FeatureAwareMoEDecoder, RoutingDecision, linear_dims
from .gradients import accumulate_gradients
from .lora import OrthogonalLoraLinear, orthogonal_lora_init
from .options import BasisSource, LoraInitSvd, RoutingFeatures, RoutingRule, choice
from .roles import BudgetConfig, LayerSpec, Role, RoleMap, discover_layers, layers_by_role
from .routing import FeatureMoments
from .subspace import (
    SkillSubspace,
    all_finite,
    energy_share,
    input_space_gradient,
    squared_norm,
    subspace_occupancy_ratio,
)
from .surgery import get_submodule, replace_submodule

logger = logging.getLogger(__name__)

#: Key of the decoder expert in the post-skill gradient dict.
DECODER_EXPERT_KEY = "__decoder_expert__"
#: Keys of the affine routing rule's statistics (mean, principal directions of the expert's decoder inputs), which
#: the post-skill pass measures alongside the gradients and returns in the same dict.
ROUTING_MEAN_KEY = "__routing_mean__"
ROUTING_AFFINE_BASIS_KEY = "__routing_affine_basis__"
#: Activation bases sum a ``d_in × d_in`` Gram matrix per layer in the post-skill pass; wider layers keep the gradient
#: basis (pi0.5's 16,384-wide VLM down-projections would take 1 GiB each in float32, 18 GiB together).
ACTIVATION_MAX_INPUT_DIM = 8192


def _input_width(model: nn.Module, name: str, layers: Sequence[LayerSpec]) -> int:
    """Input width of the routing probe: an adapted layer's, or any module's ``in_features``."""
    for layer in layers:
        if layer.name == name:
            return layer.in_features
    try:
        module = get_submodule(model, name)
    except (AttributeError, KeyError, ValueError) as err:
        raise ValueError(f"routing probe {name!r} is not a module of the model ({err})") from err
    try:
        return linear_dims(module)[0]
    except TypeError as err:
        raise ValueError(
            f"routing probe {name!r} ({type(module).__name__}) has no input width: name a linear layer"
        ) from err


class _ProbeRead(Exception):
    """Stops :meth:`OrthoSkillAdapter.read_routing_context`'s pass once the probe's features are read."""


@dataclass
class SkillRecord:
    """What learning one skill did to the model."""

    name: str
    index: int | None  # the skill's decoder expert; None with a frozen decoder
    added_dims: dict[str, int]
    added_dims_by_role: dict[str, int]
    sor_by_role: dict[str, float]
    saturated_layers: list[str] = field(default_factory=list)
    routing_rank: int = 0
    metadata: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class Consolidation:
    """The result of consolidating a skill: grown bases, routing basis, record (see
    :meth:`OrthoSkillAdapter.consolidate`)."""

    subspaces: dict[str, SkillSubspace]
    routing_basis: Tensor | None  # None when the adapter adds no decoder experts
    record: SkillRecord
    # the affine rule's statistics of the expert's decoder inputs: mean (d,), principal directions (d, n)
    routing_mean: Tensor | None = None
    routing_affine_basis: Tensor | None = None


@dataclass
class OpenStage:
    """A skill saved before it was closed: its expert, its training steps so far, and its consolidation as of the
    save (what closing it gives)."""

    skill: str
    expert_index: int | None
    steps: int
    consolidation: Consolidation


@dataclass
class AdapterSnapshot:
    """An adapter's complete saved state, verified as a whole before any of it touches a model (read with
    :meth:`lerobot_orthoskill.state.AdapterState.decode`; applied with :meth:`OrthoSkillAdapter.prepare_for` and
    :meth:`OrthoSkillAdapter.restore`)."""

    num_experts: int
    subspaces: dict[str, SkillSubspace]  # the bases before the open stage, if any
    skills: list[SkillRecord]
    stage: OpenStage | None

    @property
    def skill_names(self) -> list[str]:
        return [record.name for record in self.skills] + ([self.stage.skill] if self.stage else [])


class OrthoSkillAdapter:
    """Orthogonal adapters + MoE decoder bookkeeping for one model (see module docstring)."""

    def __init__(
        self,
        model: nn.Module,
        layers: Sequence[LayerSpec],
        decoder_name: str,
        *,
        rank: int = 64,
        lora_alpha: float | None = None,
        n_basis: int | None = None,
        decoder_experts: bool = True,
        lora_init_svd: str = LoraInitSvd.AUTO,
        routing_rule: str = RoutingRule.AFFINE,
        routing_rank: int | None = None,
        routing_features: str = RoutingFeatures.PROBE,
        routing_probe: str | None = None,
        basis_source: str = BasisSource.GRADIENT,
        routed_roles: Sequence[Role | str] = (),
        routed_rank: int | None = None,
    ) -> None:
        """``decoder_experts=False``: the paper's Frozen-decoder ablation (e.g. KeepLoRA), the decoder wrapped with an
        empty bank so its output is exactly the base's. ``routing_rule``: the router's rule at inference (the
        post-skill pass measures what every rule needs, ``routing_rank`` principal directions per skill for the
        affine one). ``routing_features``: what the affine rule reads, the decoder's input or the input of the
        ``routing_probe`` layer (default: the first adapted layer), which frozen modules compute, so no later skill
        moves an old skill's routing features (docs/design.md, "What the router reads"). ``routed_roles``: the roles
        whose layers get routed skill adapters (:class:`~lerobot_orthoskill.bank.RoutedLoraLinear`: one adapter of
        ``routed_rank`` per skill, picked by the same router as the decoder expert, never merged) instead of the
        orthogonal adapters merged into shared weights."""
        if rank <= 0:
            raise ValueError(f"LoRA rank must be positive, got {rank}")
        too_small = [layer.name for layer in layers if layer.in_features < rank]
        if too_small:
            raise ValueError(f"LoRA rank {rank} exceeds the input size of {too_small[:3]}; use a smaller rank")
        self.model = model
        routed = {Role(role) for role in routed_roles}
        self.layers = [layer for layer in layers if layer.role not in routed]
        self.routed_layers = [layer for layer in layers if layer.role in routed]
        self.routed_rank = rank if routed_rank is None else int(routed_rank)
        if self.routed_layers and not decoder_experts:
            raise ValueError(
                "routed skill adapters follow the decoder experts' routing: they need the MoE decoder "
                "(decoder_experts=True), or no routed roles"
            )
        if self.routed_layers and RoutingFeatures(routing_features) is not RoutingFeatures.PROBE:
            raise ValueError(
                "routed skill adapters run before the decoder, so the router must decide from the probe's features: "
                "use routing_features='probe', or no routed roles"
            )
        too_small = [layer.name for layer in self.routed_layers if layer.in_features < self.routed_rank]
        if too_small:
            raise ValueError(
                f"skill adapter rank {self.routed_rank} exceeds the input size of {too_small[:3]}; use a smaller rank"
            )
        self.decoder_name = decoder_name
        self.rank = rank
        self.lora_alpha = lora_alpha
        self.decoder_experts = decoder_experts
        self.lora_init_svd = choice(LoraInitSvd, lora_init_svd, "lora_init_svd")
        # "activation" grows each basis from the layer's inputs instead of G_k (see :func:`input_energy`)
        self.basis_source = choice(BasisSource, basis_source, "basis_source")
        self.routing_features = choice(RoutingFeatures, routing_features, "routing_features")
        self.routing_probe: str | None = None
        routing_dim = None
        if self.routing_features is RoutingFeatures.PROBE:
            self.routing_probe = routing_probe or layers[0].name
            routing_dim = _input_width(model, self.routing_probe, layers)
        elif routing_probe is not None:
            raise ValueError("routing_probe is read with routing_features='probe' only")
        decoder = get_submodule(model, decoder_name)
        if not isinstance(decoder, FeatureAwareMoEDecoder):
            decoder = FeatureAwareMoEDecoder(
                decoder,
                n_basis=n_basis,
                rule=routing_rule,
                routing_rank=routing_rank,
                routing_features=self.routing_features,
                routing_dim=routing_dim,
            )
            replace_submodule(model, decoder_name, decoder)
        self.decoder: FeatureAwareMoEDecoder = decoder
        for layer in self.routed_layers:
            module = get_submodule(model, layer.name)
            if not isinstance(module, RoutedLoraLinear):
                module = RoutedLoraLinear(module, self.routed_rank, lora_alpha)
                replace_submodule(model, layer.name, module)
            module.set_route(self._route_skill_adapters, self.decoder)
        self._probe_listeners: list[Callable[[Tensor], None]] = []
        self._probe_handle = None
        self._stop_at_probe = False
        self._attach_probe()
        self.subspaces = {layer.name: SkillSubspace(layer.in_features) for layer in self.layers}
        self.skills: list[SkillRecord] = []
        self.current_skill: str | None = None

    @classmethod
    def from_role_map(
        cls,
        model: nn.Module,
        role_map: RoleMap,
        min_dim: int,
        budget: BudgetConfig | None = None,
        **kwargs: Any,
    ) -> OrthoSkillAdapter:
        layers = discover_layers(model, role_map, min_dim=min_dim, budget=budget)
        if not layers:
            raise ValueError(
                f"role map {role_map.name!r} selects no linear layer with in/out ≥ {min_dim}: lower the hidden-size "
                "threshold (min_dim) or fix the role patterns"
            )
        probe = RoutingFeatures(kwargs.get("routing_features", RoutingFeatures.PROBE)) is RoutingFeatures.PROBE
        if probe and kwargs.get("routing_probe") is None:
            if role_map.head_routing_probe is not None and layers[0].role is Role.ACTION_HEAD:
                kwargs["routing_probe"] = role_map.head_routing_probe
            elif role_map.routing_probe is not None:
                kwargs["routing_probe"] = role_map.routing_probe
        return cls(model, layers, role_map.decoder, **kwargs)

    # ------------------------------------------------------------------ lifecycle
    @property
    def in_skill(self) -> bool:
        return self.current_skill is not None

    def pre_skill_targets(self) -> dict[str, nn.Parameter]:
        """The weights whose gradients ``G′`` :meth:`begin_skill` needs."""
        self._require_plain_layers("the pre-skill gradient pass")
        return {layer.name: get_submodule(self.model, layer.name).weight for layer in self.layers + self.routed_layers}

    @record_function("orthoskill.lora_init_svd")
    def lora_inits(self, gradients: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Eq. 3 for every layer: ``A`` (d_in × r, float32) from ``G′`` and the layer's basis.

        Split from :meth:`begin_skill` so a distributed trainer can run the SVDs once (rank 0) and
        broadcast the result.
        """
        missing = [layer.name for layer in self.layers + self.routed_layers if layer.name not in gradients]
        if missing:
            raise ValueError(f"pre-skill gradients are missing for {len(missing)} layers, e.g. {missing[:3]}")
        inits = {}
        for layer in self.layers + self.routed_layers:
            gradient = gradients[layer.name]
            if not all_finite(gradient):
                raise ValueError(
                    f"pre-skill gradient of {layer.name} has NaN/inf entries: the loss diverged on this skill's "
                    "data; check the dataset (non-finite actions/states) and the base's normalization stats"
                )
            if layer.name in self.subspaces:
                basis, rank = self.subspaces[layer.name].basis.to(gradient.device), self.rank
            else:  # a routed skill adapter shares nothing with older skills: the gradient's own top directions
                basis, rank = gradient.new_zeros(layer.in_features, 0, dtype=torch.float32), self.routed_rank
            inits[layer.name] = orthogonal_lora_init(input_space_gradient(gradient), basis, rank, self.lora_init_svd)
        return inits

    @torch.no_grad()
    def gradient_headroom(
        self, gradients: Mapping[str, Tensor], lora_inits: Mapping[str, Tensor]
    ) -> dict[str, dict[str, float]]:
        """Where a new skill's pre-skill gradient ``G′`` lies, per role (the mean over its layers):
        ``in_old_subspaces``, the share of its energy inside the old skills' bases ``M`` (the part the projection
        takes away), and ``in_lora``, the share inside the frozen ``A`` (the part ``B`` can follow). A skill whose
        gradient lies mostly in ``M`` (a skill on the same inputs as an old one, told apart by little) has little
        room to learn in: this is the plasticity the method trades for keeping old skills."""
        by_role: dict[str, dict[str, float]] = {}
        for role, specs in layers_by_role(self.layers).items():
            shares = []
            for spec in specs:
                gradient = input_space_gradient(gradients[spec.name])
                total = squared_norm(gradient)  # summed once for both shares
                if total > 0:  # layers the loss never reaches say nothing
                    shares.append(
                        (
                            energy_share(gradient, self.subspaces[spec.name].basis, total=total),
                            energy_share(gradient, lora_inits[spec.name], total=total),
                        )
                    )
            if shares:
                by_role[role.value] = {
                    "in_old_subspaces": sum(old for old, _ in shares) / len(shares),
                    "in_lora": sum(lora for _, lora in shares) / len(shares),
                }
        return by_role

    def begin_skill(
        self,
        name: str,
        gradients: Mapping[str, Tensor] | None = None,
        *,
        lora_inits: Mapping[str, Tensor] | None = None,
    ) -> None:
        """Insert orthogonal LoRA adapters from ``G′`` (or precomputed :meth:`lora_inits`) and a fresh
        decoder expert for skill ``name``."""
        if self.in_skill:
            raise RuntimeError(f"skill {self.current_skill!r} is still being learned: call end_skill first")
        if any(s.name == name for s in self.skills):
            raise ValueError(f"skill {name!r} was already learned; give the new skill another name")
        self._require_plain_layers("begin_skill")
        if (gradients is None) == (lora_inits is None):
            raise ValueError("pass exactly one of `gradients` (G′) or `lora_inits`")
        inits = self.lora_inits(gradients) if lora_inits is None else lora_inits
        self.install_adapters(inits)
        index = self.decoder.add_expert() if self.decoder_experts else None
        for layer in self.routed_layers:
            down = inits[layer.name]
            if tuple(down.shape) != (layer.in_features, self.routed_rank):
                raise ValueError(
                    f"A of {layer.name} must be ({layer.in_features}, {self.routed_rank}), got {tuple(down.shape)}"
                )
            slot = get_submodule(self.model, layer.name).add_slot(down)
            if slot != index:
                raise RuntimeError(f"{layer.name} has adapter slot {slot} for expert {index}: the bank is out of step")
        self.reopen_skill(name, index)

    def install_adapters(self, lora_inits: Mapping[str, Tensor]) -> None:
        """Wrap every adapted layer in an :class:`OrthogonalLoraLinear` with the given ``A`` (frozen)."""
        self.model.requires_grad_(False)
        for layer in self.layers:
            base = get_submodule(self.model, layer.name)
            down = lora_inits[layer.name]
            if tuple(down.shape) != (layer.in_features, self.rank):
                raise ValueError(
                    f"A of {layer.name} must be ({layer.in_features}, {self.rank}), got {tuple(down.shape)}"
                )
            replace_submodule(self.model, layer.name, OrthogonalLoraLinear(base, down, self.lora_alpha))
        self._attach_probe()

    # ------------------------------------------------------------------ checkpoints
    def prepare_for(self, snapshot: AdapterSnapshot) -> None:
        """Give the model the modules a checkpoint's weights fill: its expert bank and, while a stage is open, the
        LoRA modules (their ``A`` and ``B`` come with the weights). Needs a freshly wrapped model."""
        if self.decoder.num_experts or self.skills or self.in_skill:
            raise RuntimeError("prepare_for needs a freshly wrapped model")
        for _ in range(snapshot.num_experts):
            self.decoder.add_expert()
            for layer in self.routed_layers:
                get_submodule(self.model, layer.name).add_slot()
        if snapshot.stage is not None:
            self.install_adapters({spec.name: torch.zeros(spec.in_features, self.rank) for spec in self.layers})

    def restore(self, snapshot: AdapterSnapshot, *, keep_stage_open: bool) -> SkillRecord | None:
        """Continue from ``snapshot`` once its weights are loaded (after :meth:`prepare_for`).

        With an open stage and ``keep_stage_open`` the skill continues exactly where it was (same ``A``, the
        pre-stage bases); otherwise the stage is closed with its saved consolidation (LoRA merged, bases grown,
        routing basis and statistics bound) and its record is returned.
        """
        self.subspaces = dict(snapshot.subspaces)
        self.skills = list(snapshot.skills)
        stage = snapshot.stage
        if stage is None:
            return None
        self.reopen_skill(stage.skill, stage.expert_index)
        if keep_stage_open:
            return None
        self.merge_adapters()
        return self.apply_consolidation(stage.consolidation)

    def reopen_skill(self, name: str, expert_index: int | None) -> None:
        """Mark skill ``name`` as being learned with decoder expert ``expert_index`` (trainable; None: no expert)."""
        self.decoder.active_expert = expert_index
        for expert in self.decoder.experts:
            expert.requires_grad_(False)
        if expert_index is not None:
            self.decoder.experts[expert_index].requires_grad_(True)
        for layer in self.routed_layers:
            get_submodule(self.model, layer.name).train_slot(expert_index)
        self.current_skill = name

    def trainable_parameters(self) -> dict[str, nn.Parameter]:
        """``B`` of every adapter and the current expert: everything the optimizer should see."""
        if not self.in_skill:
            return {}
        params = {}
        for layer in self.layers:
            module = get_submodule(self.model, layer.name)
            if isinstance(module, OrthogonalLoraLinear):
                params[f"{layer.name}.lora_B.weight"] = module.up_projection
        index = self.decoder.active_expert
        if index is not None:
            for layer in self.routed_layers:
                params[f"{layer.name}.lora_B.{index}"] = get_submodule(self.model, layer.name).lora_B[index]
            params[f"{self.decoder_name}.experts.{index}"] = self.decoder.experts[index]
        return params

    def merge_adapters(self) -> None:
        """Fold every ``ΔW = AB`` into its base weight and remove the adapters (idempotent)."""
        for layer in self.layers:
            module = get_submodule(self.model, layer.name)
            if isinstance(module, OrthogonalLoraLinear):
                replace_submodule(self.model, layer.name, module.merge_into_base())
        self._attach_probe()

    def post_skill_targets(self) -> dict[str, nn.Parameter]:
        """The adapted weights and the current expert, whose gradients ``G_k`` :meth:`end_skill` needs.

        Merging first is not required: for an unmerged adapter the target is the frozen base weight
        ``W₀`` inside it, and since the layer computes ``x (W₀ + ΔW)ᵀ``, ``∂L/∂W₀ = ∂L/∂(W₀ + ΔW)`` —
        exactly the gradient at the merged weight. This lets a checkpoint be consolidated mid-stage
        without touching the modules that are still training.
        """
        if not self.in_skill:
            raise RuntimeError("no skill is being learned: call begin_skill first")
        targets = {}
        for layer in self.layers:
            module = get_submodule(self.model, layer.name)
            targets[layer.name] = (
                module.get_base_layer().weight if isinstance(module, OrthogonalLoraLinear) else module.weight
            )
        if self.decoder.active_expert is not None:
            targets[DECODER_EXPERT_KEY] = self.decoder.experts[self.decoder.active_expert]
        return targets

    @record_function("orthoskill.subspace_growth_svd")
    def consolidate(self, gradients: Mapping[str, Tensor], metadata: Mapping[str, Any] | None = None) -> Consolidation:
        """Compute what :meth:`end_skill` would do from ``G_k``, without changing the adapter.

        Returns the grown subspaces (copies), the expert's routing basis and the skill record.
        """
        if not self.in_skill:
            raise RuntimeError("no skill is being learned: call begin_skill first")
        index = self.decoder.active_expert
        needed = [*self.subspaces, *([DECODER_EXPERT_KEY] if index is not None else [])]
        missing = [k for k in needed if k not in gradients]
        if missing:
            raise ValueError(f"post-skill gradients are missing for {missing[:3]}")
        added, saturated, grown = {}, [], {}
        for layer in self.layers:
            subspace = self.subspaces[layer.name].copy()
            report = subspace.grow(input_space_gradient(gradients[layer.name]), layer.threshold)
            grown[layer.name] = subspace
            added[layer.name] = report.added
            if report.saturated:
                saturated.append(layer.name)
        routing = None if index is None else self.decoder.routing_basis_for(gradients[DECODER_EXPERT_KEY])
        stats = ROUTING_MEAN_KEY in gradients and ROUTING_AFFINE_BASIS_KEY in gradients and index is not None
        by_role = {role.value: sum(added[s.name] for s in specs) for role, specs in layers_by_role(self.layers).items()}
        sor = {
            role.value: subspace_occupancy_ratio([grown[s.name] for s in specs])
            for role, specs in layers_by_role(self.layers).items()
        }
        record = SkillRecord(
            name=self.current_skill,  # type: ignore[arg-type]
            index=index,  # type: ignore[arg-type]
            added_dims=added,
            added_dims_by_role=by_role,
            sor_by_role=sor,
            saturated_layers=saturated,
            routing_rank=0 if routing is None else int((routing.norm(dim=0) > 0).sum()),
            metadata=dict(metadata or {}),
        )
        return Consolidation(
            subspaces=grown,
            routing_basis=routing,
            record=record,
            routing_mean=gradients[ROUTING_MEAN_KEY] if stats else None,
            routing_affine_basis=gradients[ROUTING_AFFINE_BASIS_KEY] if stats else None,
        )

    def apply_consolidation(self, consolidation: Consolidation) -> SkillRecord:
        """Close the current skill with a :meth:`consolidate` result (adapters must be merged)."""
        if not self.in_skill:
            raise RuntimeError("no skill is being learned: call begin_skill first")
        self._require_plain_layers("end_skill (call merge_adapters first)")
        record = consolidation.record
        if record.name != self.current_skill or record.index != self.decoder.active_expert:
            raise ValueError(
                f"consolidation is for skill {record.name!r} (expert {record.index}), but the current skill is "
                f"{self.current_skill!r} (expert {self.decoder.active_expert})"
            )
        for name, subspace in consolidation.subspaces.items():
            self.subspaces[name] = subspace
        if record.index is not None:
            self.decoder.set_routing_basis(record.index, consolidation.routing_basis)
            if consolidation.routing_mean is not None:
                self.decoder.set_routing_stats(
                    record.index, consolidation.routing_mean, consolidation.routing_affine_basis
                )
            self.decoder.experts[record.index].requires_grad_(False)
        for layer in self.routed_layers:
            get_submodule(self.model, layer.name).train_slot(None)
        self.decoder.active_expert = None
        self.skills.append(record)
        self.current_skill = None
        return record

    def end_skill(self, gradients: Mapping[str, Tensor], metadata: Mapping[str, Any] | None = None) -> SkillRecord:
        """Grow the subspaces from ``G_k`` (Eq. 1–2) and bind the expert's routing basis."""
        if not self.in_skill:
            raise RuntimeError("no skill is being learned: call begin_skill first")
        self._require_plain_layers("end_skill (call merge_adapters first)")
        return self.apply_consolidation(self.consolidate(gradients, metadata))

    def learn_skill_gradients(
        self,
        phase: str,
        batches: Iterable,
        loss_fn: Callable[[Any], Tensor],
        **kwargs: Any,
    ) -> dict[str, Tensor]:
        """Run the ``"pre"`` (G′) or ``"post"`` (G_k) gradient pass with :func:`accumulate_gradients`.

        The ``"pre"`` pass runs with every decoder expert bypassed (:meth:`FeatureAwareMoEDecoder.base_only`): the
        new skill's expert starts at zero, so its training starts from the base decoder's output, and ``G′`` is
        taken there.

        The ``"post"`` pass of a skill with a decoder expert also measures the expert's routing statistics (the
        mean and principal directions of the decoder's input features over the same batches, for the affine
        rule) and returns them under :data:`ROUTING_MEAN_KEY` / :data:`ROUTING_AFFINE_BASIS_KEY`."""
        targets = {"pre": self.pre_skill_targets, "post": self.post_skill_targets}
        if phase not in targets:
            raise ValueError(f"phase must be 'pre' or 'post', got {phase!r}")
        params = targets[phase]()
        if phase == "pre":
            # G′ is the gradient where the skill's training starts: its expert is born zero, so the decoder is the
            # base's alone there; routing the new skill's frames to an old skill's expert (what the router would
            # do now) would take G′ at another function than the one trained
            with self.decoder.base_only():
                return accumulate_gradients(self.model, params, batches, loss_fn, desc="pre-skill gradients", **kwargs)
        if self.decoder.active_expert is None:
            with self._input_energy() as energies:
                gradients = accumulate_gradients(
                    self.model, params, batches, loss_fn, desc=f"{phase}-skill gradients", **kwargs
                )
            return {**gradients, **energies}
        moments = FeatureMoments(self.decoder.routing_dim, device=self.decoder.routing_means.device)
        if self.routing_probe is None:
            handle = self.decoder.register_forward_hook(lambda module, args, output: moments.add(args[0]))
            release = handle.remove
        else:
            self._probe_listeners.append(moments.add)
            release = lambda: self._probe_listeners.remove(moments.add)  # noqa: E731
        try:
            with self._input_energy() as energies:
                gradients = accumulate_gradients(
                    self.model, params, batches, loss_fn, desc=f"{phase}-skill gradients", **kwargs
                )
        finally:
            release()
        gradients.update(energies)
        mean, basis = moments.affine_subspace(self.decoder.routing_rank)
        return {**gradients, ROUTING_MEAN_KEY: mean, ROUTING_AFFINE_BASIS_KEY: basis}

    @contextlib.contextmanager
    def _input_energy(self):
        """With ``basis_source="activation"``: while the block runs, sum every adapted layer's ``XᵀX``; on exit the
        yielded dict maps each layer to ``diag(σ) Uᵀ`` (torch layout, ``d_in`` wide), the matrix whose left singular
        vectors and values in the paper's layout are those of ``X``. Growing a basis from it (Eq. 2 on the inputs'
        energy) covers every direction the skill's inputs take, not only those the loss used (GPM). Layers with more
        than :data:`ACTIVATION_MAX_INPUT_DIM` inputs keep ``G_k``. Empty with the default ``"gradient"``, which grows
        from ``G_k``."""
        energies: dict[str, Tensor] = {}
        if self.basis_source is not BasisSource.ACTIVATION:
            yield energies
            return
        grams: dict[str, Tensor] = {}

        def hook(name: str):
            def add(module: nn.Module, args: tuple) -> None:
                x = args[0].detach().reshape(-1, args[0].shape[-1]).to(torch.float32)
                if name in grams:
                    grams[name].addmm_(x.T, x)
                else:
                    grams[name] = x.T @ x

            return add

        measured = [layer for layer in self.layers if layer.in_features <= ACTIVATION_MAX_INPUT_DIM]
        wide = [layer.name for layer in self.layers if layer.in_features > ACTIVATION_MAX_INPUT_DIM]
        if wide:
            logger.info(
                "activation bases: %d layer(s) wider than %d inputs keep gradient bases (a d_in x d_in Gram each "
                "would not fit): %s",
                len(wide),
                ACTIVATION_MAX_INPUT_DIM,
                wide[:3],
            )
        handles = [
            get_submodule(self.model, layer.name).register_forward_pre_hook(hook(layer.name)) for layer in measured
        ]
        try:
            yield energies
        finally:
            for handle in handles:
                handle.remove()
        for name, gram in grams.items():
            values, vectors = torch.linalg.eigh((gram + gram.T) / 2)
            energies[name] = (vectors * values.clamp_min(0).sqrt()).T.contiguous()

    # ------------------------------------------------------------------ reporting
    def occupancy_by_role(self) -> dict[Role, float]:
        """SOR per role over the adapted layers."""
        return {
            role: subspace_occupancy_ratio([self.subspaces[s.name] for s in specs])
            for role, specs in layers_by_role(self.layers).items()
        }

    # ------------------------------------------------------------------ internals
    def read_routing_context(self, forward: Callable[[], Any]) -> None:
        """Run ``forward`` (a pass of the model) only as far as the routing probe, every routed adapter and expert
        bypassed and no RNG consumed, so that the router has the probe's features before the real pass. Needed where
        routed adapters run before the probe in a pass: SmolVLA's and pi0's training forward embed the action tokens
        (ActionHead layers) before the VLM's first layer (at inference the VLM's prefix pass comes first)."""
        self.forget_routing_context()
        previous, self._stop_at_probe = self._stop_at_probe, True
        try:
            devices = [torch.cuda.current_device()] if torch.cuda.is_available() else []
            with torch.no_grad(), torch.random.fork_rng(devices=devices), self.decoder.base_only():
                forward()
        except _ProbeRead:
            pass
        finally:
            self._stop_at_probe = previous
        if self.decoder._context is None:
            raise RuntimeError(
                f"the routing probe {self.routing_probe} did not run in the pass: it cannot route this model's "
                "routed skill adapters"
            )

    def forget_routing_context(self) -> None:
        """Drop the probe's features of the last pass. Call it before each inference pass (the plugin does, at every
        ``predict_action_chunk`` / ``select_action``): a routed adapter that runs before the probe then fails with a
        clear error instead of serving the previous chunk's decision."""
        self.decoder.set_routing_context(None)

    def _route_skill_adapters(self, features: Tensor) -> RoutingDecision | None:
        """The decision a routed skill adapter serves: the decoder's (the skill being trained, an oracle id, or the
        router's once-per-chunk choice from the probe's features); None for the base layer alone (no skill yet, or
        the pre-skill pass, where the new skill's adapter is still zero)."""
        decoder = self.decoder
        if decoder._base_only:
            return None
        decided = decoder.standing_decision
        if decided is not None and decided.experts.shape[0] == features.shape[0]:
            return decided  # the chunk's decision, already made (what select_experts returns, without its checks)
        if not decoder.num_experts:
            return None
        if decoder.active_expert is None and decoder._oracle is None and decoder.rule != RoutingRule.AFFINE:
            raise RuntimeError(
                "routed skill adapters run before the decoder, so the router must decide from the probe's features "
                f"(rule 'affine'); the decoder's rule is {decoder.rule!r}"
            )
        return decoder.select_experts(features)

    def _attach_probe(self) -> None:
        """Hook the routing probe's current module (surgery replaces it: LoRA in, merge out) so that its input
        reaches the decoder's router, and the post-skill pass's statistics, at every forward pass."""
        if self.routing_probe is None:
            return
        if self._probe_handle is not None:
            self._probe_handle.remove()
        probe = get_submodule(self.model, self.routing_probe)
        self._probe_handle = probe.register_forward_pre_hook(self._on_probe_input)

    def _on_probe_input(self, module: nn.Module, args: tuple) -> None:
        features = args[0] if args else None
        if not isinstance(features, Tensor):
            raise TypeError(
                f"the routing probe {self.routing_probe} got no tensor as its first input; pick another "
                "layer with routing_probe"
            )
        self.decoder.set_routing_context(features)  # detached there
        for listener in self._probe_listeners:
            listener(self.decoder._context)
        if self._stop_at_probe:
            raise _ProbeRead

    def _require_plain_layers(self, what: str) -> None:
        adapted = [n.name for n in self.layers if isinstance(get_submodule(self.model, n.name), OrthogonalLoraLinear)]
        if adapted:
            raise RuntimeError(f"{what} needs merged layers, but {len(adapted)} still carry LoRA adapters")
