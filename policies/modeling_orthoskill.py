"""``OrthoSkillPolicy``: a LeRobot policy that wraps a flow-matching base with OrthoSkill adapters.

The wrapped base keeps its own modules, inputs and outputs; :class:`~lerobot_orthoskill.OrthoSkillAdapter`
installs the MoE decoder in place of the base's velocity decoder and, during a skill, orthogonal
LoRA adapters on the eligible layers. With no skill learned yet the policy computes exactly what the
base computes.

One ``lerobot-train`` run is one continual stage (one skill, one dataset):

* **start** — ``make_policy`` builds the policy with the stage's dataset metadata. The policy opens
  the dataset, runs the pre-skill gradient pass ``G′`` (all ranks, all-reduced), sets and freezes
  every LoRA ``A`` (SVD on rank 0, broadcast) and adds the skill's decoder expert.
  ``get_optim_params`` then hands ``lerobot-train`` only ``B`` and that expert.
* **every save** — ``save_pretrained`` consolidates the skill as trained so far: the post-skill pass
  ``G_k`` (at the merged weights; see :meth:`OrthoSkillAdapter.post_skill_targets`), the grown bases
  and the expert's routing basis. The checkpoint keeps the LoRA unmerged, so ``--resume=true``
  continues the stage exactly, and carries the consolidation, so loading it for inference or for the
  next skill yields the consolidated model. The last checkpoint of a run is therefore a consolidated
  skill checkpoint, with no extra command and no knowledge of ``--steps`` needed.
* **next stage** — ``--policy.path=<checkpoint> --policy.skill=<new>``: the saved stage is closed
  with its consolidation (LoRA merged, bases grown, routing basis bound, skill recorded), and the
  new skill starts as above.

Loading with no dataset (``lerobot-eval``, rollouts, async inference) closes the saved stage the same
way; the router then picks an expert per sample with no skill id.
"""

from __future__ import annotations

import builtins
import contextlib
import json
import logging
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class
from lerobot.policies.pretrained import PreTrainedPolicy, T
from torch import Tensor

from lerobot_orthoskill import OrthoSkillAdapter, SubspaceCapacityWarning, compat, distributed
from lerobot_orthoskill.adapter import AdapterSnapshot, Consolidation
from lerobot_orthoskill.options import Recipe, RoutingFeatures, RoutingRule, SkillAdapters
from lerobot_orthoskill.roles import Role
from lerobot_orthoskill.state import AdapterState

from . import checkpoint
from .configuration_orthoskill import DecoderMode, OrthoSkillConfig
from .role_maps import default_basis_source, resolve_roles
from .stage import (
    DivergenceGuard,
    GradientPassData,
    check_dataset_fits,
    dataset_identity,
    require_non_empty,
    settle_statistics,
)

logger = logging.getLogger(__name__)

#: The roles whose layers each ``--policy.skill_adapters`` choice routes per skill.
ROUTED_ROLES: dict[SkillAdapters, tuple[Role, ...]] = {
    SkillAdapters.NONE: (),
    SkillAdapters.ACTION_HEAD: (Role.ACTION_HEAD,),
    SkillAdapters.ALL: (Role.VLM, Role.ACTION_HEAD),
}

#: Batch key holding per-sample skill indices, read when ``routing == "oracle"``.
SKILL_INDEX_KEY = "skill_index"


@dataclass
class StageProgress:
    """The stage this run is (one ``lerobot-train`` run learning one skill): its skill, data, steps and costs."""

    skill: str
    data: GradientPassData | None
    steps: int = 0
    # Wall seconds of this run's bookkeeping (gradient passes, SVDs) and of its training loop, recorded in the
    # skill's metadata so the cost of the method is visible per checkpoint (benchmarks/perf/bookkeeping.py reads it).
    timing: dict[str, float] = field(default_factory=dict)
    first_step_at: float | None = None
    last_step_at: float | None = None
    post_passes: int = 0
    # what the stage normalizes with and where it came from (stage.settle_statistics), kept in the skill's record
    normalization: dict[str, Any] | None = None
    # where the pre-skill gradient lay (OrthoSkillAdapter.gradient_headroom), kept in the skill's record
    headroom: dict[str, dict[str, float]] | None = None
    guard: DivergenceGuard | None = None

    def add_time(self, key: str, seconds: float) -> None:
        self.timing[key] = self.timing.get(key, 0.0) + seconds

    def timing_report(self) -> dict[str, float]:
        training = (
            0.0 if self.first_step_at is None or self.last_step_at is None else self.last_step_at - self.first_step_at
        )
        return {**self.timing, "training_loop": training}


class OrthoSkillPolicy(PreTrainedPolicy):
    config_class = OrthoSkillConfig
    name = "orthoskill"

    def __init__(
        self,
        config: OrthoSkillConfig,
        dataset_stats: dict | None = None,
        dataset_meta: Any = None,
        _from_checkpoint: bool = False,
        **kwargs: Any,
    ):
        super().__init__(config)
        base_config = config.require_base()
        # The robot I/O the base (or checkpoint) was built for, before make_policy's dataset features land.
        self._saved_features = {**dict(base_config.input_features or {}), **dict(base_config.output_features or {})}
        config.validate_features()
        base_cls = get_policy_class(base_config.type)
        if not _from_checkpoint and config.base_path is not None:
            # A fresh run starts from the base's weights; a saved orthoskill checkpoint carries them itself.
            self.base = base_cls.from_pretrained(config.base_path, config=base_config)
        else:
            self.base = base_cls(base_config)
        role_map, min_dims = resolve_roles(base_config.type, self.base, config.role_map, config.min_adapted_dim)
        if config.basis_source is None:  # a config built before its base was known (see _resolve_basis_defaults)
            config.basis_source = default_basis_source(base_config.type, bool(config.role_map))
        self.adapter = OrthoSkillAdapter.from_role_map(
            self.base,
            role_map,
            min_dims,
            config.budget(),
            rank=config.lora_rank,
            lora_alpha=config.lora_alpha,
            n_basis=config.n_basis,
            decoder_experts=config.decoder is DecoderMode.MOE,
            lora_init_svd=config.lora_init_svd,
            routing_rule=config.routing,
            routing_rank=config.routing_rank,
            routing_features=config.routing_features,
            routing_probe=config.routing_probe,
            basis_source=config.basis_source,
            routed_roles=ROUTED_ROLES[config.skill_adapters],
            routed_rank=config.skill_adapter_rank,
        )
        self.base.requires_grad_(False)
        self._stage: StageProgress | None = None
        self._version = 0  # bumped by every optimizer step (update()); keys the consolidation cache
        self._consolidation: tuple[int, Consolidation] | None = None
        self.to(config.device)
        if not _from_checkpoint and dataset_meta is not None:
            self._start_training(dataset_meta, saved=None, resume=False)

    # ------------------------------------------------------------------ checkpoints
    @classmethod
    def from_pretrained(
        cls: builtins.type[T],
        pretrained_name_or_path: str | Path,
        *,
        config: PreTrainedConfig | None = None,
        dataset_meta: Any = None,
        dataset_stats: dict | None = None,
        resume: bool | None = None,
        force_download: bool = False,
        token: str | bool | None = None,
        cache_dir: str | Path | None = None,
        local_files_only: bool = False,
        revision: str | None = None,
        **kwargs: Any,
    ) -> T:
        """Load a skill checkpoint (local folder or hub repo id).

        With ``dataset_meta`` (``lerobot-train``) a stage starts: the checkpoint's open skill is
        continued when ``resume`` (default: ``lerobot-train --resume=true``), otherwise it is closed
        and ``config.skill`` starts. Without it (inference) the checkpoint's open skill is closed.

        A hub repo is read from one commit (:func:`checkpoint.resolve_commit`): ``revision``'s now, or with
        ``config`` (``lerobot-train --policy.path``) the one its ``config.json`` was read from. It becomes
        ``config.pretrained_revision``, which LeRobot's processors and the stage's gradient passes read at.
        """
        hub = {
            "force_download": force_download,
            "token": token,
            "cache_dir": cache_dir,
            "local_files_only": local_files_only,
            "revision": revision,
        }
        from_hub = not Path(str(pretrained_name_or_path)).is_dir()
        if from_hub:
            hub["revision"] = _hub_commit(pretrained_name_or_path, config, hub)
        if config is None:
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub)
        if not isinstance(config, OrthoSkillConfig):
            raise ValueError(f"{pretrained_name_or_path} holds a {config.type!r} policy, not an orthoskill checkpoint")
        if config.pretrained_path is None:
            config.pretrained_path = Path(str(pretrained_name_or_path))
        if from_hub:
            config.pretrained_revision = hub["revision"]
        files = checkpoint.locate(pretrained_name_or_path, **hub)
        saved = checkpoint.read(files)
        _read_settings_missing_from_config(config, files.config, saved, pretrained_name_or_path)
        _check_routing_settings(config, saved, pretrained_name_or_path)
        policy = cls(config, _from_checkpoint=True)
        snapshot = saved.decode(policy.adapter)
        policy.adapter.prepare_for(snapshot)
        checkpoint.load_weights(policy, files.model)
        if resume is None:
            resume = str(_cli_arg("resume")).lower() in ("true", "1", "yes")
        if dataset_meta is not None:
            policy._start_training(dataset_meta, saved=snapshot, resume=resume)
        else:
            policy.adapter.restore(snapshot, keep_stage_open=False)
        policy._check_routing_statistics(pretrained_name_or_path)
        policy.to(config.device)
        policy.eval()
        return policy

    def _check_routing_statistics(self, source: str | Path) -> None:
        """Experts bound before the affine rule existed have no feature statistics: refused at load, not at the first
        action, when the config asks for that rule (their checkpoint's own config says "router", the paper's)."""
        decoder = self.adapter.decoder
        lacking = (decoder.has_routing_basis & ~decoder.has_routing_stats).nonzero().flatten().tolist()
        if self.config.routing is RoutingRule.AFFINE and lacking:
            names = [r.name for r in self.adapter.skills if r.index in lacking]
            raise ValueError(
                f"{source}: the experts of skills {names} were saved without the affine rule's feature statistics "
                "(by a version before that rule), so --policy.routing=affine cannot route them: load it with "
                "--policy.routing=paper (the rule they were trained with)"
            )

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """config.json, model.safetensors and the OrthoSkill state (:func:`checkpoint.write`: atomically)."""
        consolidation = self.consolidation() if self.adapter.in_skill else None
        stage_info = None
        if self._stage is not None:
            stage_info = {
                "steps": self._stage.steps,
                "dataset": dataset_identity(self._stage.data.meta) if self._stage.data else None,
            }
        state = AdapterState.capture(self.adapter, consolidation, stage_info, checkpoint.new_save_id())
        checkpoint.write(save_directory, self.config, self, state, state_dict)

    def skill_summary(self) -> list[dict[str, Any]]:
        """Every skill this policy holds, in order (the open stage's last): name, dataset, steps, m_k per role."""
        rows = [
            {
                "name": record.name,
                "dataset": (record.metadata.get("dataset") or {}).get("repo_id"),
                "steps": record.metadata.get("steps"),
                "added_dims_by_role": dict(record.added_dims_by_role),
            }
            for record in self.adapter.skills
        ]
        if self._stage is not None and self.adapter.in_skill:
            dataset = self._stage.data.meta.repo_id if self._stage.data else None
            rows.append({"name": self._stage.skill, "dataset": dataset, "steps": self._stage.steps})
        return rows

    def generate_model_card(self, dataset_repo_id: str, model_type: str, license, tags, cfg=None, dataset_meta=None):
        """LeRobot's card, plus what it cannot know: the base, every skill with its dataset, and the commands that
        continue and deploy an orthoskill checkpoint (LeRobot's template shows ``--policy.type`` only)."""
        skills = self.skill_summary()
        datasets = list(dict.fromkeys([s["dataset"] for s in skills if s["dataset"]] + [dataset_repo_id]))
        card = super().generate_model_card(datasets[-1], model_type, license, tags, cfg, dataset_meta)
        base = self.config.base
        base_path = str(self.config.base_path) if self.config.base_path else None
        local = base_path is not None and Path(base_path).exists()
        card.data.datasets = datasets
        card.data.base_model = None if local or not base_path else base_path
        card.data.tags = sorted(set(card.data.tags or []) | {"continual-learning", base.type})
        repo = getattr(self.config, "repo_id", None) or "<this repo>"
        lines = [
            "",
            "## OrthoSkill: skills in this checkpoint",
            "",
            f"A `{base.type}` base (`{base_path if not local else 'a local folder'}`) wrapped by "
            "[lerobot-policy-orthoskill](https://pypi.org/project/lerobot-policy-orthoskill/): orthogonal LoRA "
            "adapters per skill and one decoder expert per skill, picked by the router (no skill id at inference).",
            "",
            "| # | skill | dataset | steps | basis directions added (VLM / ActionHead) |",
            "|---|---|---|---|---|",
        ]
        for i, row in enumerate(skills):
            dims = row.get("added_dims_by_role")
            added = f"{dims.get('vlm', 0)} / {dims.get('action_head', 0)}" if dims else "consolidated on load"
            lines.append(f"| {i} | {row['name']} | {row['dataset']} | {row['steps']} | {added} |")
        lines += [
            "",
            "Continue with the next skill (its dataset only), or deploy:",
            "",
            "```bash",
            f"lerobot-train --policy.path={repo} --policy.skill=<next skill> --dataset.repo_id=<its dataset> …",
            f"lerobot-eval --policy.path={repo} --env.type=<env> …",
            f"orthoskill info <local copy of {repo}>",
            "```",
        ]
        card.text = card.text + "\n".join(lines) + "\n"
        return card

    # ------------------------------------------------------------------ the continual stage
    def _start_training(self, dataset_meta: Any, saved: AdapterSnapshot | None, resume: bool) -> None:
        config = self.config
        skill = config.skill
        if not skill:
            raise ValueError(
                "--policy.skill is required when training an orthoskill policy: name the skill this dataset "
                "teaches, e.g. --policy.skill=flip"
            )
        require_non_empty(dataset_meta)
        learned = saved.skill_names if saved is not None else []
        check_dataset_fits(dataset_meta, self._saved_features, self.adapter.decoder.out_features, bool(learned))
        open_stage = saved.stage if saved is not None else None
        if resume:
            if open_stage is None or open_stage.skill != skill:
                have = open_stage.skill if open_stage else None
                raise ValueError(
                    f"--resume=true continues the checkpoint's open skill ({have!r}), but --policy.skill={skill!r}; "
                    "resume without changing --policy.skill, or start a new stage from this checkpoint with "
                    "--policy.path=<checkpoint> (without --resume)"
                )
            self.adapter.restore(saved, keep_stage_open=True)
            # LeRobot's resume keeps the checkpoint's processors; the gradient passes read the same statistics,
            # and the stage's record of where they came from is the one it started with.
            own = open_stage.consolidation.record.metadata.get("normalization")
            self._settle_statistics(dataset_meta, saved)
            self._stage = StageProgress(skill, GradientPassData(config, dataset_meta), steps=open_stage.steps)
            self._stage.normalization = own
            self._stage.headroom = open_stage.consolidation.record.metadata.get("pre_skill_gradient")
            self._stage.guard = DivergenceGuard.of(config, skill)
            logger.info("resuming skill %r at stage step %d (A kept, no pre-skill pass)", skill, self._stage.steps)
            return
        if skill in learned and not config.overwrite_skill:
            raise ValueError(
                f"the checkpoint already has a skill named {skill!r} (skills: {learned}). Pick a new "
                f"--policy.skill for this dataset, continue that skill's run with --resume=true, or pass "
                "--policy.overwrite_skill=true to learn it again as a new expert"
            )
        normalization = self._settle_statistics(dataset_meta, saved)
        data = GradientPassData(config, dataset_meta)
        if saved is not None:
            self.adapter.restore(saved, keep_stage_open=False)
        if skill in learned:
            self._retire_skill(skill)
        self._begin_skill(skill, data)
        self._stage.normalization = normalization

    def _settle_statistics(self, dataset_meta: Any, saved: AdapterSnapshot | None) -> dict[str, Any]:
        """What the stage normalizes with, checked against its dataset before anything trains (see
        :func:`.stage.settle_statistics`); planned statistics are the first stage's alone, so the flags that plan
        them are not carried into its checkpoints' config."""
        kept_origin = None
        if saved is not None:
            records = [r.metadata for r in saved.skills] + (
                [saved.stage.consolidation.record.metadata] if saved.stage else []
            )
            kept_origin = next((m["normalization"] for m in reversed(records) if "normalization" in m), None)
        record = settle_statistics(
            self.config, dataset_meta, from_checkpoint=saved is not None, kept_origin=kept_origin
        )
        self.config.stats_file, self.config.stats_datasets = None, None
        if record["source"] == "checkpoint":
            logger.info(
                "keeping the checkpoint's normalization statistics for %s (not %s's): every skill keeps the scaling "
                "it was trained with (--policy.normalization_stats=dataset to use this dataset's)",
                record["features"],
                dataset_meta.repo_id,
            )
        elif record["source"] in ("stats_file", "stats_datasets"):
            logger.info(
                "normalizing %s with planned statistics (%s): every later stage keeps them",
                record["features"],
                record.get("path") or record.get("datasets"),
            )
        return record

    def _begin_skill(self, skill: str, data: GradientPassData) -> None:
        logger.info("skill %r: pre-skill gradient pass over %s", skill, data.meta.repo_id)
        started = time.perf_counter()
        gradients = self._gradient_pass("pre", data, shard=True)
        passed = time.perf_counter()
        inits = distributed.run_on_main_and_broadcast(lambda: self.adapter.lora_inits(gradients))
        decomposed = time.perf_counter()
        device = next(self.base.parameters()).device
        self.adapter.begin_skill(skill, lora_inits={k: v.to(device) for k, v in inits.items()})
        self.adapter.decoder.to(device)
        self._stage = StageProgress(skill, data, guard=DivergenceGuard.of(self.config, skill))
        self._stage.add_time("pre_gradient_pass", passed - started)
        self._stage.add_time("pre_svd", decomposed - passed)
        # the LoRA modules' surgery is no SVD: timed apart, so the SVDs' record is what their flop limit measures
        installed = time.perf_counter()
        self._stage.add_time("adapter_install", installed - decomposed)
        self._stage.headroom = self.adapter.gradient_headroom(gradients, inits)
        self._stage.add_time("gradient_headroom", time.perf_counter() - installed)
        for role, share in self._stage.headroom.items():
            logger.info(
                "skill %r, %s: %.0f%% of its gradient's energy lies in the old skills' subspaces, %.0f%% in the new A",
                skill,
                role,
                100 * share["in_old_subspaces"],
                100 * share["in_lora"],
            )
        self._consolidation = None

    def _retire_skill(self, skill: str) -> None:
        for position, record in enumerate(self.adapter.skills):
            if record.name == skill:
                record.name = f"{skill}@{position if record.index is None else record.index}"
                record.metadata["retired"] = True
                if record.index is not None:
                    self.adapter.decoder.has_routing_basis[record.index] = False
                logger.warning(
                    "skill %r is learned again; the old one is kept as %r, out of routing", skill, record.name
                )

    def _gradient_pass(self, phase: str, data: GradientPassData, *, shard: bool) -> dict[str, Tensor]:
        devices = [torch.cuda.current_device()] if torch.cuda.is_available() else []
        with torch.random.fork_rng(devices=devices):  # flow-matching noise here must not shift training's RNG
            torch.manual_seed(self.config.grad_seed)
            try:
                return self.adapter.learn_skill_gradients(
                    phase,
                    data.batches(shard=shard),
                    lambda batch: self.base.forward(batch)[0],
                    reduce=shard,
                    progress=distributed.is_main_process(),
                )
            except ValueError as err:
                if "not finite" in str(err):
                    raise ValueError(
                        f"{phase}-skill gradient pass over {data.meta.repo_id!r}: {err}. The data holds NaN/inf or "
                        "the base diverges on it; check the dataset's actions/states and normalization stats"
                    ) from err
                raise

    def consolidation(self) -> Consolidation:
        """The open skill consolidated as trained so far (cached until the next optimizer step)."""
        if self._stage is None or not self.adapter.in_skill:
            raise RuntimeError("no skill is being learned")
        if self._consolidation is not None and self._consolidation[0] == self._version:
            return self._consolidation[1]
        if self._stage.data is None:
            raise RuntimeError(f"skill {self._stage.skill!r} is open but its dataset is unknown; cannot consolidate")
        started = time.perf_counter()
        gradients = self._gradient_pass("post", self._stage.data, shard=False)
        passed = time.perf_counter()
        metadata = {"dataset": dataset_identity(self._stage.data.meta), "steps": self._stage.steps}
        if self._stage.normalization is not None:
            metadata["normalization"] = self._stage.normalization
        if self._stage.headroom is not None:
            metadata["pre_skill_gradient"] = self._stage.headroom
        result = self.adapter.consolidate(gradients, metadata)
        # every save consolidates (a stage saving N times pays N post-skill passes): the totals say so
        self._stage.add_time("post_gradient_pass", passed - started)
        self._stage.add_time("post_svd", time.perf_counter() - passed)
        self._stage.post_passes += 1
        result.record.metadata["timing_s"] = self._stage.timing_report()
        result.record.metadata["post_skill_passes"] = self._stage.post_passes
        for role, sor in result.record.sor_by_role.items():
            if sor > self.config.sor_warn_limit:
                warnings.warn(
                    f"after skill {result.record.name!r} the {role} subspaces are {sor:.0%} full (limit "
                    f"{self.config.sor_warn_limit:.0%}): later skills have little room left there; lower that role's "
                    "threshold (--policy.eps_vlm / --policy.eps_head) for the next skills",
                    SubspaceCapacityWarning,
                    stacklevel=2,
                )
        self._consolidation = (self._version, result)
        return result

    # ------------------------------------------------------------------ LeRobot policy API
    def update(self) -> None:
        """Called by lerobot-train after every optimizer step (and before the step's save)."""
        self._version += 1
        if self._stage is not None:
            self._stage.steps += 1
            self._stage.last_step_at = time.perf_counter()
            if self._stage.guard is not None:  # a step that made the weights NaN/inf is stopped before its save
                self._stage.guard.check_parameters(self._trainable_tensors(), self._stage.steps)

    def reset(self) -> None:
        self.base.reset()

    def get_optim_params(self) -> dict[str, torch.nn.Parameter] | list[torch.nn.Parameter]:
        """``B`` of every adapter and the open skill's expert, in a fixed order (optimizer resume relies on it), in
        the form the base hands its own optimizer preset (:meth:`OrthoSkillConfig.get_optimizer_preset`): named
        as in the base where the base names them (X-VLA: its preset groups the VLM by name), else a list."""
        trainable = self.adapter.trainable_parameters()
        if isinstance(self.base.get_optim_params(), dict):
            return dict(trainable)
        return list(trainable.values())

    def _trainable_tensors(self) -> list[torch.nn.Parameter]:
        return list(self.adapter.trainable_parameters().values())

    @property
    def current_skill(self) -> str | None:
        return self.adapter.current_skill

    def record_routing(self):
        """``with policy.record_routing() as log:`` collects every routing decision (expert per sample)."""
        return self.adapter.decoder.record_routing()

    def _routed(self, batch: dict[str, Tensor]):
        # each pass routes on its own probe features: none are left over from the last one
        self.adapter.forget_routing_context()
        if self.config.routing is RoutingRule.ORACLE:
            if SKILL_INDEX_KEY not in batch:
                raise KeyError(f"routing='oracle' needs per-sample skill indices in batch[{SKILL_INDEX_KEY!r}]")
            return self.adapter.decoder.oracle(torch.as_tensor(batch[SKILL_INDEX_KEY]).flatten().long())
        return contextlib.nullcontext()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        if self.training and self._stage is not None and self._stage.first_step_at is None:
            self._stage.first_step_at = time.perf_counter()
        with self._routed(batch):
            decoder = self.adapter.decoder
            if self.adapter.routed_layers and decoder.active_expert is None and decoder._oracle is None:
                # routed adapters may run before the probe in a training-style pass (SmolVLA, pi0): read it first
                self.adapter.read_routing_context(lambda: self.base.forward(batch))
            loss, output = self.base.forward(batch)
        if self.training and self._stage is not None and self._stage.guard is not None:
            self._stage.guard.observe(loss, self._stage.steps + 1)  # before backward: a diverged step never applies
        return loss, output

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        with self._routed(batch):
            return self.base.predict_action_chunk(batch, **kwargs)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        with self._routed(batch):
            return self.base.select_action(batch, **kwargs)


# ---------------------------------------------------------------------- helpers
def _read_settings_missing_from_config(
    config: OrthoSkillConfig, config_file: str, saved: AdapterState, source: str | Path
) -> None:
    """A config.json written before some settings existed does not carry them; the state says what they were
    (:func:`lerobot_orthoskill.compat.settings_missing_from_config`)."""
    try:
        written = json.loads(Path(config_file).read_text())
    except (OSError, ValueError):
        return  # the config was read from this very file already: nothing older to fill in
    missing = compat.settings_missing_from_config(written, saved.meta["fingerprint"])
    for name, value in missing.items():
        enum = {"routing_features": RoutingFeatures, "skill_adapters": SkillAdapters, "recipe": Recipe}.get(name)
        setattr(config, name, value if enum is None else enum(value))
    if missing:
        logger.info("%s: written before %s existed; its state gives %s", source, sorted(missing), missing)


def _check_routing_settings(config: OrthoSkillConfig, saved: AdapterState, source: str | Path) -> None:
    """A bank's routing statistics were measured on the features its state's fingerprint names, so those are the
    checkpoint's, not a choice at load: a config that asks for others is refused, naming both."""
    probe = saved.meta["fingerprint"].get("routing_probe")
    features = RoutingFeatures.DECODER if probe is None else RoutingFeatures.PROBE
    if config.routing_features is not features:
        raise ValueError(
            f"{source} routes on {'the decoder input' if probe is None else f'the input of {probe[0]}'}: its experts' "
            f"routing statistics were measured there, so --policy.routing_features={config.routing_features} cannot "
            f"apply to it; drop the flag (or pass --policy.routing_features={features}), or start a new bank from the "
            "base with it"
        )
    if probe is not None and config.routing_probe is not None and config.routing_probe != probe[0]:
        raise ValueError(
            f"{source} routes on the input of {probe[0]}, where its experts' routing statistics were measured: "
            f"--policy.routing_probe={config.routing_probe} cannot apply to it; drop the flag, or start a new bank "
            "from the base with it"
        )


def _cli_arg(name: str) -> str | None:
    """A ``--name=value`` of the running LeRobot command (how ``lerobot-train --resume=true`` reaches us)."""
    from lerobot.configs import parser

    return parser.parse_arg(name)


def _hub_commit(repo_id: str | Path, config: PreTrainedConfig | None, hub: dict[str, Any]) -> str | None:
    """The commit a hub load reads every file from (:func:`checkpoint.resolve_commit`), logged once. (A checkpoint's
    config.json never records the commit its stage started from: see ``OrthoSkillConfig._save_pretrained``.)"""
    revision = hub["revision"]
    commit = checkpoint.resolve_commit(
        repo_id,
        revision,
        config_read=config is not None,
        token=hub["token"],
        cache_dir=hub["cache_dir"],
        local_files_only=hub["local_files_only"],
    )
    if commit is not None and checkpoint.COMMIT_SHA.fullmatch(commit):  # (offline with nothing cached: not resolved)
        logger.info(
            "%s: reading config, weights, state and processors from commit %s (%s)", repo_id, commit, revision or "main"
        )
    return commit
