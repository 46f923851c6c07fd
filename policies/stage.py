"""The data side of one continual stage (one ``lerobot-train`` run, one skill): the skill's own dataset, as the
gradient passes read it (:class:`GradientPassData`), and the checks a stage's dataset must pass.

Replay-free by construction: a stage only ever sees the dataset ``lerobot-train`` was given
(``make_policy`` hands its metadata to the policy); nothing of earlier skills' data is stored or read.
The dataset is opened with the same delta timestamps as training and batches go through the pipeline
``lerobot-train`` trains with (the checkpoint's or the base's saved one, with this dataset's stats), so
the gradients ``G′`` / ``G_k`` are those of the training loss.

Which samples: ``grad_max_batches`` batches (or ``grad_data_fraction`` of the dataset) of
``grad_batch_size`` frames, drawn by a generator seeded with ``grad_seed`` — the same frames at
every save, whatever the training RNG did, with the same noise (seeded per batch). Under ``torch.distributed``
the pre-skill pass splits the batches across ranks and the sums are all-reduced; the save-time pass runs on the
saving rank alone over all of them, so both passes see the same frames.

Reading the frames (LeRobot's dataset ``__getitem__``) costs more than the forward/backward on small models, so
the passes keep what they read (``grad_cache_mb``): the post-skill pass at each save reuses the pre-skill pass's
frames. ``grad_num_workers`` reads them with dataloader workers instead of in-process; on the 2-core machines this
was measured on, starting the workers cost more than they saved (benchmarks/perf/bookkeeping.py), so it is 0 by default.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from statistics import median
from typing import Any

import torch
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_orthoskill import distributed
from lerobot_orthoskill.gradients import gradient_batches

from . import dataset_stats
from .configuration_orthoskill import NormalizationStats, OrthoSkillConfig, StatsCheck
from .processor_orthoskill import make_training_preprocessor


def dataset_identity(meta: Any) -> dict[str, Any]:
    """What the skill registry records about a stage's dataset."""
    return {
        "repo_id": getattr(meta, "repo_id", None),
        "revision": getattr(meta, "revision", None),
        "root": str(getattr(meta, "root", "")) or None,
        "episodes": int(getattr(meta, "total_episodes", 0) or 0),
        "frames": int(getattr(meta, "total_frames", 0) or 0),
    }


def require_non_empty(meta: Any) -> None:
    frames = int(getattr(meta, "total_frames", 0) or 0)
    episodes = int(getattr(meta, "total_episodes", 0) or 0)
    if frames == 0 or episodes == 0:
        raise ValueError(
            f"dataset {getattr(meta, 'repo_id', '?')!r} (root {getattr(meta, 'root', '?')}) has no frames: a skill "
            "cannot be learned from an empty dataset; record episodes first or point --dataset.root at the right folder"
        )


def check_dataset_fits(meta: Any, saved_features: dict[str, Any], decoder_out: int, has_skills: bool) -> None:
    """A continual stage keeps the robot's I/O: actions fit the base's decoder and, once skills are learned, the
    action and state shapes are the checkpoint's (``saved_features``)."""
    features = dataset_to_policy_features(meta.features)
    problems = []
    for key, feature in features.items():
        if feature.type is FeatureType.ACTION and feature.shape and feature.shape[-1] > decoder_out:
            problems.append(f"{key} has {feature.shape[-1]} dims but the base's decoder outputs {decoder_out}")
    if has_skills:
        for key, saved in saved_features.items():
            if saved.type not in (FeatureType.ACTION, FeatureType.STATE):
                continue
            if key not in features:
                problems.append(f"{key} {tuple(saved.shape)} is missing from the dataset")
            elif tuple(features[key].shape) != tuple(saved.shape):
                problems.append(
                    f"{key} is {tuple(features[key].shape)} in the dataset but {tuple(saved.shape)} in the checkpoint"
                )
    if problems:
        raise ValueError(
            f"dataset {meta.repo_id!r} does not fit this policy: "
            + "; ".join(problems)
            + ". Every skill of one orthoskill policy must share the robot's action and state spaces; record the "
            "dataset with the same features (or use --rename_map for differently named keys)"
        )


def normalized_features(config: OrthoSkillConfig) -> list[str]:
    """The features the base normalizes with dataset statistics (its normalization mode is not IDENTITY)."""
    modes = config.normalization_mapping
    features = {**dict(config.input_features or {}), **dict(config.output_features or {})}
    return sorted(
        key
        for key, feature in features.items()
        if modes.get(feature.type.value, NormalizationMode.IDENTITY) is not NormalizationMode.IDENTITY
    )


def checkpoint_statistics(pretrained_path: str | Path, revision: str | None = None) -> dict[str, dict[str, Any]]:
    """The normalization statistics the checkpoint's saved preprocessor holds (a folder or hub id; LeRobot's own
    loader)."""
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.normalize_processor import NormalizerProcessorStep

    pipeline = PolicyProcessorPipeline.from_pretrained(
        str(pretrained_path), config_filename="policy_preprocessor.json", revision=revision
    )
    stats: dict[str, dict[str, Any]] = {}
    for step in pipeline.steps:
        if isinstance(step, NormalizerProcessorStep):
            for flat, tensor in step.state_dict().items():  # "<feature>.<stat>" -> tensor
                key, stat = flat.rsplit(".", 1)
                stats.setdefault(key, {})[stat] = tensor.numpy()
            break
    return stats


class DatasetStatisticsError(ValueError):
    """A stage's dataset does not fit the statistics the stage normalizes with (raised before anything trains)."""


def _checked_features(config: OrthoSkillConfig, meta: Any) -> list[str]:
    """The state and action features a NaN/inf in the dataset's statistics breaks, whatever their normalization."""
    features = dataset_to_policy_features(meta.features)
    wanted = (FeatureType.STATE, FeatureType.ACTION, FeatureType.ENV)
    return sorted(set(normalized_features(config)) | {k for k, f in features.items() if f.type in wanted})


def _planned_statistics(config: OrthoSkillConfig, meta: Any) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """The statistics ``--policy.stats_file`` / ``--policy.stats_datasets`` plan, and where they came from."""
    if config.stats_file is not None:
        origin = {"source": "stats_file", "path": str(config.stats_file)}
        return dataset_stats.load_stats_file(config.stats_file), origin
    planned, roots = dataset_stats.stats_of_datasets(config.stats_datasets, normalized_features(config), current=meta)
    return planned, {"source": "stats_datasets", "datasets": roots}


def _first_dataset(origin: dict[str, Any] | None) -> dict[str, Any] | None:
    """The record of the first stage's own dataset statistics behind ``origin`` (None: planned, or unknown)."""
    return origin if origin and origin.get("source") == "dataset" else None


def _report(
    config: OrthoSkillConfig,
    meta: Any,
    found: list[dataset_stats.Mismatch],
    against: str | None,
    later_stage: bool,
    origin: dict[str, Any] | None = None,
) -> list[str]:
    """Raise on refused mismatches (``stats_check=refuse``), warn on the rest; the lines, for the skill's record."""
    if not found or config.stats_check is StatsCheck.SKIP:
        return []
    lines = [m.describe(config.stats_refuse_std if m.refused else config.stats_warn_std) for m in found]
    refused = [line for m, line in zip(found, lines, strict=True) if m.refused]
    head = f"dataset {meta.repo_id!r} (root {meta.root}) " + (
        "cannot be normalized" if against is None else f"does not fit the normalization statistics of {against}"
    )
    if refused and config.stats_check is StatsCheck.REFUSE:
        non_finite = any(m.kind == "not_finite" for m in found if m.refused)
        ways = []
        if non_finite:
            ways.append("fix the recording: the dataset's values must be finite (recompute meta/stats.json after)")
        if later_stage:
            first = (origin or {}).get("root") or "<the first skill's dataset>"
            ways += [
                f"plan the scaling at the first skill: train it again with --policy.stats_datasets='[{first}, "
                f"{meta.root}, ...]' (every skill you plan to teach) or --policy.stats_file=<stats.json> (for "
                "the bundled robot: lerobot_orthoskill_envs.normalization.embodiment_stats_file()), then teach this "
                "skill from that checkpoint",
                "--policy.normalization_stats=dataset: normalize with this dataset's statistics (every earlier skill "
                "then sees rescaled states and actions, and degrades)",
            ]
        elif not non_finite:
            ways.append("plan statistics that cover this dataset (--policy.stats_file / --policy.stats_datasets)")
        ways.append("--policy.stats_check=warn: train anyway, with the values above")
        raise DatasetStatisticsError(
            head
            + ":\n  - "
            + "\n  - ".join(refused)
            + "\nWays out:\n  * "
            + "\n  * ".join(ways)
            + "\nNothing was trained or written."
        )
    warnings.warn(head + ": " + "; ".join(lines), stacklevel=3)
    return lines


def settle_statistics(
    config: OrthoSkillConfig, meta: Any, *, from_checkpoint: bool, kept_origin: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Fix the statistics the stage normalizes with and check its dataset against them, before anything trains.

    ``lerobot-train`` hands ``make_policy`` the dataset's metadata and then builds the stage's processors from
    ``dataset.meta.stats`` (the same object), so replacing the normalized features' entries there sets what the
    stage's processors, its gradient passes and its checkpoint normalize with:

    * a later stage (``from_checkpoint``) with ``normalization_stats=checkpoint`` keeps the checkpoint's, so every
      earlier skill keeps the scaling it was trained with (``kept_origin``: where the checkpoint's came from);
    * a first stage with ``stats_file`` / ``stats_datasets`` takes the planned ones, which every later stage keeps;
    * otherwise the dataset's own, as ``lerobot-train`` does for any policy.

    The dataset's statistics are compared with those first (:func:`dataset_stats.compare`). Returns the record of the
    stage's normalization (kept in the skill's metadata, shown by ``orthoskill info``).
    """
    features = normalized_features(config)
    planned = config.stats_file is not None or bool(config.stats_datasets)
    check = config.stats_check is not StatsCheck.SKIP

    def mismatches(target: dict | None, keys: list[str]) -> list[dataset_stats.Mismatch]:
        if not check:
            return []
        limits = {"refuse_std": config.stats_refuse_std, "warn_std": config.stats_warn_std}
        return dataset_stats.compare(target, meta.stats or {}, keys, **limits)

    # NaN/inf in the features not normalized with the kept statistics (all of them, until those are known)
    found = mismatches(None, [k for k in _checked_features(config, meta) if k not in features])
    if not features:
        if planned:
            warnings.warn(
                f"the {config.base.type} base normalizes no state or action with dataset statistics: "
                "--policy.stats_file / --policy.stats_datasets are not used",
                stacklevel=3,
            )
        _report(config, meta, found + mismatches(None, features), None, from_checkpoint)
        return {"source": "none", "features": []}
    if from_checkpoint and planned:
        raise ValueError(
            "--policy.stats_file / --policy.stats_datasets plan the statistics at the first skill; this stage starts "
            f"from the checkpoint {config.pretrained_path}, whose statistics every earlier skill was trained with. "
            "Drop the flag (the checkpoint's are kept), or pass --policy.normalization_stats=dataset to replace them"
        )
    if from_checkpoint and config.normalization_stats is NormalizationStats.DATASET:
        warnings.warn(
            f"the {config.base.type} base normalizes {features} with dataset statistics, and "
            "--policy.normalization_stats=dataset replaces the checkpoint's statistics with this dataset's: earlier "
            "skills then see differently scaled inputs/actions. The default (checkpoint) keeps one set for all skills",
            stacklevel=3,
        )
        _report(config, meta, found + mismatches(None, features), None, True)
        replaced = {"source": "dataset", "dataset": meta.repo_id, "root": str(meta.root), "replaced_checkpoint": True}
        return {**replaced, "features": features}
    if from_checkpoint:
        target = checkpoint_statistics(config.pretrained_path, getattr(config, "pretrained_revision", None))
        missing = [key for key in features if key not in target]
        if missing:
            raise ValueError(
                f"{config.pretrained_path} holds no normalization statistics for {missing} in its "
                "policy_preprocessor: it cannot keep them for this stage. Pass --policy.normalization_stats=dataset "
                "to use this dataset's"
            )
        while kept_origin and kept_origin.get("source") == "checkpoint":  # the plan behind a chain of kept stages
            kept_origin = kept_origin.get("origin")
        if kept_origin:
            kept_origin = {k: v for k, v in kept_origin.items() if k != "warnings"}
        record = {"source": "checkpoint", "origin": kept_origin, "features": features}
        against = f"the checkpoint {config.pretrained_path} (from {dataset_stats.origin_text(kept_origin)})"
    elif planned:
        target, record = _planned_statistics(config, meta)
        modes = config.normalization_mapping
        inputs = {**dict(config.input_features or {}), **dict(config.output_features or {})}
        dataset_stats.check_covers(
            target,
            {key: inputs[key] for key in features},
            {key: modes[inputs[key].type.value].value for key in features},
            f"--policy.{record['source']}",
        )
        record["features"] = features
        against = dataset_stats.origin_text(record)
    else:
        _report(config, meta, found + mismatches(None, features), None, False)
        return {"source": "dataset", "dataset": meta.repo_id, "root": str(meta.root), "features": features}
    found += mismatches(target, features)
    origin = record.get("origin") if from_checkpoint else None
    record["warnings"] = _report(config, meta, found, against, from_checkpoint, _first_dataset(origin))
    if meta.stats is None:
        meta.stats = {}
    for key in features:
        meta.stats[key] = dict(target[key])
    return record


def keep_checkpoint_statistics(config: OrthoSkillConfig, meta: Any) -> list[str]:
    """``meta.stats`` normalized as a stage started from ``config.pretrained_path`` normalizes them (its kept
    statistics, unchecked): the features replaced. For evaluation code that reads a later skill's data
    the way the checkpoint's policy was trained on it."""
    if not normalized_features(config) or config.normalization_stats is NormalizationStats.DATASET:
        return []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lenient = copy.copy(config)
        lenient.stats_check, lenient.stats_file, lenient.stats_datasets = StatsCheck.SKIP, None, None
        return settle_statistics(lenient, meta, from_checkpoint=True)["features"]


@dataclass
class GradientPassData:
    """Lazy access to a stage's dataset and preprocessor for the gradient passes."""

    config: OrthoSkillConfig
    meta: Any
    _dataset: LeRobotDataset | None = field(default=None, init=False, repr=False)
    _preprocessor: Any = field(default=None, init=False, repr=False)
    # batch number → the batch as read (collated, before the preprocessor), up to grad_cache_mb
    _read: dict[int, dict[str, Any]] = field(default_factory=dict, init=False, repr=False)
    _read_bytes: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        require_non_empty(self.meta)

    @property
    def dataset(self) -> LeRobotDataset:
        if self._dataset is None:
            self._dataset = LeRobotDataset(
                self.meta.repo_id,
                root=self.meta.root,
                revision=getattr(self.meta, "revision", None),
                delta_timestamps=resolve_delta_timestamps(self.config, self.meta),
                episodes=self.config.grad_episodes,
                # Image-only datasets decode nothing; naming a backend skips LeRobot's noisy torchcodec probe.
                video_backend=None if self.meta.video_keys else "pyav",
            )
        return self._dataset

    @property
    def preprocessor(self):
        if self._preprocessor is None:
            # the pipeline training uses (the base's saved one, custom steps included), not a default one rebuilt
            # from the base's config, which would drop e.g. a fixed embodiment normalization
            self._preprocessor = make_training_preprocessor(self.config, dataset_stats=self.meta.stats)
        return self._preprocessor

    def batch_indices(self) -> list[list[int]]:
        """The frames of every gradient batch (deterministic from ``grad_seed``)."""
        return gradient_batches(
            len(self.dataset),
            self.config.grad_batch_size,
            self.config.grad_seed,
            max_batches=self.config.grad_max_batches,
            fraction=self.config.grad_data_fraction,
        )

    def read(self, numbered: list[tuple[int, list[int]]]) -> Iterator[tuple[int, dict[str, Any]]]:
        """``(number, collated batch)`` for each ``(number, frames)``, in order: from the cache, else read —
        by dataloader workers when there are several batches to read and workers are configured."""
        missing = [(n, frames) for n, frames in numbered if n not in self._read]
        workers = self.config.grad_num_workers if len(missing) > 1 else 0
        if workers > 0:
            loader = torch.utils.data.DataLoader(
                self.dataset,
                batch_sampler=[frames for _, frames in missing],
                num_workers=min(workers, len(missing)),
                collate_fn=torch.utils.data.default_collate,
            )
            fresh = zip((n for n, _ in missing), loader, strict=True)
        else:
            fresh = ((n, torch.utils.data.default_collate([self.dataset[i] for i in frames])) for n, frames in missing)
        for number, _ in numbered:
            if number in self._read:
                yield number, self._read[number]
                continue
            got, batch = next(fresh)
            if got != number:  # DataLoader keeps batch order; this guards the invariant the RNG seeding relies on
                raise RuntimeError(f"gradient batches arrived out of order ({got} for {number})")
            self._remember(number, batch)
            yield number, batch

    def _remember(self, number: int, batch: dict[str, Any]) -> None:
        size = sum(v.numel() * v.element_size() for v in batch.values() if torch.is_tensor(v))
        if self._read_bytes + size <= self.config.grad_cache_mb * 2**20:
            self._read[number] = batch
            self._read_bytes += size

    def batches(self, *, shard: bool) -> _Batches:
        numbered = list(enumerate(self.batch_indices()))
        if shard:
            if len(numbered) < distributed.world_size():
                raise ValueError(
                    f"the gradient pass has {len(numbered)} batches for {distributed.world_size()} processes; raise "
                    "--policy.grad_max_batches or lower --policy.grad_batch_size"
                )
            numbered = distributed.shard(numbered)
        return _Batches(self, numbered)


@dataclass
class _Batches:
    """A sized iterable of preprocessed batches.

    The global RNG is seeded per batch (``grad_seed`` + the batch's number) right before it is
    yielded, so the flow-matching noise the loss draws for a batch is the same whichever rank or
    process count handles it: the pass is a function of data and seed only.
    """

    data: GradientPassData
    indices: list[tuple[int, list[int]]]

    def __len__(self) -> int:
        return len(self.indices)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        camera_keys = set(self.data.meta.camera_keys)
        for number, read in self.data.read(self.indices):
            batch = dict(read)  # the cached batch stays as read
            for key in camera_keys:  # as lerobot-train does before its preprocessor
                if key in batch and batch[key].dtype == torch.uint8:
                    batch[key] = batch[key].to(torch.float32) / 255.0
            batch = self.data.preprocessor(batch)
            torch.manual_seed(self.data.config.grad_seed + number)
            yield batch


class StageDivergedError(RuntimeError):
    """A stage's training diverged: it stops before the diverged step's update and save."""


@dataclass
class DivergenceGuard:
    """Stops a stage whose training diverges, before the diverged step reaches its weights or a checkpoint.

    ``observe`` sees each training loss before its backward pass. A NaN/inf loss stops the stage at once. So does a
    median of the last ``window`` losses (from 3 on) above ``factor`` × the first step's loss: the loss of the weights
    the stage started from, before any update (a median, so that one hard batch does not stop a healthy run).
    ``check_parameters`` runs after each optimizer step (``policy.update``, before ``lerobot-train`` saves): a step
    that left a trainable weight NaN/inf stops the stage too. Raising there ends ``lerobot-train`` with the error;
    the checkpoint the stage started from and those it saved earlier are untouched.
    """

    skill: str
    factor: float
    window: int
    lr: float
    level: float | None = None
    _recent: deque[float] = field(default_factory=deque, repr=False)

    @classmethod
    def of(cls, config: OrthoSkillConfig, skill: str) -> DivergenceGuard | None:
        if not config.divergence_factor:
            return None
        return cls(skill, config.divergence_factor, config.divergence_window, config.optimizer_lr)

    def _stop(self, step: int, what: str) -> None:
        raise StageDivergedError(
            f"skill {self.skill!r} diverged at step {step} of this run: {what}. The stage stopped before this "
            "step's update was saved: no checkpoint was written from here, and the checkpoint the stage started "
            "from (and any this run saved earlier) is intact. Lower the learning rate (--policy.optimizer_lr, now "
            f"{self.lr:g}, or --optimizer.lr) or --policy.optimizer_grad_clip_norm, check the dataset for NaN/inf "
            "values and its normalization (orthoskill info shows a checkpoint's), or set --policy.divergence_factor "
            "(0 turns this guard off)"
        )

    def observe(self, loss: torch.Tensor | float, step: int) -> None:
        value = float(loss.detach().float().mean()) if torch.is_tensor(loss) else float(loss)
        if not math.isfinite(value):
            self._stop(step, f"the training loss is {value}")
        if self.level is None:
            self.level = value
        self._recent.append(value)
        if len(self._recent) > self.window:
            self._recent.popleft()
        if len(self._recent) >= min(3, self.window):
            recent = median(self._recent)
            if recent > self.factor * self.level:
                self._stop(
                    step,
                    f"the median of its last {len(self._recent)} training losses is {recent:.4g}, "
                    f"{recent / self.level:.3g}× the first step's ({self.level:.4g}; the limit is {self.factor:g}×)",
                )

    def check_parameters(self, parameters: list[torch.Tensor], step: int) -> None:
        if parameters and not bool(torch.stack([p.detach().abs().amax().float() for p in parameters]).isfinite().all()):
            self._stop(step, "the optimizer step left trainable weights NaN/inf")
