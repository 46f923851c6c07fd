"""The data side of one continual stage: the skill's own dataset, read for the gradient passes.

Replay-free by construction: a stage only ever sees the dataset ``lerobot-train`` was given
(``make_policy`` hands its metadata to the policy); nothing of earlier skills' data is stored or read.
The dataset is opened with the same delta timestamps as training and batches go through the base's
own preprocessor (built from this dataset's stats, as ``lerobot-train`` builds the training one), so
the gradients ``G′`` / ``G_k`` are those of the training loss.

Which samples: ``grad_max_batches`` batches (or ``grad_data_fraction`` of the dataset) of
``grad_batch_size`` frames, drawn by a generator seeded with ``grad_seed`` — the same frames at
every save, whatever the training RNG did, with the same noise (seeded per batch). Under ``torch.distributed`` the pre-skill pass splits the
batches across ranks and the sums are all-reduced; the save-time pass runs on the saving rank alone
over all of them, so both passes see the same frames.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

from lerobot_orthoskill import distributed

from .configuration_orthoskill import OrthoSkillConfig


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


@dataclass
class StageData:
    """Lazy access to a stage's dataset and preprocessor for the gradient passes."""

    config: OrthoSkillConfig
    meta: Any
    _dataset: LeRobotDataset | None = field(default=None, init=False, repr=False)
    _preprocessor: Any = field(default=None, init=False, repr=False)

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
            base = self.config.require_base()
            self._preprocessor, _ = make_pre_post_processors(base, dataset_stats=self.meta.stats)
        return self._preprocessor

    def batch_indices(self) -> list[list[int]]:
        """The frames of every gradient batch (deterministic from ``grad_seed``)."""
        size = len(self.dataset)
        batch_size = max(1, min(self.config.grad_batch_size, size))
        available = size // batch_size
        count = available
        if self.config.grad_data_fraction is not None:
            count = min(count, max(1, math.ceil(self.config.grad_data_fraction * available)))
        if self.config.grad_max_batches is not None:
            count = min(count, self.config.grad_max_batches)
        order = torch.randperm(size, generator=torch.Generator().manual_seed(self.config.grad_seed)).tolist()
        return [order[i * batch_size : (i + 1) * batch_size] for i in range(count)]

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

    data: StageData
    indices: list[tuple[int, list[int]]]

    def __len__(self) -> int:
        return len(self.indices)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        dataset = self.data.dataset
        camera_keys = set(self.data.meta.camera_keys)
        for number, frames in self.indices:
            items = [dataset[i] for i in frames]
            batch = torch.utils.data.default_collate(items)
            for key in camera_keys:  # as lerobot-train does before its preprocessor
                if key in batch and batch[key].dtype == torch.uint8:
                    batch[key] = batch[key].to(torch.float32) / 255.0
            batch = self.data.preprocessor(batch)
            torch.manual_seed(self.data.config.grad_seed + number)
            yield batch
