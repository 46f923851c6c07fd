"""The benchmark's demonstrations: recorded once per data config by the scripted experts, then reused.

Layout under ``<workdir>/data/<hash>/``: ``<skill>/train`` and ``<skill>/heldout`` (LeRobotDataset v3, split
with LeRobot's ``split_dataset`` from one recording, so held-out demos are other seeds of the same expert) and
``joint`` (all skills' training demos, LeRobot's ``merge_datasets``); the warm-up tasks' demos are under
``<workdir>/data/warmup_<hash>/``, keyed by their own settings.
Each dataset is built in a temporary folder and renamed into place, so an interrupted run never leaves a
half-written dataset that a later run would trust.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

from lerobot_orthoskill_envs.spec import ObsType

from .config import BenchConfig, config_hash, data_key, warmup_data_key
from .keys import recorded_sources, sources, write_fingerprint

logger = logging.getLogger(__name__)

#: The recorder stores the cameras as images, which no video decoder reads: naming a backend keeps LeRobot from
#: probing torchcodec (a traceback per process where FFmpeg's libraries are missing).
IMAGE_DATASET_BACKEND = "pyav"
#: The warm-up demos' seeds start here (the skills' at the run's seed): no warm-up episode repeats a skill's scene.
WARMUP_SEED_OFFSET = 50_000


@dataclass
class BenchData:
    root: Path  # the skills' demos (and their joint set)
    warmup_root: Path  # the warm-up demos

    def train(self, skill: str) -> tuple[str, Path]:
        return f"orthoskill/{skill}_train", self.root / skill / "train"

    def heldout(self, skill: str) -> tuple[str, Path]:
        return f"orthoskill/{skill}_heldout", self.root / skill / "heldout"

    @property
    def warmup(self) -> tuple[str, Path]:
        return "orthoskill/warmup", self.warmup_root

    @property
    def joint(self) -> tuple[str, Path]:
        return "orthoskill/joint", self.root / "joint"


def _fresh(path: Path) -> Path:
    partial = path.with_name(f".{path.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    return partial


def _record_skill(
    folder: Path,
    skill: str,
    episodes: int,
    heldout: int,
    image_size: int,
    seed: int,
    obs_type: ObsType,
    spread: float,
    action_noise: float = 0.0,
) -> None:
    """Record one skill's demos and split them into ``train`` / ``heldout`` (run in a worker process)."""
    from lerobot.datasets.dataset_tools import split_dataset

    from lerobot_orthoskill_envs.record import record_dataset

    partial = _fresh(folder)
    recorded = record_dataset(
        partial / "all",
        f"orthoskill/{skill}",
        [skill],
        episodes + heldout,
        image_size,
        seed,
        obs_type=obs_type,
        progress=False,
        spread=spread,
        action_noise=action_noise,
    )
    split_dataset(
        recorded,
        {"train": list(range(episodes)), "heldout": list(range(episodes, episodes + heldout))},
        output_dir=partial,
    )
    shutil.rmtree(partial / "all")
    for split in ("train", "heldout"):
        write_fingerprint(partial / split, sources("envs"))
    shutil.rmtree(folder, ignore_errors=True)
    partial.rename(folder)


def _record_warmup(
    root: Path, repo_id: str, tasks: list[str], episodes: int, image_size: int, seed: int, obs_type: ObsType
) -> None:
    from lerobot_orthoskill_envs.record import record_dataset

    partial = _fresh(root)
    record_dataset(partial, repo_id, tasks, episodes, image_size, seed, obs_type=obs_type, progress=False)
    write_fingerprint(partial, sources("envs"))
    shutil.rmtree(root, ignore_errors=True)
    partial.rename(root)


def _recording_worker(log_dir: Path) -> None:
    """A recording worker: one torch thread (the experts' physics, rendering and writing are single-threaded), its
    output to a log under the workdir."""
    import torch

    from .common import output_to_log

    output_to_log(log_dir, "record")
    torch.set_num_threads(1)


def bench_data(cfg: BenchConfig) -> BenchData:
    """Where the demos of ``cfg`` live (recorded or not)."""
    return BenchData(
        cfg.workdir / "data" / config_hash(data_key(cfg)),
        cfg.workdir / "data" / f"warmup_{config_hash(warmup_data_key(cfg))}",
    )


def prepare_data(cfg: BenchConfig, progress: bool = True, part: str = "all", workers: int | None = None) -> BenchData:
    """Record what is missing of ``part`` ("warmup", "skills" or "all"), ``workers`` (default ``cfg.jobs``)
    datasets at a time, one process and one thread each (the experts' physics, rendering and image writing are
    single-threaded); then merge the skills' joint set."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from tqdm.auto import tqdm

    if part not in ("warmup", "skills", "all"):
        raise ValueError(f"part must be warmup, skills or all, got {part!r}")
    data = bench_data(cfg)
    data.root.mkdir(parents=True, exist_ok=True)
    obs_type = cfg.recorded_obs_type
    work = []
    if part != "warmup":
        work += [
            (
                _record_skill,
                (
                    data.root / s,
                    s,
                    cfg.episodes,
                    cfg.heldout_episodes,
                    cfg.image_size,
                    cfg.seed,
                    obs_type,
                    cfg.spread,
                    cfg.action_noise,
                ),
            )
            for s in cfg.skills
            if not (_current(data.root / s / "train") and _current(data.root / s / "heldout"))
        ]
    repo_id, root = data.warmup
    if part != "skills" and not _current(root):
        work.append(
            (
                _record_warmup,
                (
                    root,
                    repo_id,
                    list(cfg.warmup_tasks),
                    cfg.warmup_episodes,
                    cfg.image_size,
                    cfg.seed + WARMUP_SEED_OFFSET,
                    obs_type,
                ),
            )
        )
    if work:
        workers = max(1, min(workers or cfg.jobs, len(work)))
        with ProcessPoolExecutor(
            workers, mp_context=get_context("spawn"), initializer=_recording_worker, initargs=(cfg.workdir / "logs",)
        ) as pool:
            futures = [pool.submit(fn, *args) for fn, args in work]
            for future in tqdm(futures, desc=f"recording demos ({part})", disable=not progress):
                future.result()
    repo_id, root = data.joint
    rerecorded = any(fn is _record_skill for fn, _ in work)
    if part != "warmup" and (rerecorded or not _current(root)):
        parts = [data.train(s) for s in sorted(cfg.skills)]
        with ProcessPoolExecutor(
            1, mp_context=get_context("spawn"), initializer=_recording_worker, initargs=(cfg.workdir / "logs",)
        ) as pool:  # (LeRobot's merge prints a bar per file: in a worker, it goes to the log)
            pool.submit(_merge_joint, root, repo_id, parts).result()
    return data


def _merge_joint(root: Path, repo_id: str, parts: list[tuple[str, Path]]) -> None:
    """The skills' training demos as one dataset (LeRobot's ``merge_datasets``), for the joint ceiling."""
    from lerobot.datasets.dataset_tools import merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    partial = _fresh(root)
    datasets = [LeRobotDataset(r, root=p, video_backend=IMAGE_DATASET_BACKEND) for r, p in parts]
    merge_datasets(datasets, repo_id, output_dir=partial)
    write_fingerprint(partial, sources("envs"))
    shutil.rmtree(root, ignore_errors=True)
    partial.rename(root)


def _current(root: Path) -> bool:
    """Whether the dataset at ``root`` exists and was recorded by the envs installed now (else it is recorded
    again, saying why: a changed expert or task changes the demos without changing the settings' key)."""
    if not (root / "meta" / "info.json").exists():
        return False
    recorded = recorded_sources(root)
    if recorded != sources("envs"):
        logger.warning(
            "orthoskill-bench: the demos at %s are recorded again: %s",
            root,
            "they hold no record of the envs that made them" if recorded is None else "the envs' sources changed",
        )
        return False
    return True
