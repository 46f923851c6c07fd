"""One normalization for every skill of a policy: the check a new skill's dataset must pass against the statistics
a checkpoint keeps, and the statistics a first stage can plan for the skills still to come.

Why: a base that normalizes its state and actions with dataset statistics (SmolVLA, pi0, pi0.5) keeps the first
skill's statistics for every later skill (``--policy.normalization_stats=checkpoint``), so that no earlier skill
sees its inputs or actions rescaled. A later skill that moves a dimension the first one held still (its kept
std ~0) is then normalized by ~1e-8: its values become ~1e8 and training runs at a loss of ~1e15 without failing.
:func:`compare` finds such dimensions before anything trains; :func:`load_stats_file` and :func:`stats_of_datasets`
let the first stage take statistics that cover every planned skill instead.

The measure (documented in docs/usage.md, "Normalization across skills"): per dimension, how far the new dataset's
values lie outside the kept range, in kept standard deviations. The kept range is the kept ``[min, max]``, or
``mean ± 3·std`` for statistics that carry no min/max (a stats file of means and stds only). A dimension whose kept
std is ~0 (:data:`HELD_STILL`, relative to its magnitude) but whose values vary here, or which lies more than
``refuse_std`` outside, is refused; more than ``warn_std`` only warns.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: A kept std at most this (times max(1, |mean|)) means the earlier skills held the dimension still.
HELD_STILL = 1e-6
#: The half-width of the kept range, in kept stds, for statistics without min/max.
RANGE_STDS_WITHOUT_MIN_MAX = 3.0
#: The statistics each LeRobot normalization mode reads (lerobot/processor/normalize_processor.py).
STATS_OF_MODE = {
    "MEAN_STD": ("mean", "std"),
    "MIN_MAX": ("min", "max"),
    "QUANTILES": ("q01", "q99"),
    "QUANTILE10": ("q10", "q90"),
}
_SHOWN_DIMS = 6

Stats = Mapping[str, Mapping[str, Any]]


@dataclass
class Mismatch:
    """Dimensions of one feature whose new values the kept statistics cannot represent."""

    feature: str
    kind: str  # "held_still" | "outside" | "not_finite"
    refused: bool
    dims: list[int]
    kept_low: np.ndarray
    kept_high: np.ndarray
    new_low: np.ndarray
    new_high: np.ndarray
    excess_std: np.ndarray  # how far outside the kept range, in kept stds (inf where the kept std is 0)

    def describe(self, limit: float) -> str:
        dims = _dim_list(self.dims)
        shown = [
            f"dim {d}: kept [{_num(kl)}, {_num(kh)}], here [{_num(nl)}, {_num(nh)}]"
            for d, kl, kh, nl, nh in list(
                zip(self.dims, self.kept_low, self.kept_high, self.new_low, self.new_high, strict=True)
            )[:_SHOWN_DIMS]
        ]
        more = f"; and {len(self.dims) - _SHOWN_DIMS} more" if len(self.dims) > _SHOWN_DIMS else ""
        ranges = "; ".join(shown) + more
        if self.kind == "not_finite":
            here = "; ".join(
                f"dim {d}: [{_num(lo)}, {_num(hi)}]"
                for d, lo, hi in list(zip(self.dims, self.new_low, self.new_high, strict=True))[:_SHOWN_DIMS]
            )
            return f"{self.feature} dims {dims} hold NaN or inf in this dataset (its min/max {here}{more})"
        if self.kind == "held_still":
            return (
                f"{self.feature} dims {dims} were held still by the skills the statistics come from (std ~0) but "
                f"vary here ({ranges}): normalized with the kept statistics they become ~1e8 and training diverges"
            )
        worst = float(np.max(self.excess_std))
        return (
            f"{self.feature} dims {dims} lie up to {worst:.1f} kept std outside the kept range "
            f"({'limit' if self.refused else 'warning at'} {limit:g}; {ranges})"
        )


def _num(value: float) -> str:
    return f"{float(value) + 0.0:.4g}"  # + 0.0: no "-0"


def _dim_list(dims: Sequence[int]) -> str:
    """``[7, 8, 9, 12]`` as ``7-9, 12``."""
    runs: list[list[int]] = []
    for d in dims:
        if runs and d == runs[-1][-1] + 1:
            runs[-1].append(d)
        else:
            runs.append([d])
    return ", ".join(str(r[0]) if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs)


def _flat(stats: Mapping[str, Any], name: str) -> np.ndarray | None:
    value = stats.get(name)
    return None if value is None else np.asarray(value, dtype=np.float64).reshape(-1)


def kept_range(kept: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(low, high, std)`` of one feature's kept statistics (see the module docstring)."""
    mean, std = _flat(kept, "mean"), _flat(kept, "std")
    low, high = _flat(kept, "min"), _flat(kept, "max")
    if std is None:
        if low is None or high is None:
            raise ValueError("statistics need 'mean' and 'std', or 'min' and 'max'")
        std = (high - low) / (2 * RANGE_STDS_WITHOUT_MIN_MAX)
    if low is None or high is None:
        if mean is None:
            raise ValueError("statistics need 'mean' and 'std', or 'min' and 'max'")
        low, high = mean - RANGE_STDS_WITHOUT_MIN_MAX * std, mean + RANGE_STDS_WITHOUT_MIN_MAX * std
    return low, high, std


def compare(kept: Stats, new: Stats, features: Iterable[str], *, refuse_std: float, warn_std: float) -> list[Mismatch]:
    """Every feature's dimensions where ``new`` (a dataset's statistics) holds NaN/inf or falls outside what
    ``kept`` represents; ``kept`` None checks the NaN/inf alone (a first stage on its own dataset's statistics)."""
    found = []
    for feature in features:
        if feature not in new:
            continue
        new_low, new_high = _flat(new[feature], "min"), _flat(new[feature], "max")
        if new_low is None or new_high is None:
            raise ValueError(f"the dataset's statistics of {feature} lack 'min'/'max' (LeRobot writes both)")
        values = [new_low, new_high] + [v for name in ("mean", "std") if (v := _flat(new[feature], name)) is not None]
        finite = np.logical_and.reduce([np.isfinite(v) for v in values])
        if kept is None or feature not in kept:
            low, high, excess_std = new_low, new_high, np.zeros_like(new_low)
            masks = [("not_finite", ~finite, True)]
        else:
            low, high, std = kept_range(kept[feature])
            if new_low.shape != low.shape:
                raise ValueError(
                    f"{feature} has {new_low.size} dims in the dataset but {low.size} in the kept statistics"
                )
            scale = np.maximum(1.0, np.abs((low + high) / 2))
            still = std <= HELD_STILL * scale
            with np.errstate(invalid="ignore"):
                excess = np.nan_to_num(np.maximum.reduce([low - new_low, new_high - high, np.zeros_like(low)]))
                moves = (new_high - new_low > HELD_STILL * scale) | (excess > HELD_STILL * scale)
            excess_std = np.divide(excess, std, out=np.where(excess > 0, np.inf, 0.0), where=std > 0)
            moving = finite & ~still
            masks = [
                ("not_finite", ~finite, True),
                ("held_still", finite & still & moves, True),
                ("outside", moving & (excess_std > refuse_std), True),
                ("outside", moving & (excess_std > warn_std) & (excess_std <= refuse_std), False),
            ]
        for kind, mask, refused in masks:
            dims = np.flatnonzero(mask)
            if dims.size:
                found.append(
                    Mismatch(
                        feature,
                        kind,
                        refused,
                        dims.tolist(),
                        low[dims],
                        high[dims],
                        new_low[dims],
                        new_high[dims],
                        excess_std[dims],
                    )
                )
    return found


def origin_text(origin: Mapping[str, Any] | None) -> str:
    """Where a stage's normalization statistics came from, in words (its record, see ``stage.settle_statistics``)."""
    if not origin:
        return "the first skill's dataset (a checkpoint that predates the record)"
    source = origin.get("source")
    if source == "stats_file":
        return f"the statistics file {origin['path']}"
    if source == "stats_datasets":
        return f"the datasets {origin['datasets']} together"
    if source == "checkpoint":
        return origin_text(origin.get("origin"))
    if source == "none":
        return "no dataset statistics (the base normalizes no state or action with them)"
    if origin.get("replaced_checkpoint"):
        return f"the dataset {origin.get('dataset')!r} (it replaced the checkpoint's: normalization_stats=dataset)"
    return f"the dataset {origin.get('dataset')!r} of the first skill"


# ---------------------------------------------------------------------- planned statistics
def _as_numpy(stats: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, np.ndarray]]:
    def array(value: Any) -> np.ndarray:
        value = value.detach().cpu().numpy() if hasattr(value, "detach") else value
        return np.atleast_1d(np.asarray(value, dtype=np.float64))

    return {key: {name: array(value) for name, value in sub.items()} for key, sub in stats.items()}


def load_stats_file(path: str | Path) -> dict[str, dict[str, np.ndarray]]:
    """Statistics in LeRobot's layout (a dataset's ``meta/stats.json``: ``{feature: {stat: [values]}}``)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"--policy.stats_file={path} does not exist: pass a JSON file in LeRobot's stats layout"
        )
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--policy.stats_file={path} is not valid JSON ({err})") from err
    if not isinstance(raw, dict) or not all(isinstance(v, dict) for v in raw.values()):
        raise ValueError(
            f"--policy.stats_file={path} is not in LeRobot's stats layout: expected "
            '{"<feature>": {"mean": [...], "std": [...], ...}, ...} as in a dataset\'s meta/stats.json'
        )
    try:
        return _as_numpy(raw)
    except (TypeError, ValueError) as err:
        raise ValueError(f"--policy.stats_file={path} holds a value that is not a number list ({err})") from err


def dataset_metadata(entry: str, revision: str | None = None):
    """A dataset's LeRobot metadata: ``entry`` is a local dataset folder (with ``meta/info.json``) or a hub id."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    folder = Path(entry).expanduser()
    if (folder / "meta" / "info.json").is_file():
        return LeRobotDatasetMetadata(f"local/{folder.name}", root=folder)
    if folder.exists() or entry.startswith((".", "/", "~")):
        raise FileNotFoundError(
            f"--policy.stats_datasets: {entry} is not a LeRobot dataset folder (no meta/info.json); pass the "
            "dataset's root folder (what --dataset.root takes) or its hub repo id"
        )
    return LeRobotDatasetMetadata(entry, revision=revision)


def stats_of_datasets(
    entries: Sequence[str], features: Iterable[str], current: Any | None = None
) -> tuple[dict[str, dict[str, np.ndarray]], list[str]]:
    """The statistics of ``features`` over several datasets together (LeRobot's ``aggregate_stats``: counts weigh
    the means), the current stage's (``current``: its metadata) included once; and the datasets' roots."""
    from lerobot.datasets.compute_stats import aggregate_stats

    metas, roots = [], set()
    if current is not None:
        metas.append(current)
        roots.add(Path(current.root).resolve())
    for entry in entries:
        meta = dataset_metadata(entry)
        if Path(meta.root).resolve() in roots:
            continue
        roots.add(Path(meta.root).resolve())
        metas.append(meta)
    missing = [str(meta.root) for meta in metas if not meta.stats]
    if missing:
        raise ValueError(f"--policy.stats_datasets: {missing} hold no meta/stats.json; compute the datasets' stats")
    features = list(features)
    for meta in metas:
        absent = [key for key in features if key not in meta.stats]
        if absent:
            raise ValueError(f"--policy.stats_datasets: {meta.root} has no statistics of {absent}")
    stats = aggregate_stats([_as_numpy({key: meta.stats[key] for key in features}) for meta in metas])
    return _as_numpy(stats), [str(meta.root) for meta in metas]


def check_covers(stats: Stats, features: Mapping[str, Any], modes: Mapping[str, str], source: str) -> None:
    """``stats`` hold what each normalized feature's mode reads, with the feature's number of values."""
    problems = []
    for key, feature in features.items():
        mode = modes[key]
        needed = STATS_OF_MODE.get(mode, ())
        if key not in stats:
            problems.append(f"{key} is missing")
            continue
        absent = [name for name in needed if name not in stats[key]]
        if absent:
            problems.append(f"{key} lacks {absent} ({mode} normalization reads {list(needed)})")
            continue
        size = int(np.prod(feature.shape)) if feature.shape else 1
        for name in needed:
            got = np.asarray(stats[key][name]).size
            # visual statistics are per channel, others per value
            if got not in (size, feature.shape[0] if feature.shape else 1):
                problems.append(f"{key}.{name} has {got} values for a feature of shape {tuple(feature.shape)}")
            elif not np.all(np.isfinite(np.asarray(stats[key][name], dtype=np.float64))):
                problems.append(f"{key}.{name} holds NaN or inf")
    if problems:
        raise ValueError(
            f"{source} cannot normalize this policy: " + "; ".join(problems) + ". Give statistics in LeRobot's "
            "layout for every feature the base normalizes, e.g. a dataset's meta/stats.json"
        )


def summary(stats: Stats, features: Iterable[str]) -> dict[str, dict[str, Any]]:
    """Per feature: its size, the ranges of its mean and std, and the dimensions held still (for ``info``)."""
    rows = {}
    for key in features:
        if key not in stats:
            continue
        low, high, std = kept_range(stats[key])
        mean = _flat(stats[key], "mean")
        centre = (low + high) / 2 if mean is None else mean
        still = np.flatnonzero(std <= HELD_STILL * np.maximum(1.0, np.abs(centre)))
        rows[key] = {
            "dims": int(std.size),
            "mean": [float(centre.min()), float(centre.max())],
            "std": [float(std.min()), float(std.max())],
            "held_still": _dim_list(still.tolist()) if still.size else "",
        }
    return rows
