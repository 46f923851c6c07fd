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

import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_orthoskill import distributed
from lerobot_orthoskill.gradients import gradient_batches

from .configuration_orthoskill import NormalizationStats, OrthoSkillConfig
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


def keep_checkpoint_statistics(config: OrthoSkillConfig, meta: Any) -> list[str]:
    """A later stage of a base that normalizes with dataset statistics: give the stage the checkpoint's.

    ``lerobot-train`` hands ``make_policy`` the dataset's metadata and then builds the stage's processors from
    ``dataset.meta.stats`` (the same object), replacing the checkpoint's statistics with this dataset's: every earlier
    skill would then see its state and actions scaled differently than it was trained with. With
    ``normalization_stats=checkpoint`` the normalized features' entries of ``meta.stats`` become the checkpoint's, so
    the stage's processors, its gradient passes and its checkpoint keep one scaling for all skills. Returns the
    features changed (none for an IDENTITY base)."""
    features = normalized_features(config)
    if not features:
        return []
    if config.normalization_stats is NormalizationStats.DATASET:
        warnings.warn(
            f"the {config.base.type} base normalizes {features} with dataset statistics, and "
            "--policy.normalization_stats=dataset replaces the checkpoint's statistics with this dataset's: earlier "
            "skills then see differently scaled inputs/actions. The default (checkpoint) keeps one set for all skills",
            stacklevel=3,
        )
        return []
    saved = checkpoint_statistics(config.pretrained_path, getattr(config, "pretrained_revision", None))
    missing = [key for key in features if key not in saved]
    if missing:
        raise ValueError(
            f"{config.pretrained_path} holds no normalization statistics for {missing} in its policy_preprocessor: "
            "it cannot keep them for this stage. Pass --policy.normalization_stats=dataset to use this dataset's"
        )
    if meta.stats is None:
        meta.stats = {}
    for key in features:
        meta.stats[key] = saved[key]
    return features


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
