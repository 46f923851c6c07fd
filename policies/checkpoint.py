"""The orthoskill checkpoint format: which files a skill checkpoint holds, and how they are read, verified and written.

A checkpoint folder (``lerobot-train``'s ``checkpoints/<step>/pretrained_model`` or a hub repo) holds LeRobot's
``config.json`` and ``model.safetensors`` (the wrapped base's weights, the decoder experts and the routing buffers),
the processor files LeRobot writes beside them, and the OrthoSkill state (:mod:`lerobot_orthoskill.state`):
``orthoskill_state.json`` and ``orthoskill_state.safetensors``. Every file of one save carries the same save id.

Loading is one pass down and back: :func:`locate` the files (removing what a killed save left in a local folder),
:func:`read` the state (format, save ids, digests of both tensor files, orthonormal bases), let the policy build its
model, decode the state against that model (every tensor checked), :func:`load_weights`, then hand the adapter the
complete snapshot (``OrthoSkillAdapter.restore``). Saving writes every file in full under temporary names, then
renames them into place together (:class:`~lerobot_orthoskill.files.AtomicFileGroup`), the JSON last: it records
the digests, so a folder whose JSON is in place holds one complete save. ``config.json`` is LeRobot's editable
config: it is checked by meaning (the state's fingerprint of the model it builds), not by bytes.
Tied tensors are handled by safetensors' ``save_model`` / ``load_model`` and huggingface_hub's
``save_torch_state_dict``, as LeRobot's own ``PreTrainedPolicy`` does.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import safetensors
import safetensors.torch
from huggingface_hub import save_torch_state_dict
from huggingface_hub.constants import CONFIG_NAME, SAFETENSORS_SINGLE_FILE
from torch import Tensor, nn

from lerobot_orthoskill import compat
from lerobot_orthoskill.files import AtomicFileGroup, file_digest, remove_stale_temporaries, safetensors_metadata
from lerobot_orthoskill.state import STATE_JSON, STATE_TENSORS, AdapterState, OrthoSkillStateError, check_save_id

MODEL_FILE = SAFETENSORS_SINGLE_FILE
#: The key of the save id in ``model.safetensors``' metadata (the state files carry it too).
SAVE_ID_KEY = "orthoskill_save_id"
#: Prefix of the staging folder a save writes LeRobot's config into before it is renamed into place.
STAGING_PREFIX = ".orthoskill-save-"
#: The files a save writes (their temporaries are what a killed save leaves, with the staging folder).
SAVED_FILES = ("config.json", MODEL_FILE, STATE_TENSORS, STATE_JSON)
#: A full commit id: what :func:`resolve_commit` turns a hub revision into.
COMMIT_SHA = re.compile(r"[0-9a-f]{40}")


@dataclass
class CheckpointFiles:
    """The files of a checkpoint that this plugin reads, as local paths."""

    model: str
    state_json: str
    state_tensors: str
    config: str


def locate(name_or_path: str | Path, *, remove_leftovers: bool = True, **hub: Any) -> CheckpointFiles:
    """The checkpoint's files: a local folder's (first removing what a killed save left there, unless not
    ``remove_leftovers``), or downloaded from a hub repo (``hub``: hf_hub_download options; a ``revision`` from
    :func:`resolve_commit`, so that every file comes from one commit)."""
    names = (MODEL_FILE, STATE_JSON, STATE_TENSORS, CONFIG_NAME)
    if os.path.isdir(name_or_path):
        if remove_leftovers:
            remove_stale_temporaries(name_or_path, SAVED_FILES, STAGING_PREFIX)
        paths = [os.path.join(name_or_path, name) for name in names]
    else:
        from huggingface_hub import hf_hub_download

        hub = {k: v for k, v in hub.items() if v is not None}
        paths = [hf_hub_download(repo_id=str(name_or_path), filename=name, **hub) for name in names]
    return CheckpointFiles(*paths)


def resolve_commit(
    repo_id: str | Path,
    revision: str | None = None,
    *,
    config_read: bool = False,
    token: str | bool | None = None,
    cache_dir: str | Path | None = None,
    local_files_only: bool = False,
) -> str | None:
    """The one commit of hub repo ``repo_id`` that a load reads every file from (config, weights, state,
    processors), so that a push landing between two of its downloads cannot hand it the files of two saves.

    ``revision`` (branch, tag or commit; None: ``main``) that is already a commit id is returned as it is. With
    ``config_read`` the caller holds a config parsed from the repo's ``config.json`` (``lerobot-train
    --policy.path`` reads it before ``make_policy``): the commit that file was downloaded from, which names the hub
    cache's ``snapshots/<commit>/`` folder holding it. Otherwise, or when it is not cached, the hub's commit of
    ``revision`` now (``HfApi.model_info``). Offline (``local_files_only`` or ``HF_HUB_OFFLINE``): the cache's
    commit of ``revision``, else ``revision`` itself (the downloads that follow then say what is missing)."""
    from huggingface_hub import HfApi, constants, try_to_load_from_cache

    if revision is not None and COMMIT_SHA.fullmatch(revision):
        return revision
    offline = local_files_only or constants.HF_HUB_OFFLINE
    if config_read or offline:
        cached = try_to_load_from_cache(str(repo_id), CONFIG_NAME, cache_dir=cache_dir, revision=revision)
        if isinstance(cached, str) and COMMIT_SHA.fullmatch(Path(cached).parent.name):
            return Path(cached).parent.name
    if offline:
        return revision
    return HfApi(token=token).model_info(str(repo_id), revision=revision).sha


def read(files: CheckpointFiles) -> AdapterState:
    """The OrthoSkill state, refused when any of the checkpoint's files is missing, corrupted, or from another save.

    The model file is hashed here, through a memory map, right before :func:`load_weights` reads the same pages."""
    state = AdapterState.read(files.state_json, files.state_tensors)
    if not os.path.isfile(files.model):
        raise OrthoSkillStateError(f"{files.model} is missing: copy or download the whole checkpoint folder")
    # the header's save id ({} when unreadable: a truncated file is then reported by its size, below)
    weights_save_id = safetensors_metadata(files.model).get(SAVE_ID_KEY)
    verified = state.verify_file(MODEL_FILE, files.model, weights_save_id)
    if not verified and state.meta.get("save_id") is not None:  # (compat: format 1 has save ids and no digests)
        check_save_id(files.model, _model_metadata(files.model).get(SAVE_ID_KEY, "none"), state.meta["save_id"])
    return state


def weight_shapes(model_file: str | Path) -> dict[str, tuple[int, ...]]:
    """Every tensor's shape in a safetensors weight file, read from its header (no tensor is loaded): a checkpoint's
    or a base's ``model.safetensors``."""
    try:
        with safetensors.safe_open(str(model_file), framework="pt") as handle:
            return {key: tuple(handle.get_slice(key).get_shape()) for key in handle.keys()}  # noqa: SIM118 (not a dict)
    except (safetensors.SafetensorError, OSError) as err:
        raise OrthoSkillStateError(f"{model_file} is corrupted ({err}); re-download or re-save the checkpoint") from err


def load_weights(model: nn.Module, model_file: str) -> None:
    """Load ``model.safetensors`` into ``model``, refused when its keys or shapes are not the model's (safetensors'
    ``load_model`` reports missing and unexpected keys, tied aliases resolved; torch refuses a wrong shape)."""
    try:
        missing, unexpected = safetensors.torch.load_model(model, model_file, strict=False)
    except (safetensors.SafetensorError, OSError) as err:
        raise OrthoSkillStateError(f"{model_file} is corrupted ({err}); re-download or re-save the checkpoint") from err
    except RuntimeError as err:  # load_state_dict's size mismatches
        raise _mismatch(model_file, f"wrong shape: {str(err).splitlines()[-1].strip()}") from err
    missing = compat.required_weights(set(missing))
    if missing or unexpected:
        raise _mismatch(model_file, f"missing {sorted(missing)[:3]}, unexpected {sorted(unexpected)[:3]}")


def _mismatch(model_file: str, details: str) -> OrthoSkillStateError:
    return OrthoSkillStateError(
        f"{model_file} does not match the model built from config.json ({details}): the weights come from another "
        "base or the config was overridden; load the checkpoint with its own config.json"
    )


def write(
    directory: Path,
    config: Any,
    model: nn.Module,
    state: AdapterState,
    state_dict: dict[str, Tensor] | None = None,
) -> None:
    """``config.json``, ``model.safetensors`` (``state_dict`` when the trainer gathered one, e.g. under FSDP, else
    the model's own) and the OrthoSkill state, all under ``state``'s save id, every file replaced atomically.

    A save that cannot finish (no space left, the file-size limit, any OS error while writing, the config into the
    staging folder included) raises :class:`~lerobot_orthoskill.files.CheckpointSaveError` (an ``OSError``) naming
    ``directory``: the group's temporaries and the staging folder are removed, its lock released, and the folder's
    previous checkpoint is left as it was."""
    save_id = state.meta["save_id"]
    metadata = {"format": "pt", SAVE_ID_KEY: save_id}
    with AtomicFileGroup(directory) as files, _staging_dir(directory) as staging:
        config._save_pretrained(staging)
        os.replace(staging / "config.json", files.path("config.json"))
        model_file = files.path(MODEL_FILE)
        if state_dict is None:
            safetensors.torch.save_model(model, str(model_file), metadata=metadata)
        else:
            total = sum(t.numel() * t.element_size() for t in state_dict.values())
            save_torch_state_dict(state_dict, str(staging), max_shard_size=max(total, 1), metadata=metadata)
            os.replace(staging / MODEL_FILE, model_file)
        state.write(files, digests={MODEL_FILE: file_digest(model_file)})


def new_save_id() -> str:
    return uuid.uuid4().hex


def _model_metadata(model_file: str) -> dict[str, str]:
    try:
        with safetensors.safe_open(model_file, framework="pt") as handle:
            return dict(handle.metadata() or {})
    except (safetensors.SafetensorError, OSError) as err:
        raise OrthoSkillStateError(f"{model_file} is corrupted ({err}); re-download or re-save the checkpoint") from err


@contextlib.contextmanager
def _staging_dir(directory: Path):
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    # (under the save's folder lock, taken by its AtomicFileGroup: any staging folder here now is a killed save's)
    remove_stale_temporaries(directory, (), STAGING_PREFIX)
    staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=directory))
    try:
        yield staging
    finally:
        shutil.rmtree(staging, ignore_errors=True)
