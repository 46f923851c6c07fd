"""Committed warm bases: a cold ``orthoskill-bench`` run installs the warmed-up X-VLA instead of training it.

:func:`~orthoskill_bench.run.prepare_base` builds a random-init tiny X-VLA and warms it up with plain
``lerobot-train`` (the recipe's ``train_seconds`` say how long). The result depends on the settings in
:func:`~orthoskill_bench.config.base_key` only, so a copy of it is committed under
``benchmarks/warm_bases/<config_hash(base_key(cfg))>/``::

    recipe.json           the base_key payload and its hash, the command and lerobot-train arguments that made it,
                          the preset, versions, the commit it was exported from (never with uncommitted
                          changes), training seconds, a summary of the warm-up demos, the sha256 of every file below
    pretrained_model/     the checkpoint: model.safetensors, config.json, the pre/post processors' json and
                          safetensors (no train_config.json: only --resume reads it)
    tokenizer/            the word-level tokenizer the checkpoint reads
    demos/warmup.safetensors  the warm-up demos it was trained on: indices, states, actions (task strings in its
                          metadata), what the install compares this checkout's recording with

Paths under the exporting workdir's base folder in the json files are written as ``<warm-base-folder>`` and
rewritten to this workdir's base folder on install, so the copy is relocatable and the installed json files are
byte for byte what a training in this workdir writes.

:func:`install` materializes it in the layout a trained base has (``warmup/run/checkpoints/last/pretrained_model``,
``tokenizer/``) with a ``warmup/stage.json`` that names the committed base, so ``train_stage`` finds the stage done.
It installs nothing when: no copy exists for this base_key's hash (a changed setting: the base trains as before);
the copy fails its checks (a file's sha256, a missing file, a recipe for another key), with a warning, and the base
trains as before — a committed base is a cache, and a cache that cannot be trusted costs minutes, never a wrong or
failed run; or the warm-up demos recorded here are not those it was trained on (other tasks, episodes or frames, or
a state or action more than :data:`DEMO_TOLERANCE` away: the warm-up tasks or experts changed without changing
base_key), with a warning, likewise. The tolerance lets float differences between machines and MuJoCo versions
pass: a bit-for-bit fingerprint failed every install once MuJoCo moved from 4.1 to 4.2.

    python -m orthoskill_bench.warm_base --preset=quick        # train (or reuse) that preset's base, export it
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path
from typing import Any

from .config import BenchConfig, base_key, config_hash, preset_class
from .data import BenchData, bench_data
from .keys import demo_arrays, demos_summary
from .train import last_checkpoint

logger = logging.getLogger(__name__)

#: Where the committed bases live (the package's ``warm_bases/``; tests point it elsewhere).
COMMITTED_DIR = Path(__file__).resolve().parent / "warm_bases"
#: Stands for the workdir's base folder (``<workdir>/base/<hash>``) in the committed json files.
PLACEHOLDER = "<warm-base-folder>"
FORMAT = 2  # 2: the warm-up demos stored beside the base (1: a fingerprint only)
RECIPE = "recipe.json"
MODEL_DIR = "pretrained_model"
TOKENIZER_DIR = "tokenizer"
#: The json files of the checkpoint whose paths are rewritten (config.json: pretrained_path and tokenizer_name;
#: the preprocessor: its tokenizer step's tokenizer_name).
RELOCATED = ("config.json", "policy_preprocessor.json", "policy_postprocessor.json")
PROCESSORS = ("policy_preprocessor.json", "policy_postprocessor.json")
DEMOS_DIR = "demos"
#: The warm-up demos the base was trained on, as the install compares them (states, actions, indices, tasks).
DEMOS_FILE = f"{DEMOS_DIR}/warmup.safetensors"
#: How far a state or action of the demos recorded here may lie from the committed ones (absolute, in their units:
#: metres, radians, normalized gripper). Recordings of one commit on MuJoCo 4.1 and 4.2 differ by at most 6e-8 in
#: the states and not at all in the actions; a moved target or a changed expert moves them by millimetres.
DEMO_TOLERANCE = 1e-4


class WarmBaseError(RuntimeError):
    pass


def recipe_hash(cfg: BenchConfig) -> str:
    return config_hash(base_key(cfg))


def base_folder(cfg: BenchConfig) -> Path:
    """Where :func:`~orthoskill_bench.run.prepare_base` keeps this cfg's base."""
    return cfg.workdir / "base" / recipe_hash(cfg)


def committed_folder(cfg: BenchConfig) -> Path:
    return COMMITTED_DIR / recipe_hash(cfg)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _json_payload(payload: Any) -> Any:
    """``payload`` as it reads back from JSON (enums and paths as strings, tuples as lists)."""
    return json.loads(json.dumps(payload, sort_keys=True, default=str))


def _escaped(text: str) -> str:
    """``text`` as it appears inside a JSON string."""
    return json.dumps(text)[1:-1]


def _strings(node: Any):
    if isinstance(node, str):
        yield node
    elif isinstance(node, dict):
        for value in node.values():
            yield from _strings(value)
    elif isinstance(node, list):
        for value in node:
            yield from _strings(value)


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version(), "machine": platform.machine()}
    for name in ("lerobot", "torch", "transformers", "tokenizers", "safetensors", "mujoco", "numpy"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[name] = metadata.version(name)
    return versions


def git_state() -> dict[str, Any] | None:
    """The checkout's commit and whether the code the base depends on had uncommitted changes (None: no git)."""
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        status = subprocess.run(
            ["git", "status", "--porcelain", "--", "envs", "benchmarks", "policies", "lerobot_orthoskill"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    return {"commit": head.stdout.strip(), "uncommitted_changes": bool(status.stdout.strip())}


# ---------------------------------------------------------------------- export
def _checkpoint_files(checkpoint: Path) -> list[str]:
    """The files that load the checkpoint: weights, config and the processors with their state files."""
    names = ["config.json", "model.safetensors", *PROCESSORS]
    for processor in PROCESSORS:
        steps = json.loads((checkpoint / processor).read_text())["steps"]
        names += [step["state_file"] for step in steps if step.get("state_file")]
    missing = [n for n in names if not (checkpoint / n).is_file()]
    if missing:
        raise WarmBaseError(f"the checkpoint {checkpoint} lacks {missing}")
    return names


def export(
    cfg: BenchConfig,
    command: str | None = None,
    data: BenchData | None = None,
    committed_dir: Path | None = None,
    verify: bool = True,
    require_committed_code: bool = True,
) -> Path:
    """Copy this cfg's trained base (``prepare_base`` ran) into ``committed_dir`` (default :data:`COMMITTED_DIR`)
    as ``<hash>/``, replacing an earlier copy of that hash; returns the folder. ``command``: what made it (for
    recipe.json); ``data``: where the warm-up demos are (default: this workdir's); ``verify``: install the copy
    in a temporary folder and check that it loads to the same weights; ``require_committed_code``: refuse a checkout
    with uncommitted changes to the code the base depends on."""
    key = base_key(cfg)
    digest = config_hash(key)
    folder = base_folder(cfg)
    git = git_state()
    if require_committed_code and (git is None or git["uncommitted_changes"]):
        raise WarmBaseError(
            "the warm base is exported from committed code only (a copy made by uncommitted code cannot be told "
            f"from the commit it names): {'no git checkout here' if git is None else 'the checkout has changes'} "
            "under envs/, benchmarks/, policies/ or lerobot_orthoskill/; commit them (or stash them) and export again"
        )
    marker = folder / "warmup" / "stage.json"
    if not marker.exists():
        raise WarmBaseError(f"no trained base at {folder} (no {marker}): run prepare_base first")
    record = json.loads(marker.read_text())
    if record.get("committed_base"):
        raise WarmBaseError(
            f"the base at {folder} was installed from a committed copy, not trained here: train it "
            "(--use_committed_base=false, or python -m orthoskill_bench.warm_base, which does) and export that"
        )
    checkpoint = Path(record["checkpoint"])
    step_dir = checkpoint.parent.resolve().name  # checkpoints/last -> checkpoints/<step>, as lerobot-train links it
    demos = (data or bench_data(cfg)).warmup_root
    if not (demos / "meta" / "info.json").exists() or f"--dataset.root={demos}" not in record["args"]:
        raise WarmBaseError(f"the warm-up demos the base was trained on are not at {demos}")
    config = json.loads((checkpoint / "config.json").read_text())
    tokenizer = Path(config["tokenizer_name"])
    if tokenizer != folder / TOKENIZER_DIR:
        raise WarmBaseError(f"the checkpoint's tokenizer {tokenizer} is not the base folder's {folder / TOKENIZER_DIR}")

    target_root = COMMITTED_DIR if committed_dir is None else Path(committed_dir)
    target = target_root / digest
    partial = target_root / f".{digest}.partial"
    shutil.rmtree(partial, ignore_errors=True)
    (partial / MODEL_DIR).mkdir(parents=True)
    (partial / TOKENIZER_DIR).mkdir()
    files: dict[str, str] = {}
    for name in _checkpoint_files(checkpoint):
        data_bytes = (checkpoint / name).read_bytes()
        if name in RELOCATED:
            text = data_bytes.decode("utf-8").replace(_escaped(str(folder)), PLACEHOLDER)
            left = [s for s in _strings(json.loads(text)) if str(cfg.workdir) in s or str(folder) in s]
            if left:
                raise WarmBaseError(f"{name} still holds paths of this workdir after relocation: {left}")
            data_bytes = text.encode("utf-8")
        (partial / MODEL_DIR / name).write_bytes(data_bytes)
    for path in sorted(tokenizer.iterdir()):
        if path.is_file():
            shutil.copyfile(path, partial / TOKENIZER_DIR / path.name)
    recorded = demo_arrays(demos)
    write_demos(partial / DEMOS_FILE, recorded)
    for path in sorted(p for p in partial.rglob("*") if p.is_file()):
        files[path.relative_to(partial).as_posix()] = _sha256(path)
    train_command = [
        "python",
        "-m",
        record["entry"],
        *(a.replace(str(folder), PLACEHOLDER).replace(str(cfg.workdir), "<workdir>") for a in record["args"]),
    ]
    settings = {k: v for k, v in cfg.to_dict().items() if k not in ("workdir", "report_dir")}
    recipe = {
        "format": FORMAT,
        "hash": digest,
        "base_key": _json_payload(key),
        "preset": cfg.preset,
        "settings": settings,
        "command": command,
        "lerobot_train": shlex.join(train_command),
        "train_seconds": record["seconds"],
        "step_dir": step_dir,
        "warmup_demos": demos_summary(recorded),
        "versions": package_versions(),
        "git": git,
        "exported": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "files": files,
    }
    (partial / RECIPE).write_text(json.dumps(recipe, indent=2) + "\n")
    shutil.rmtree(target, ignore_errors=True)
    partial.rename(target)
    if verify:
        try:
            check_export(cfg, target, checkpoint)
        except BaseException:
            shutil.rmtree(target, ignore_errors=True)
            raise
    return target


def check_export(cfg: BenchConfig, committed: Path, checkpoint: Path) -> None:
    """Install ``committed`` in a temporary folder and check that it loads to ``checkpoint``'s weights."""
    import tempfile

    import torch
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    with tempfile.TemporaryDirectory() as tmp:
        record = materialize(committed, verified_recipe(committed, recipe_hash(cfg)), Path(tmp) / "base")
        installed = XVLAPolicy.from_pretrained(record["checkpoint"]).state_dict()
        trained = XVLAPolicy.from_pretrained(checkpoint).state_dict()
        if installed.keys() != trained.keys() or any(not torch.equal(installed[k], trained[k]) for k in trained):
            raise WarmBaseError(f"the exported {committed} does not load to the weights of {checkpoint}")


# ---------------------------------------------------------------------- the warm-up demos beside the base
def write_demos(path: Path, demos: tuple[dict[str, Any], list[str]]) -> None:
    """Store ``demos`` (:func:`~.keys.demo_arrays`) as the install compares them: their indices, states and actions
    (safetensors) and their task strings (its metadata)."""
    from safetensors.numpy import save_file

    arrays, tasks = demos
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(dict(arrays), str(path), metadata={"tasks": json.dumps(tasks)})


def read_demos(path: Path) -> tuple[dict[str, Any], list[str]]:
    from safetensors import safe_open

    with safe_open(str(path), framework="numpy") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, json.loads(f.metadata()["tasks"])  # noqa: SIM118


def compare_demos(
    reference: tuple[dict[str, Any], list[str]],
    recorded: tuple[dict[str, Any], list[str]],
    tolerance: float | None = None,
) -> list[str]:
    """How the ``recorded`` demos differ from the ``reference`` ones (empty: the same demos): other tasks, other
    episode or frame indices, or a state or action more than ``tolerance`` (default :data:`DEMO_TOLERANCE`) away.
    Float differences between machines and MuJoCo versions pass; a changed task or expert does not."""
    import numpy as np

    tolerance = DEMO_TOLERANCE if tolerance is None else tolerance
    (ref, ref_tasks), (new, new_tasks) = reference, recorded
    if ref_tasks != new_tasks:
        return [f"tasks {new_tasks}, the base's {ref_tasks}"]
    problems = []
    if ref["episode_index"].shape != new["episode_index"].shape:
        episodes = len(np.unique(new["episode_index"])), len(np.unique(ref["episode_index"]))
        return [
            f"{new['episode_index'].shape[0]} frames in {episodes[0]} episodes, the base's "
            f"{ref['episode_index'].shape[0]} in {episodes[1]}"
        ]
    for name in ("episode_index", "frame_index", "task_index"):
        if not np.array_equal(ref[name], new[name]):
            problems.append(f"other {name} values")
    for name in ("observation.state", "action"):
        if ref[name].shape != new[name].shape:
            problems.append(f"{name} of shape {new[name].shape}, the base's {ref[name].shape}")
            continue
        gap = float(np.abs(ref[name].astype(np.float64) - new[name].astype(np.float64)).max(initial=0.0))
        if not gap <= tolerance:
            problems.append(f"{name} up to {gap:.3g} away (tolerance {tolerance:g})")
    return problems


# ---------------------------------------------------------------------- install
def check(committed: Path, digest: str) -> tuple[dict[str, Any] | None, list[str]]:
    """(recipe, problems) of the committed folder: a recipe for ``digest`` whose every file is there with its
    sha256; recipe None where it cannot be read."""
    try:
        recipe = json.loads((committed / RECIPE).read_text())
    except (OSError, ValueError) as err:
        return None, [f"{RECIPE} cannot be read ({err})"]
    if not isinstance(recipe, dict) or not isinstance(recipe.get("files"), dict):
        return None, [f"{RECIPE} is not a recipe (no files listed)"]
    problems = []
    if recipe.get("format") != FORMAT:
        problems.append(f"format {recipe.get('format')!r}, this code reads {FORMAT}")
    if not (recipe.get("hash") == digest == committed.name == config_hash(recipe.get("base_key"))):
        problems.append(f"its recipe is for base_key {recipe.get('hash')!r}, the folder and this run's is {digest}")
    files = recipe["files"]
    expected = {
        f"{MODEL_DIR}/config.json",
        f"{MODEL_DIR}/model.safetensors",
        f"{TOKENIZER_DIR}/tokenizer.json",
        DEMOS_FILE,
    }
    if not expected <= set(files):
        problems.append(f"its recipe lists no {sorted(expected - set(files))}")
    for name, sha in files.items():
        parts = Path(name).parts
        if len(parts) != 2 or parts[0] not in (MODEL_DIR, TOKENIZER_DIR, DEMOS_DIR) or parts[1] in ("", ".", ".."):
            problems.append(
                f"its recipe lists a file outside {MODEL_DIR}/, {TOKENIZER_DIR}/ and {DEMOS_DIR}/: {name!r}"
            )
        elif not (committed / name).is_file():
            problems.append(f"{name} is missing")
        elif _sha256(committed / name) != sha:
            problems.append(f"{name} does not match its sha256 in {RECIPE}")
    return recipe, problems


def verified_recipe(committed: Path, digest: str) -> dict[str, Any]:
    recipe, problems = check(committed, digest)
    if problems:
        raise WarmBaseError(f"the committed base {committed} fails its checks: {'; '.join(problems)}")
    return recipe


def materialize(committed: Path, recipe: dict[str, Any], folder: Path) -> dict[str, Any]:
    """Write the verified committed base into the base folder ``folder`` as a trained one is laid out; returns the
    ``warmup/stage.json`` record, written last (the warm-up folder is renamed into place whole)."""
    started = time.perf_counter()
    warmup = folder / "warmup"
    partial = folder / ".warmup.partial"
    shutil.rmtree(partial, ignore_errors=True)
    step_dir = recipe.get("step_dir") or "last"
    checkpoints = partial / "run" / "checkpoints"
    model = checkpoints / step_dir / "pretrained_model"
    model.mkdir(parents=True)
    replacement = _escaped(str(folder))
    tokenizer = folder / TOKENIZER_DIR
    tokenizer.mkdir(parents=True, exist_ok=True)
    for name in recipe["files"]:
        kind, file = name.split("/")
        if kind == DEMOS_DIR:  # what the install compared the demos with; not part of the checkpoint
            continue
        data = (committed / name).read_bytes()
        if kind == MODEL_DIR:
            if file in RELOCATED:
                text = data.decode("utf-8").replace(PLACEHOLDER, replacement)
                json.loads(text)
                data = text.encode("utf-8")
            (model / file).write_bytes(data)
        elif not (tokenizer / file).is_file() or (tokenizer / file).read_bytes() != data:
            tmp = tokenizer / f".{file}.partial"
            tmp.write_bytes(data)
            tmp.replace(tokenizer / file)
    if step_dir != "last":
        try:
            (checkpoints / "last").symlink_to(step_dir, target_is_directory=True)  # as lerobot-train links it
        except OSError:  # no symlinks here (Windows without the privilege): a copy
            shutil.copytree(checkpoints / step_dir, checkpoints / "last")
    record = {
        "entry": __name__,
        "committed_base": recipe["hash"],
        "source": str(committed),
        "recipe_sha256": _sha256(committed / RECIPE),
        "args": [],
        "env": {},
        "seconds": 0.0,  # nothing trained in this workdir
        "trained_seconds": recipe.get("train_seconds"),
        "lerobot_train": recipe.get("lerobot_train"),
        "checkpoint": str(last_checkpoint(warmup / "run")),
    }
    record["install_seconds"] = time.perf_counter() - started
    (partial / "stage.json").write_text(json.dumps(record, indent=2))
    shutil.rmtree(warmup, ignore_errors=True)  # a killed warm-up's leftovers (it had no stage.json)
    partial.rename(warmup)
    return record


def install(cfg: BenchConfig, folder: Path | None = None, data: BenchData | None = None) -> dict[str, Any] | None:
    """Install the committed copy of this cfg's base into ``folder`` (default: the workdir's base folder) unless the
    base there is already trained or installed; returns the new ``warmup/stage.json`` record, or None where
    nothing was installed (no copy for this base_key, a copy that fails its checks or was trained on other
    warm-up demos than those recorded in ``data``: warned). ``data``: the run's demos; their warm-up demos, where
    recorded, must be those the copy was trained on."""
    digest = recipe_hash(cfg)
    folder = base_folder(cfg) if folder is None else Path(folder)
    if (folder / "warmup" / "stage.json").exists():
        return None
    committed = COMMITTED_DIR / digest
    if not (committed / RECIPE).exists():
        return None
    recipe, problems = check(committed, digest)
    if problems:
        logger.warning(
            "the committed warm base %s fails its checks, so the base is trained instead (~%s s): %s. Restore the "
            "folder from git, or re-export it (python -m orthoskill_bench.warm_base --preset=%s).",
            committed,
            round((recipe or {}).get("train_seconds") or 0),
            "; ".join(problems),
            cfg.preset,
        )
        return None
    demos = (data or bench_data(cfg)).warmup_root
    if (demos / "meta" / "info.json").exists():
        differences = compare_demos(read_demos(committed / DEMOS_FILE), demo_arrays(demos))
        if differences:
            logger.warning(
                "the committed warm base %s was trained on other warm-up demos than this checkout records at %s "
                "(%s): the warm-up tasks or their experts changed without changing base_key, so the base is trained "
                "instead. Re-export it (python -m orthoskill_bench.warm_base --preset=%s).",
                committed,
                demos,
                "; ".join(differences),
                cfg.preset,
            )
            return None
    record = materialize(committed, recipe, folder)
    print(
        f"orthoskill-bench: warm base {digest} installed from the committed copy (trained "
        f"{recipe.get('train_seconds') or 0:.0f} s with lerobot {(recipe.get('versions') or {}).get('lerobot')}); "
        "--use_committed_base=false trains it here instead",
        file=sys.stderr,
    )
    return record


def discard(folder: Path) -> bool:
    """Remove a base installed from a committed copy in ``folder`` (``--use_committed_base=false``: it is trained
    here instead); a base trained here stays. Returns whether one was removed."""
    marker = folder / "warmup" / "stage.json"
    if marker.exists() and json.loads(marker.read_text()).get("committed_base"):
        shutil.rmtree(folder / "warmup")
        return True
    return False


# ---------------------------------------------------------------------- command line
def main(argv: list[str] | None = None) -> int:
    """``python -m orthoskill_bench.warm_base [orthoskill-bench settings]``: record the warm-up demos, train the
    base of those settings (or reuse this workdir's trained one; never a committed copy) and export it."""
    import draccus
    import draccus.utils

    from .data import prepare_data
    from .run import prepare_base

    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    logging.basicConfig(level=logging.WARNING)
    argv = sys.argv[1:] if argv is None else argv
    try:
        with draccus.config_type("yaml"):
            cfg = draccus.parse(preset_class(argv), args=argv)
    except (ValueError, draccus.utils.ParsingError, draccus.utils.DecodingError) as err:
        cause = f" ({err.__cause__})" if err.__cause__ is not None else ""
        print(f"orthoskill_bench.warm_base: error: {err}{cause}", file=sys.stderr)
        return 2
    cfg.use_committed_base = False  # export what trains here, never a copy of a committed base
    data = prepare_data(cfg, part="warmup")
    started = time.perf_counter()
    checkpoint = prepare_base(cfg, data)
    print(f"base {checkpoint} ready in {time.perf_counter() - started:.0f} s")
    command = shlex.join(["python", "-m", "orthoskill_bench.warm_base", *argv])
    target = export(cfg, command=command, data=data)
    size = sum(p.stat().st_size for p in target.rglob("*") if p.is_file())
    print(f"exported {target} ({size / 1e6:.2f} MB): commit it with git add {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
