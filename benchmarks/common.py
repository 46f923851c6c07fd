"""What the benchmark scripts share: the two X-VLA sizes they measure, interleaved timing and atomic file writes."""

from __future__ import annotations

import json
import statistics
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: The base the tests and the quick benchmark use (~0.39 M parameters), and a mid-size one (~14.4 M): an 8× wider
#: action head with 4 blocks and a wider Florence text side.
SIZES: dict[str, dict[str, Any]] = {"tiny": {}, "mid": {"hidden_size": 512, "depth": 4, "num_heads": 8}}


def size_overrides(size: str) -> dict[str, Any]:
    """The ``XVLAConfig`` fields of a size (:data:`SIZES`; mid also widens the Florence text side)."""
    from orthoskill_bench.fixtures.tiny_bases import tiny_florence_config

    overrides = dict(SIZES[size])
    if size == "mid":
        overrides["florence_config"] = tiny_florence_config(text_dim=256, vision_dim=64)
    return overrides


def build_xvla(size: str, workdir: Path, **config_overrides: Any):
    """A random-init LeRobot X-VLA of the given size (its tokenizer written under ``workdir``), in eval mode;
    ``config_overrides``: further ``XVLAConfig`` fields (e.g. ``dtype``)."""
    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla

    return build_tiny_xvla(workdir, seed=0, **(size_overrides(size) | config_overrides)).eval()


def start_stage(skill: str, meta, base: Path | None = None, previous: Path | None = None, **config):
    """The policy's real stage path in-process: the first skill from ``base`` (``config``: OrthoSkillConfig fields),
    a later one from the ``previous`` skill checkpoint, as ``lerobot-train --policy.path`` starts it."""
    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    if previous is None:
        return OrthoSkillPolicy(OrthoSkillConfig(base_path=str(base), skill=skill, **config), dataset_meta=meta)
    stage_config = OrthoSkillConfig.from_pretrained(previous)
    stage_config.skill = skill
    return OrthoSkillPolicy.from_pretrained(previous, config=stage_config, dataset_meta=meta, resume=False)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all: a temporary file beside it, renamed into place once
    complete (the plugin's :class:`~lerobot_orthoskill.files.AtomicFileGroup`), so an interrupted write leaves the
    previous file, or none, never half of one. Creates the parent folder."""
    from lerobot_orthoskill.files import AtomicFileGroup

    with AtomicFileGroup(path.parent) as files:
        files.write_bytes(path.name, data)


def atomic_write_text(path: Path, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"))


def output_to_log(log_dir: Path, kind: str) -> Path:
    """Send this process's stdout and stderr (file descriptors 1 and 2: Python's, C libraries' and LeRobot's
    progress bars and warnings alike) to ``<log_dir>/<kind>-<pid>.log``, so that a worker's third-party output stays
    out of the benchmark's own log; its errors still reach the parent through the future. Returns the log's path."""
    import os

    log_dir.mkdir(parents=True, exist_ok=True)
    path = log_dir / f"{kind}-{os.getpid()}.log"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    return path


def dump_json(path: Path, payload: Any, default: Callable[[Any], Any] | None = None) -> None:
    """Write ``payload`` as indented JSON to ``path``, atomically (``default``: as :func:`json.dumps`'s)."""
    atomic_write_text(path, json.dumps(payload, indent=2, default=default))


def write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` to ``path`` whole or not at all (:func:`dump_json`), and say where."""
    dump_json(path, payload)
    print(f"wrote {path}")


def interleaved_timings(
    calls: dict[str, Callable[[], float]], reps: int, warmup: int = 2, progress: str | None = None
) -> dict[str, list[float]]:
    """Seconds of each call, ``reps`` times after ``warmup`` untimed rounds; each ``calls[name]()`` returns its own
    seconds. The calls alternate which goes first, so neither always runs on the other's warm caches. ``progress``:
    a progress bar's label (none without one)."""
    from tqdm.auto import tqdm

    names = list(calls)
    times: dict[str, list[float]] = {name: [] for name in names}
    for rep in tqdm(range(warmup + reps), desc=progress, leave=False, disable=progress is None):
        for name in names if rep % 2 == 0 else names[::-1]:
            seconds = calls[name]()
            if rep >= warmup:
                times[name].append(seconds)
    return times


def paired_ratio(numerator: list[float], denominator: list[float]) -> float:
    """Median of the per-pair ratios: the machine's speed drifts by more than the effect (±20 % between minutes on
    the 2-core machine), and both calls of a pair ran under the same conditions."""
    return statistics.median(n / d for n, d in zip(numerator, denominator, strict=True))
