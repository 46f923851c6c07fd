"""What each cached result of a benchmark run depends on: content digests of its inputs and of the code it runs.

A stage's key (:func:`stage_key`) holds its ``lerobot-train`` arguments (steps, lr, recipe, device, dataset path and
starting checkpoint path), the thread count, the regularizer settings, and the *content* of what those paths name:
the weights it starts from (so the ordering prefix and every earlier stage's settings reach it) and the demos it
reads; and the sources of the packages it runs. An evaluation's key (:func:`eval_key`) holds the evaluation
settings, the evaluated weights and the sources. On reuse the stored key is compared with the one this run
computes, and a difference reruns the piece, naming the fields that changed (:func:`changed_fields`).

Sources are digested per package (:func:`source_digest`): the core (``lerobot_orthoskill``), the plugin
(``lerobot_policy_orthoskill``) and the envs (``lerobot_orthoskill_envs``). An orthoskill stage depends on the core
and the plugin; a peft or joint stage on neither (LeRobot runs them); the demos on the envs (through their content);
a simulated evaluation on the envs, and on the core and plugin when it loads an orthoskill checkpoint.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import json
from pathlib import Path
from typing import Any

#: The installed packages whose sources key the results, by the short name the keys use.
PACKAGES = {"core": "lerobot_orthoskill", "plugin": "lerobot_policy_orthoskill", "envs": "lerobot_orthoskill_envs"}
#: The files of a package that change what it computes (code and the MJCF / statistics assets).
SOURCE_SUFFIXES = (".py", ".xml", ".json")
#: The arguments whose value is a checkpoint folder or dataset folder: keyed by content, not by path.
CHECKPOINT_ARGS = ("--policy.path=", "--policy.base_path=")
DATASET_ARGS = ("--dataset.root=",)
#: Where a recorded dataset keeps its demos' fingerprint (written once, at recording).
FINGERPRINT_FILE = "orthoskill_fingerprint.json"
#: The columns a demos fingerprint covers (not the images: rendering may differ between machines, and what the
#: experts did is in the states and actions).
DEMO_COLUMNS = ("episode_index", "frame_index", "task_index", "observation.state", "action")


def _hash(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()


@functools.cache
def source_digest(package: str) -> str:
    """sha256 of a package's installed sources (:data:`SOURCE_SUFFIXES`), by relative path and content."""
    spec = importlib.util.find_spec(PACKAGES.get(package, package))
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(f"the package {package!r} is not installed")
    digest = hashlib.sha256()
    for location in spec.submodule_search_locations:
        root = Path(location)
        for path in sorted(p for p in root.rglob("*") if p.suffix in SOURCE_SUFFIXES and "__pycache__" not in p.parts):
            digest.update(path.relative_to(root).as_posix().encode() + b"\0")
            digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()[:16]


def sources(*packages: str) -> dict[str, str]:
    return {name: source_digest(name) for name in packages}


def checkpoint_digest(folder: Path) -> str:
    """sha256 of a policy folder's tensors (every ``*.safetensors``: weights, adapter state, processor state) and its
    ``config.json``: what a load of it reads."""
    folder = Path(folder)
    files = sorted([*folder.glob("*.safetensors"), *folder.glob("config.json"), *folder.glob("adapter_config.json")])
    if not files:
        raise FileNotFoundError(f"no policy files under {folder}")
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.name.encode() + b"\0")
        digest.update(hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()[:16]


def demos_fingerprint(root: Path) -> dict[str, Any]:
    """What the demos at ``root`` hold (a LeRobotDataset v3): episode, frame and task indices, states, actions and
    the task strings, hashed; images left out."""
    import numpy as np

    arrays, tasks = demos = demo_arrays(root)
    digest = hashlib.sha256()
    for name in DEMO_COLUMNS:
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(arrays[name]).tobytes())
    digest.update(json.dumps(tasks).encode())
    return {"sha256": digest.hexdigest(), **demos_summary(demos)}


def demos_summary(demos: tuple[dict[str, Any], list[str]]) -> dict[str, Any]:
    """Episodes, frames and tasks of :func:`demo_arrays`' output."""
    arrays, tasks = demos
    episodes = len(set(arrays["episode_index"].tolist()))
    return {"episodes": episodes, "frames": int(arrays["episode_index"].shape[0]), "tasks": tasks}


def demo_arrays(root: Path) -> tuple[dict[str, Any], list[str]]:
    """(the :data:`DEMO_COLUMNS` of every frame as numpy arrays, the task strings by task index) of a dataset."""
    import numpy as np
    import pyarrow.parquet as pq

    columns: dict[str, list] = {name: [] for name in DEMO_COLUMNS}
    for path in sorted((Path(root) / "data").rglob("*.parquet")):
        table = pq.read_table(path, columns=list(DEMO_COLUMNS))
        for name in DEMO_COLUMNS:
            column = table.column(name).to_numpy(zero_copy_only=False)
            columns[name].append(np.stack(column) if column.dtype == object else column)
    arrays = {name: np.concatenate(parts) if parts else np.zeros(0) for name, parts in columns.items()}
    table = pq.read_table(Path(root) / "meta" / "tasks.parquet").to_pydict()
    tasks = [task for _, task in sorted(zip(table["task_index"], table["task"], strict=True))]
    return arrays, tasks


def dataset_digest(root: Path) -> str:
    """The demos' fingerprint sha256, read from :data:`FINGERPRINT_FILE` beside their metadata (written at
    recording), else computed."""
    stored = Path(root) / "meta" / FINGERPRINT_FILE
    if stored.exists():
        return json.loads(stored.read_text())["sha256"]
    return demos_fingerprint(root)["sha256"]


def write_fingerprint(root: Path, recorded_with: dict[str, str]) -> dict[str, Any]:
    """Store the demos' fingerprint and the sources that recorded them in the dataset's ``meta/``."""
    from .common import dump_json

    record = {**demos_fingerprint(root), "sources": recorded_with}
    dump_json(Path(root) / "meta" / FINGERPRINT_FILE, record)
    return record


def recorded_sources(root: Path) -> dict[str, str] | None:
    stored = Path(root) / "meta" / FINGERPRINT_FILE
    return json.loads(stored.read_text()).get("sources") if stored.exists() else None


def _content_of_args(args: list[str]) -> dict[str, str]:
    content = {}
    for arg in args:
        for prefix in CHECKPOINT_ARGS:
            if arg.startswith(prefix):
                content[prefix.strip("-=")] = checkpoint_digest(Path(arg[len(prefix) :]))
        for prefix in DATASET_ARGS:
            if arg.startswith(prefix):
                content[prefix.strip("-=")] = dataset_digest(Path(arg[len(prefix) :]))
    return content


def stage_key(
    args: list[str], threads: int | None, extra_env: dict[str, str] | None, packages: tuple[str, ...]
) -> dict[str, Any]:
    """A ``lerobot-train`` stage's key: its arguments and environment, the content of the checkpoint and dataset
    they name (and of a regularizer state file), the threads and the sources of ``packages``."""
    env = dict(extra_env or {})
    state_files = {k: v for k, v in env.items() if v and k.endswith("_STATE")}
    return {
        "v": 1,
        "args": list(args),
        "env": env,
        "threads": threads,
        "inputs": {
            **_content_of_args(args),
            **{k: hashlib.sha256(Path(v).read_bytes()).hexdigest()[:16] for k, v in state_files.items()},
        },
        "sources": sources(*packages),
    }


def key_hash(key: dict[str, Any]) -> str:
    return _hash(key)[:16]


def changed_fields(stored: dict[str, Any] | None, current: dict[str, Any], prefix: str = "") -> list[str]:
    """The dotted names of the fields where ``stored`` and ``current`` differ (``stored`` None: a result cached
    without a key, all of it)."""
    if not isinstance(stored, dict):
        return [prefix or "key (none stored)"]
    changed = []
    for name in sorted(set(stored) | set(current)):
        a, b = stored.get(name), current.get(name)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            changed += changed_fields(a, b, f"{prefix}{name}.")
        else:
            changed.append(f"{prefix}{name}")
    return changed
