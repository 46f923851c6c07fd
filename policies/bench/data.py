"""The benchmark's demonstrations: recorded once per data config by the scripted experts, then reused.

Layout under ``<workdir>/data/<hash>/``: ``<skill>/train`` and ``<skill>/heldout`` (LeRobotDataset v3, split
with LeRobot's ``split_dataset`` from one recording, so held-out demos are other seeds of the same expert),
``warmup`` (the warm-up tasks) and ``joint`` (all skills' training demos, LeRobot's ``merge_datasets``).
Each dataset is built in a temporary folder and renamed into place, so an interrupted run never leaves a
half-written dataset that a later run would trust.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

from lerobot_orthoskill_envs.tasks import WARMUP_TASKS

from .config import BenchConfig, config_hash, data_key


@dataclass
class BenchData:
    root: Path

    def train(self, skill: str) -> tuple[str, Path]:
        return f"orthoskill/{skill}_train", self.root / skill / "train"

    def heldout(self, skill: str) -> tuple[str, Path]:
        return f"orthoskill/{skill}_heldout", self.root / skill / "heldout"

    @property
    def warmup(self) -> tuple[str, Path]:
        return "orthoskill/warmup", self.root / "warmup"

    @property
    def joint(self) -> tuple[str, Path]:
        return "orthoskill/joint", self.root / "joint"


def _fresh(path: Path) -> Path:
    partial = path.with_name(f".{path.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    return partial


def prepare_data(cfg: BenchConfig, progress: bool = True) -> BenchData:
    from lerobot.datasets.dataset_tools import merge_datasets, split_dataset
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot_orthoskill_envs.record import record_dataset

    data = BenchData(cfg.workdir / "data" / config_hash(data_key(cfg)))
    data.root.mkdir(parents=True, exist_ok=True)
    obs_type = "pixels_agent_pos_objects" if cfg.obs_type == "pixels_agent_pos_objects" else "pixels_agent_pos_env_state"
    for skill in cfg.skills:
        folder = data.root / skill
        if (folder / "train").exists() and (folder / "heldout").exists():
            continue
        partial = _fresh(folder)
        recorded = record_dataset(partial / "all", f"orthoskill/{skill}", [skill], cfg.episodes + cfg.heldout_episodes,
                                  cfg.image_size, cfg.seed, obs_type=obs_type, progress=progress)  # fmt: skip
        split_dataset(recorded, {"train": list(range(cfg.episodes)),
                                 "heldout": list(range(cfg.episodes, cfg.episodes + cfg.heldout_episodes))},
                      output_dir=partial)  # fmt: skip
        shutil.rmtree(partial / "all")
        shutil.rmtree(folder, ignore_errors=True)
        partial.rename(folder)
    repo_id, root = data.warmup
    if not root.exists():
        partial = _fresh(root)
        record_dataset(partial, repo_id, list(WARMUP_TASKS), cfg.warmup_episodes, cfg.image_size, cfg.seed + 50_000,
                       obs_type=obs_type, progress=progress)  # fmt: skip
        partial.rename(root)
    repo_id, root = data.joint
    if not root.exists():
        partial = _fresh(root)
        parts = [LeRobotDataset(r, root=p) for r, p in (data.train(s) for s in sorted(cfg.skills))]
        merge_datasets(parts, repo_id, output_dir=partial)
        partial.rename(root)
    return data

