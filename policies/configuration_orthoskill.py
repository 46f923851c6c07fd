"""Configuration of the ``orthoskill`` policy type (``--policy.type=orthoskill``)."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import draccus
from lerobot.configs import PreTrainedConfig
from lerobot.optim import LRSchedulerConfig, OptimizerConfig

from lerobot_orthoskill.options import (
    BasisSource,
    LoraInitSvd,
    Recipe,
    RoutingFeatures,
    RoutingRule,
    SkillAdapters,
    choice,
)
from lerobot_orthoskill.roles import DEFAULT_THRESHOLDS, BudgetConfig, Role

logger = logging.getLogger(__name__)


class NormalizationStats(StrEnum):
    """``--policy.normalization_stats``: whose statistics a later stage normalizes with (bases that use them)."""

    CHECKPOINT = "checkpoint"  # the checkpoint's (the first stage's dataset): every skill sees the same scaling
    DATASET = "dataset"  # this stage's dataset's, as lerobot-train does for any policy: earlier skills are rescaled


class StatsCheck(StrEnum):
    """``--policy.stats_check``: what a stage does when its dataset does not fit the statistics it normalizes with."""

    REFUSE = "refuse"  # stop before training, naming the dimensions (mild mismatches only warn)
    WARN = "warn"  # warn with the same numbers and train anyway
    SKIP = "skip"  # (not "off": draccus reads an unquoted off as YAML false)


class DecoderMode(StrEnum):
    """``--policy.decoder``: one expert and routing basis per skill (the method), or the base decoder untouched."""

    MOE = "moe"
    FROZEN = "frozen"  # no experts: the paper's Frozen-decoder ablation cells (e.g. KeepLoRA)


def _override(base: PreTrainedConfig, overrides: dict[str, Any]) -> PreTrainedConfig:
    encoded = draccus.encode(base, PreTrainedConfig)
    unknown = sorted(set(overrides) - set(encoded))
    if unknown:
        raise ValueError(
            f"--policy.base_overrides names fields the {base.type!r} config does not have: {unknown}; "
            f"its fields are {sorted(encoded)}"
        )
    return draccus.decode(PreTrainedConfig, {**encoded, **overrides})


def _replace_known(preset: Any, changes: dict[str, Any], what: str) -> Any:
    """``preset`` (a base's optimizer or scheduler preset) with the ``changes`` its dataclass has fields for: a
    preset without an lr field could not train at the configured rate, so that one is refused."""
    names = {f.name for f in dataclasses.fields(preset)}
    rate = "lr" if what == "optimizer" else "peak_lr"
    if rate not in names:
        raise ValueError(
            f"the base's {what} preset {type(preset).__name__} has no {rate!r} field, so --policy.optimizer_lr cannot "
            f"apply: train with --use_policy_training_preset=false and --optimizer.type / --scheduler.type"
        )
    return dataclasses.replace(preset, **{k: v for k, v in changes.items() if k in names})


def _valid_skill_name(name: str) -> bool:
    return bool(name) and all(c.isalnum() or c in "_-." for c in name)


@PreTrainedConfig.register_subclass("orthoskill")
@dataclass
class OrthoSkillConfig(PreTrainedConfig):
    """OrthoSkillVLA around a pretrained flow-matching base policy.

    The base is given by ``base_path`` (a LeRobot pretrained folder or hub id); its config is read
    from there and embedded as ``base_config`` (the base's own ``config.json`` content, ``type``
    included) so a saved orthoskill checkpoint is self-contained. ``base`` is that config decoded.
    Feature, normalization and delta-index settings are the base's: the wrapper changes no I/O contract.

    Why a dict and not a nested ``PreTrainedConfig`` field: a choice field of the registry inside a
    member of the same registry makes draccus' argument parser recurse without end, so
    ``--policy.base.type=...`` cannot exist. Override single fields of the base with
    ``--policy.base_overrides='{"num_denoising_steps": 10}'`` (applied on top of ``base_path``'s config),
    or give a whole config with ``--policy.base_config='{"type": "xvla", ...}'``.
    """

    # ---- the base
    base_path: str | None = None
    base_config: dict[str, Any] | None = None
    # Fields of the base's config to change, e.g. --policy.base_overrides='{"num_denoising_steps": 10}'
    base_overrides: dict[str, Any] = field(default_factory=dict)

    # ---- the skill being learned in this run
    skill: str | None = None
    # Learn `skill` again even though the checkpoint already has a skill of that name: the old one is
    # kept (bases stay protected) but renamed "<name>@<expert>" and taken out of routing.
    overwrite_skill: bool = False

    # ---- the recipe: "routed" (the default: each skill's ActionHead adapters routed with its decoder expert, the VLM's
    # orthogonal and merged with activation bases) or "paper" (every adapter orthogonal and merged, gradient bases,
    # ε 0.99 / 0.9999). It sets the defaults of skill_adapters, basis_source and the thresholds; each can be set apart.
    recipe: Recipe = Recipe.ROUTED

    # ---- orthogonal LoRA (paper Table 5: rank 64, scaling 1)
    lora_rank: int = 64
    lora_alpha: float | None = None  # None: alpha = rank (scaling 1)

    # ---- module-aware budgets (Eq. 2 thresholds)
    # None: the paper's 0.99 / 0.9999 for gradient bases; 0.99 / 0.99 for activation bases, whose input energy at
    # 0.9999 fills nearly the whole input space in one skill (docs/usage.md, "Bases")
    eps_vlm: float | None = None
    eps_head: float | None = None
    # glob on the full layer name -> threshold; first match wins (e.g. {"model.transformer.blocks.0.*": 0.999})
    threshold_overrides: dict[str, float] = field(default_factory=dict)
    # Eligible layers have in and out dims >= this; None reads the base's hidden size(s).
    min_adapted_dim: int | None = None
    # Custom role map for bases without a built-in one: {"vlm": [...], "action_head": [...], "decoder": "..."}
    role_map: dict[str, Any] | None = None

    # ---- MoE decoder
    # "moe": one expert + routing basis per skill (the method); "frozen": the base decoder untouched, no
    # experts (the paper's Frozen-decoder ablation cells, e.g. KeepLoRA = eps_vlm = eps_head = 0.999 + frozen)
    decoder: DecoderMode = DecoderMode.MOE
    n_basis: int | None = None  # routing basis size per skill; None: the decoder's output dim
    # Which expert serves a sample at inference, with no skill id: "affine" (the skill whose affine subspace of
    # routing features, mean + principal directions of its own data, is nearest), "paper" (argmax_i ‖x U_i‖² over
    # the experts' gradient bases), or "oracle" (ablation: needs skill ids in the batch)
    routing: RoutingRule = RoutingRule.AFFINE
    # Principal directions per skill of the affine rule, capped at the features' width (benchmarks/results/routing.json)
    routing_rank: int = 16
    # What the affine rule reads: "probe", the input of the first adapted layer (or of routing_probe), which frozen
    # modules compute, so no later skill moves an old skill's routing features (benchmarks/results/routing_drift.json);
    # "decoder", the decoder's input at every denoising step (what the paper rule always reads)
    routing_features: RoutingFeatures = RoutingFeatures.PROBE
    routing_probe: str | None = None  # a module name (policy.base.named_modules()); None: the first adapted layer
    # Routed skill adapters (lerobot_orthoskill.bank): the roles whose layers get one LoRA adapter per skill, picked by
    # the same router as the decoder expert and never merged ("action_head"; "all": a routed LoRA bank), instead of
    # orthogonal adapters merged into the shared weights ("none", the paper). Each needs the MoE decoder and the
    # probe's routing features. None: the recipe's ("action_head" for "routed" where it can be routed: with the MoE
    # decoder, the probe's features and the affine or oracle rule; else "none").
    skill_adapters: SkillAdapters | None = None
    skill_adapter_rank: int = 16  # rank of each skill's routed adapters

    # ---- gradient passes (pre-skill G′, post-skill G_k)
    grad_max_batches: int | None = 64
    grad_data_fraction: float | None = None
    grad_batch_size: int = 8
    grad_seed: int = 0  # which frames the passes read; the training RNG is left untouched
    # Episodes the passes read (None: all). The policy does not see --dataset.episodes, so when training on a
    # subset of a dataset pass the same list here too, or G′/G_k would be taken over other skills' episodes.
    grad_episodes: list[int] | None = None
    # Dataloader workers that read the passes' frames (0: in-process). Reading can dominate the passes on small
    # models; workers pay off with many cores and many batches (on 2 cores their start-up cost more than they saved).
    grad_num_workers: int = 0
    # SVD for LoRA A (top-r of the projected G′): "auto" = seeded randomized SVD where it pays
    # (lerobot_orthoskill.subspace.randomized_applies), exact elsewhere; "exact" everywhere; "randomized" everywhere.
    # The subspace growth keeps a randomized m only when it is proven exact (subspace.energy_rank).
    lora_init_svd: LoraInitSvd = LoraInitSvd.AUTO
    # The post-skill pass reads the same frames as the pre-skill one: keep up to this many MB of them (as read,
    # before the preprocessor) for it, and for every later save. 0 reads them again each time.
    grad_cache_mb: float = 1024.0
    # Warn when a role's subspace occupancy (SOR) passes this after a skill: later skills are running out of room.
    sor_warn_limit: float = 0.9
    # A base that normalizes state/action with dataset statistics (SmolVLA, pi0, pi0.5): a stage started from an
    # orthoskill checkpoint keeps the checkpoint's statistics ("checkpoint"), or takes its own dataset's ("dataset",
    # lerobot-train's behaviour for other policies, which rescales every earlier skill's inputs and actions).
    normalization_stats: NormalizationStats = NormalizationStats.CHECKPOINT
    # Plan the scaling once, at the first stage, for every skill to come (later stages keep it): statistics in
    # LeRobot's layout ({"action": {"mean": [...], "std": [...], ...}}, e.g. a dataset's meta/stats.json or the
    # bundled robot's lerobot_orthoskill_envs.normalization.embodiment_stats_file()), or several datasets' together
    # (local dataset folders or hub ids; this stage's dataset is always included).
    stats_file: str | None = None
    stats_datasets: list[str] | None = None
    # Before a stage trains, its dataset's statistics are compared with the ones it normalizes with (kept from the
    # checkpoint, or planned), per dimension: a dimension the kept statistics hold still (std ~0) that varies here,
    # or values more than stats_refuse_std kept stds outside the kept range, are refused; more than stats_warn_std
    # warns. "warn" trains anyway, "skip" skips the check (docs/usage.md, "Normalization across skills").
    stats_check: StatsCheck = StatsCheck.REFUSE
    stats_refuse_std: float = 10.0
    stats_warn_std: float = 2.0
    # Divergence guard: the stage stops (no checkpoint saved) when the training loss turns NaN/inf, or when the
    # median of its last divergence_window losses passes divergence_factor × the first step's loss (the loss of the
    # weights the stage started from). 0 turns it off.
    divergence_factor: float = 10.0
    divergence_window: int = 20
    # What the post-skill pass grows each layer's basis M from: "gradient" (the paper, G_k) or "activation" (the
    # layer's inputs, GPM-style: every direction the skill's inputs take, so more of the input space is used).
    # None: the recipe's ("routed", where it routes: activation; else the base's built-in choice, gradient, activation
    # on pi0.5), written into the checkpoint's config.
    basis_source: BasisSource | None = None

    # ---- optimizer and scheduler: the base's own presets (their class, parameter groups and betas: X-VLA's VLM at
    # lr × 0.1), at the paper's peak lr and cosine schedule (AdamW, peak 5e-5, 1000 warm-up steps)
    optimizer_lr: float = 5e-5
    optimizer_weight_decay: float | None = None  # None: the base preset's
    optimizer_grad_clip_norm: float | None = None  # None: the base preset's
    scheduler_warmup_steps: int = 1000
    scheduler_decay_steps: int = 40_000
    scheduler_decay_lr: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lora_rank <= 0:
            raise ValueError(f"--policy.lora_rank must be positive, got {self.lora_rank}")
        if self.grad_batch_size <= 0:
            raise ValueError(f"--policy.grad_batch_size must be positive, got {self.grad_batch_size}")
        if self.grad_num_workers < 0:
            raise ValueError(f"--policy.grad_num_workers must be ≥ 0 (0: read in-process), got {self.grad_num_workers}")
        if self.grad_cache_mb < 0:
            raise ValueError(f"--policy.grad_cache_mb must be ≥ 0 (0: no cache), got {self.grad_cache_mb}")
        if self.skill is not None and not _valid_skill_name(self.skill):
            raise ValueError(
                f"--policy.skill={self.skill!r} is not a usable skill name: use letters, digits, '_', '-' or '.' "
                "(no '@', which marks overwritten skills)"
            )
        # The one place the string options are checked (draccus decodes them from the CLI; Python callers may
        # pass plain strings, which become the enum members here).
        self.decoder = choice(DecoderMode, self.decoder, "--policy.decoder")
        self.normalization_stats = choice(NormalizationStats, self.normalization_stats, "--policy.normalization_stats")
        self.stats_check = choice(StatsCheck, self.stats_check, "--policy.stats_check")
        if not 0 < self.stats_warn_std <= self.stats_refuse_std:
            raise ValueError(
                f"--policy.stats_warn_std ({self.stats_warn_std}) must be positive and at most "
                f"--policy.stats_refuse_std ({self.stats_refuse_std})"
            )
        if self.stats_file is not None and self.stats_datasets:
            raise ValueError("pass --policy.stats_file or --policy.stats_datasets, not both")
        if self.divergence_factor < 0 or (self.divergence_factor and self.divergence_factor <= 1):
            raise ValueError(
                f"--policy.divergence_factor must be > 1 (or 0 to turn the guard off), got {self.divergence_factor}"
            )
        if self.divergence_window < 1:
            raise ValueError(f"--policy.divergence_window must be ≥ 1, got {self.divergence_window}")
        self.lora_init_svd = choice(LoraInitSvd, self.lora_init_svd, "--policy.lora_init_svd")
        if self.basis_source is not None:
            self.basis_source = choice(BasisSource, self.basis_source, "--policy.basis_source")
        self.routing = choice(RoutingRule, self.routing, "--policy.routing")
        self.routing_features = choice(RoutingFeatures, self.routing_features, "--policy.routing_features")
        if self.routing_rank <= 0:
            raise ValueError(f"--policy.routing_rank must be positive, got {self.routing_rank}")
        if self.routing_probe is not None and self.routing_features is not RoutingFeatures.PROBE:
            raise ValueError("--policy.routing_probe is read with --policy.routing_features=probe only")
        self.recipe = choice(Recipe, self.recipe, "--policy.recipe")
        if self.skill_adapters is None:
            routable = (
                self.decoder is DecoderMode.MOE
                and self.routing_features is RoutingFeatures.PROBE
                and self.routing is not RoutingRule.PAPER
            )
            routed = self.recipe is Recipe.ROUTED and routable
            self.skill_adapters = SkillAdapters.ACTION_HEAD if routed else SkillAdapters.NONE
        self.skill_adapters = choice(SkillAdapters, self.skill_adapters, "--policy.skill_adapters")
        if self.skill_adapter_rank <= 0:
            raise ValueError(f"--policy.skill_adapter_rank must be positive, got {self.skill_adapter_rank}")
        if self.skill_adapters is not SkillAdapters.NONE:
            if self.decoder is not DecoderMode.MOE:
                raise ValueError(
                    f"--policy.skill_adapters={self.skill_adapters} routes each skill's adapters with its decoder "
                    "expert: it needs --policy.decoder=moe (or --policy.skill_adapters=none)"
                )
            if self.routing_features is not RoutingFeatures.PROBE or self.routing is RoutingRule.PAPER:
                raise ValueError(
                    f"--policy.skill_adapters={self.skill_adapters} is routed before the decoder runs, from the "
                    "probe's features: it needs --policy.routing_features=probe and --policy.routing=affine (or "
                    "oracle); or pass --policy.skill_adapters=none"
                )
        self._base: PreTrainedConfig | None = None
        if self.base_config is not None:
            if "type" not in self.base_config:
                raise ValueError("base_config needs the base policy's 'type' (e.g. 'xvla'), as in its config.json")
            self._base = draccus.decode(PreTrainedConfig, dict(self.base_config))
        elif self.base_path is not None:
            self._base = PreTrainedConfig.from_pretrained(self.base_path)
        if self._base is not None and self.base_overrides:
            self._base = _override(self._base, self.base_overrides)
        if self._base is not None:
            if isinstance(self._base, OrthoSkillConfig):
                raise ValueError(
                    "the base of an orthoskill policy must be a plain flow-matching policy, not orthoskill"
                )
            self._base.device = self.device
            # One I/O contract: whichever side knows the features tells the other.
            if not self.input_features and self._base.input_features:
                self.input_features = dict(self._base.input_features)
            if not self.output_features and self._base.output_features:
                self.output_features = dict(self._base.output_features)
            self.base_config = draccus.encode(self._base, PreTrainedConfig)
        self._resolve_basis_defaults()
        self.budget()  # validates the thresholds now, not after a long model load

    def _resolve_basis_defaults(self) -> None:
        """The base's basis source (when the base is known) and the thresholds that go with it, written into the
        config so that a checkpoint says what its bases grew from and at which thresholds."""
        from .role_maps import default_basis_source

        if self.basis_source is None and self.recipe is Recipe.ROUTED and self.skill_adapters is not SkillAdapters.NONE:
            # the routed recipe's VLM: its shared adapters protect every direction an old skill's inputs take
            self.basis_source = BasisSource.ACTIVATION
        if self.basis_source is None and self._base is not None:
            self.basis_source = default_basis_source(self._base.type, bool(self.role_map))
        activation = self.basis_source is BasisSource.ACTIVATION
        if self.eps_vlm is None:
            self.eps_vlm = DEFAULT_THRESHOLDS[Role.VLM]
        if self.eps_head is None:
            self.eps_head = DEFAULT_THRESHOLDS[Role.VLM if activation else Role.ACTION_HEAD]

    @property
    def base(self) -> PreTrainedConfig | None:
        """The base policy's config (decoded ``base_config``)."""
        return self._base

    def _save_pretrained(self, save_directory: Path) -> None:
        if self._base is not None:  # features may have been filled in since parsing
            self.base_config = draccus.encode(self._base, PreTrainedConfig)
        # pretrained_revision is the commit this run read its start from (pinned on a hub load): where the stage came
        # from, not a revision of the checkpoint being written, which LeRobot would pass on when it is loaded
        revision, self.pretrained_revision = self.pretrained_revision, None
        try:
            super()._save_pretrained(save_directory)
        finally:
            self.pretrained_revision = revision

    def require_base(self) -> PreTrainedConfig:
        if self._base is None:
            raise ValueError(
                "orthoskill needs a pretrained flow-matching base: pass --policy.base_path=<LeRobot pretrained "
                "folder or hub id> (e.g. an xvla, smolvla, pi0 or pi05 checkpoint)"
            )
        return self._base

    def budget(self) -> BudgetConfig:
        return BudgetConfig(
            thresholds={Role.VLM: self.eps_vlm, Role.ACTION_HEAD: self.eps_head},
            overrides=dict(self.threshold_overrides),
        )

    # ---- the base's contract
    @property
    def normalization_mapping(self) -> dict:
        return self.require_base().normalization_mapping

    @property
    def observation_delta_indices(self) -> list | None:
        return self.require_base().observation_delta_indices

    @property
    def action_delta_indices(self) -> list | None:
        return self.require_base().action_delta_indices

    @property
    def reward_delta_indices(self) -> list | None:
        return self.require_base().reward_delta_indices

    def validate_features(self) -> None:
        base = self.require_base()
        base.input_features = dict(self.input_features or base.input_features)
        base.output_features = dict(self.output_features or base.output_features)
        base.validate_features()
        self.input_features = dict(base.input_features)

    def get_optimizer_preset(self) -> OptimizerConfig:
        """The base's own optimizer preset (so a wrapped X-VLA keeps ``XVLAAdamWConfig``'s groups: its VLM at
        lr × 0.1), at ``optimizer_lr`` and, where set, this config's weight decay and clipping. It groups what
        :meth:`OrthoSkillPolicy.get_optim_params` hands it: only what trains, named as in the base."""
        preset = self.require_base().get_optimizer_preset()
        changes = {"lr": self.optimizer_lr}
        if self.optimizer_weight_decay is not None:
            changes["weight_decay"] = self.optimizer_weight_decay
        if self.optimizer_grad_clip_norm is not None:
            changes["grad_clip_norm"] = self.optimizer_grad_clip_norm
        return _replace_known(preset, changes, "optimizer")

    def get_scheduler_preset(self) -> LRSchedulerConfig | None:
        """The base's own scheduler preset, at this config's peak lr, warm-up and decay."""
        preset = self.require_base().get_scheduler_preset()
        if preset is None:
            return None
        changes = {
            "peak_lr": self.optimizer_lr,
            "decay_lr": self.scheduler_decay_lr,
            "num_warmup_steps": self.scheduler_warmup_steps,
            "num_decay_steps": self.scheduler_decay_steps,
        }
        return _replace_known(preset, changes, "scheduler")
