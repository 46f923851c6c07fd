"""Saving and loading the OrthoSkill state of an :class:`~lerobot_orthoskill.OrthoSkillAdapter`.

Two files beside the model weights, neither of which can execute code when loaded:

* ``orthoskill_state.safetensors`` — per-layer subspace bases ``M`` (float32) and, when the checkpoint
  was taken during a skill, that skill's consolidation: the grown bases and the expert's routing basis;
* ``orthoskill_state.json`` — format version, the adapter's fingerprint (adapted layers, shapes,
  decoder size), the skill registry, per-layer ``m_k`` and the open stage, if any.

The decoder experts and the routing bases of finished skills are module parameters/buffers, so they
live in the model's own weight file. A checkpoint taken during a skill keeps the LoRA modules
unmerged (for an exact resume) *and* carries the consolidation computed at save time, so loading it
for inference or for the next skill gives a consolidated model (see :meth:`OrthoSkillAdapter.restore`).

All files of a save are first written in full under temporary names, then renamed into place
(:class:`AtomicFileGroup`): a save that fails or is killed while writing leaves the folder's previous
checkpoint untouched, and the next save into the folder (or load from it) removes the temporaries a killed one
left (:func:`remove_stale_temporaries`; a folder lock keeps a live save's apart). A ``save_id`` carried by
every tensor file (safetensors metadata) and the JSON exposes the one remaining window, a kill between the
final renames, as a "from another save" error instead of a silently mixed checkpoint.

Integrity (format 2). The JSON records each tensor file's size and xxh3-128 digest and a digest of its own
content; :meth:`AdapterState.read` and the plugin's loader check them before anything is decoded, so a flipped
byte anywhere is an error that names the file. xxh3 runs at memory speed (0.06 s/GB here, against
0.67 s/GB for sha256: ``python -m orthoskill_bench.perf.checkpoint_integrity``); it guards against damage, not
against tampering (the files cannot execute code either way). Format-1 files (no digests) still load.
The subspace bases are also checked for orthonormality (:func:`~lerobot_orthoskill.subspace.orthonormality_defect`).
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import mmap
import os
import re
import shutil
import tempfile
import threading
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import xxhash
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors
from torch import Tensor

from .orthoskill import AdapterSnapshot, Consolidation, OpenStage, OrthoSkillAdapter, SkillRecord
from .subspace import SkillSubspace, orthonormality_defect

try:  # POSIX: a save holds an advisory lock on its folder, so a cleanup never removes a live save's temporaries
    import fcntl
except ImportError:  # Windows: no flock; stale temporaries are then left for the user to delete
    fcntl = None

logger = logging.getLogger(__name__)

STATE_JSON = "orthoskill_state.json"
STATE_TENSORS = "orthoskill_state.safetensors"
#: 2 adds the integrity block (digests); 1 (no digests) is still read.
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
DIGEST_ALGORITHM = "xxh3_128"
#: The largest orthonormality defect a loaded basis may have. Bases grown here are re-orthonormalized above 1e-5
#: per entry of MᵀM − I (``subspace._ORTHONORMAL_TOL``) and measure ~1e-6; a damaged tensor measures 1 or more.
ORTHONORMALITY_TOLERANCE = 1e-2


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()  # read once, at import: os.umask can only be read by setting it


class OrthoSkillStateError(ValueError):
    """An OrthoSkill state file is missing, corrupted, or belongs to another model."""


class CheckpointSaveError(OSError):
    """A save into a folder could not finish (no space left, a file-size limit, any OS error while writing).

    An :class:`OSError` (``errno`` is the original one; ``filename`` the folder), raised ``from`` the original error by
    :class:`AtomicFileGroup`; its message says which of the folder's files, if any, were replaced."""

    def __str__(self) -> str:
        return self.strerror or super().__str__()


#: What a write error means, in words, and what to do about it, by errno.
_WRITE_FAILURES = {
    errno.ENOSPC: ("no space is left on the device", "Free space on that device"),
    errno.EFBIG: (
        "a file reached the file-size limit: this process's RLIMIT_FSIZE (`ulimit -f`) or the largest file the "
        "filesystem holds",
        "Raise the limit (`ulimit -f unlimited`) or use a filesystem that holds larger files",
    ),
}
if hasattr(errno, "EDQUOT"):  # (not on Windows)
    _WRITE_FAILURES[errno.EDQUOT] = ("the disk quota is exhausted", "Free space within the quota (or have it raised)")

#: How safetensors' Rust writer words an OS error: 0.4 and later ("I/O error: File too large (os error 27)"), and
#: earlier ('IoError(Os { code: 27, kind: FileTooLarge, message: "File too large" })').
_SAFETENSORS_OS_ERRORS = (
    re.compile(r"I/O error: (?P<text>.*?) \(os error (?P<errno>\d+)\)"),
    re.compile(r'Os \{ code: (?P<errno>\d+), kind: \w+, message: "(?P<text>.*?)" \}'),
)


def as_os_error(exc: BaseException) -> OSError | None:
    """``exc`` as the OS error it reports: itself when it is one, the OS error a safetensors writer reports as a
    ``SafetensorError`` ("Error while serializing: I/O error: File too large (os error 27)"), else None."""
    if isinstance(exc, OSError):
        return exc
    if isinstance(exc, SafetensorError):
        for pattern in _SAFETENSORS_OS_ERRORS:
            found = pattern.search(str(exc))
            if found:
                return OSError(int(found["errno"]), found["text"])
    return None


def save_failure(directory: str | Path, err: OSError, replaced: tuple[str, ...] = ()) -> CheckpointSaveError:
    """The :class:`CheckpointSaveError` for ``err``, a save into ``directory`` failing after it ``replaced`` the
    files named (none: it failed while writing, before any rename)."""
    what, fix = _WRITE_FAILURES.get(err.errno, ("writing failed", "Fix the cause the error names"))
    code = errno.errorcode.get(err.errno, err.errno) if err.errno is not None else None
    detail = f"{code}: {err.strerror or err}" if code is not None else str(err)
    folder = os.path.abspath(directory)
    if replaced:
        outcome = (
            f"{len(replaced)} of its files ({', '.join(replaced)}) were already renamed into place, the others were "
            "not: the folder no longer holds one complete save (loading it refuses the files of another save). "
            f"{fix}, then save again into that folder, or use another one."
        )
    else:
        outcome = (
            "Nothing in that folder was replaced: the previous checkpoint there (if any) is intact and still "
            "loads, and this save's temporary files were removed. "
            f"{fix}, then save again, or save into another folder."
        )
    return CheckpointSaveError(err.errno, f"could not save into {folder}: {what} ({detail}). {outcome}", folder)


_held_locks = threading.local()  # folders this thread has locked: a nested lock on one of them is a no-op


@contextlib.contextmanager
def folder_lock(directory: str | Path, *, blocking: bool = True):
    """An exclusive advisory lock (flock) on ``directory`` itself, held by every save into it; yields whether it is
    held. ``blocking=False`` (a load's cleanup) gives up at once when a save holds it. Yields False where folders
    cannot be locked (Windows; some network filesystems), and the callers then remove nothing."""
    key = os.path.realpath(directory)
    held = _held_locks.__dict__.setdefault("folders", set())
    if key in held:
        yield True
        return
    if fcntl is None:
        yield False
        return
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        yield False
        return
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        except OSError:  # held by a live save (LOCK_NB), or not lockable here
            yield False
            return
        held.add(key)
        try:
            yield True
        finally:
            held.discard(key)
    finally:
        os.close(fd)  # releases the flock


def temporary_name_pattern(name: str) -> str:
    """The glob of the temporaries :class:`AtomicFileGroup` writes ``name`` under (``.model.safetensors.*.tmp``)."""
    return f".{name}.*.tmp"


def remove_stale_temporaries(
    directory: str | Path, names: tuple[str, ...], folder_prefix: str | None = None
) -> list[str]:
    """Remove what a killed save left in ``directory``: the temporaries of ``names`` and the folders starting with
    ``folder_prefix``, nothing else. Only when no live save holds the folder's lock; returns what was removed."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    removed: list[str] = []
    with folder_lock(directory, blocking=False) as locked:
        if not locked:
            return removed
        stale = [path for name in names for path in directory.glob(temporary_name_pattern(name))]
        stale += list(directory.glob(f"{folder_prefix}*")) if folder_prefix else []
        for path in stale:
            try:
                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
            except OSError:  # a read-only folder (a hub cache): leave it, loading still works
                continue
            removed.append(path.name)
    if removed:
        logger.warning(
            "%s: removed %d temporary file(s) of an earlier save that was interrupted: %s",
            directory,
            len(removed),
            ", ".join(sorted(removed)),
        )
    return removed


def bytes_digest(data: bytes | bytearray | memoryview | mmap.mmap) -> dict[str, Any]:
    """The size and :data:`DIGEST_ALGORITHM` digest of ``data`` (any buffer: no copy is made)."""
    return {"bytes": len(data), DIGEST_ALGORITHM: xxhash.xxh3_128_hexdigest(data)}


def file_digest(path: str | Path) -> dict[str, Any]:
    """:func:`bytes_digest` of a file, read through a memory map: one pass at memory speed, and the pages it
    faults in are the ones a following ``safetensors`` load reads, so verifying adds no second disk read."""
    with open(path, "rb") as handle:
        if os.fstat(handle.fileno()).st_size == 0:
            return bytes_digest(b"")
        with mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as view:
            return bytes_digest(view)


def check_digest(path: str | Path, expected: Mapping[str, Any], found: Mapping[str, Any]) -> None:
    """Refuse ``path`` when its size or digest (``found``) is not the one its save recorded (``expected``)."""
    if found["bytes"] != expected.get("bytes"):
        raise OrthoSkillStateError(
            f"{path} is corrupted: it has {found['bytes']} bytes, its save wrote {expected.get('bytes')} (truncated "
            "or overwritten); re-download the checkpoint (or copy it again), or use another checkpoint folder"
        )
    if found[DIGEST_ALGORITHM] != expected.get(DIGEST_ALGORITHM):
        raise OrthoSkillStateError(
            f"{path} is corrupted: its content does not match the {DIGEST_ALGORITHM} digest its save recorded in "
            f"{STATE_JSON} ({found[DIGEST_ALGORITHM]} vs {expected.get(DIGEST_ALGORITHM)}); re-download the "
            "checkpoint (hf download --force-download, or copy it again), or use another checkpoint folder "
            "(lerobot-train's checkpoints/ keeps one per save)"
        )


def check_save_id(path: str | Path, found: str | None, save_id: str) -> None:
    """Refuse a file whose save id is not the JSON's: it was written by another save. A file without one (an
    unreadable header, or not written by this plugin) is left to the digest check, which calls it corrupted."""
    if found is not None and found != save_id:
        raise OrthoSkillStateError(
            f"{path} is from another save (its save id {found}, {STATE_JSON} has {save_id}): the folder mixes the "
            "files of two saves (a save killed between its final renames, or a file copied in from another "
            "checkpoint); use a folder written by one save: the previous checkpoint, or copy/download this one again"
        )


def safetensors_metadata(source: bytes | str | Path) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors file's header, from its bytes or (reading the header only) its path;
    {} when it has none or the header is unreadable: the digest check or the full parse that follows reports that."""
    try:
        if isinstance(source, bytes):
            length = int.from_bytes(source[:8], "little")
            header = source[8 : 8 + length]
        else:
            with open(source, "rb") as handle:
                length = int.from_bytes(handle.read(8), "little")
                header = handle.read(min(length, 100_000_000))  # (a damaged length must not read gigabytes)
        return dict(json.loads(header).get("__metadata__") or {})
    except (ValueError, UnicodeDecodeError, AttributeError):
        return {}


#: The consolidation's routing tensors (a mean, and bases with zeroed weak directions): not subspace bases.
_ROUTING_TENSORS = ("consolidated/routing_basis", "consolidated/routing_mean", "consolidated/routing_affine_basis")


def _content_digest(meta: Mapping[str, Any]) -> str:
    """The digest of the JSON state's own content (everything but the integrity block), in a canonical form."""
    canonical = json.dumps({k: v for k, v in meta.items() if k != "integrity"}, sort_keys=True, separators=(",", ":"))
    return xxhash.xxh3_128_hexdigest(canonical.encode())


#: The errors of a filesystem that cannot fsync a folder at all.
_NO_DIRECTORY_FSYNC = {errno.EINVAL, errno.EBADF, errno.EACCES, errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP}


def fsync_directory(directory: str | Path) -> None:
    """fsync ``directory`` itself, making the renames into it durable. Skipped where folders cannot be opened or
    fsynced (Windows; some network and FUSE mounts); any other failure (EIO) is warned about, not raised: the renames
    are done, only their durability is in doubt."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError as err:
        if err.errno not in _NO_DIRECTORY_FSYNC:
            logger.warning("%s: could not fsync the folder after renaming files into it (%s)", directory, err)
    finally:
        os.close(fd)


class AtomicFileGroup:
    """Write several files so that none of them changes until all are fully written.

    ``path(name)`` gives a temporary path in the target folder to write to; :meth:`commit` renames
    them all into place (fast renames, after every slow write is done), then fsyncs the folder; on error
    nothing is renamed and the temporaries are removed, leaving the folder's previous files untouched. An
    OS error while writing (no space left, the file-size limit) leaves the group as a
    :class:`CheckpointSaveError` that names the folder and says so. The group holds
    the folder's lock (:func:`folder_lock`) from creation to commit or abort, so concurrent saves into
    one folder take turns; the first ``path(name)`` removes the temporaries of ``name`` that a killed
    earlier write left.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._pending: dict[Path, Path] = {}
        self._lock = folder_lock(self.directory)
        self.locked = self._lock.__enter__()

    def path(self, name: str) -> Path:
        if self.locked and not any(target.name == name for target in self._pending):
            for stale in self.directory.glob(temporary_name_pattern(name)):
                stale.unlink(missing_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=self.directory)
        os.close(fd)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; the files are to be shared like any other
        self._pending[self.directory / name] = Path(tmp)
        return Path(tmp)

    def write_bytes(self, name: str, data: bytes) -> None:
        with open(self.path(name), "wb") as handle:
            handle.write(data)

    def commit(self) -> None:
        """fsync every temporary, rename them all into place, fsync the folder (so the renames survive a power
        loss). An OS error raises :class:`CheckpointSaveError`, saying which files, if any, were replaced."""
        replaced: list[str] = []
        try:
            for tmp in self._pending.values():
                with open(tmp, "rb") as handle:
                    os.fsync(handle.fileno())
            for target, tmp in list(self._pending.items()):
                os.replace(tmp, target)
                del self._pending[target]
                replaced.append(target.name)
            fsync_directory(self.directory)
        except Exception as exc:
            err = as_os_error(exc)
            if err is None or isinstance(exc, CheckpointSaveError):
                raise
            raise save_failure(self.directory, err, tuple(replaced)) from exc
        finally:
            self.abort()  # whatever could not be renamed (a failed fsync or rename) is not left behind

    def abort(self) -> None:
        try:
            for tmp in self._pending.values():
                tmp.unlink(missing_ok=True)
            self._pending.clear()
        finally:
            self._release()

    def _release(self) -> None:
        if self._lock is not None:
            lock, self._lock = self._lock, None
            lock.__exit__(None, None, None)

    def __enter__(self) -> AtomicFileGroup:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
            return
        self.abort()
        err = as_os_error(exc)
        if err is not None and not isinstance(exc, CheckpointSaveError):  # a write failed: nothing was renamed
            raise save_failure(self.directory, err) from exc


def fingerprint(adapter: OrthoSkillAdapter) -> dict[str, Any]:
    """What a state file must match to be loaded into ``adapter``."""
    found = {
        "layers": [[spec.name, spec.role.value, spec.in_features, spec.out_features] for spec in adapter.layers],
        "decoder": [
            adapter.decoder_name,
            adapter.decoder.in_features,
            adapter.decoder.out_features,
            adapter.decoder.n_basis,
        ],
        "rank": adapter.rank,
    }
    if not adapter.decoder_experts:  # only when set, so format-1 files written before the option still match
        found["decoder_experts"] = False
    if adapter.routing_probe is not None:  # likewise: states without it routed on the decoder's input
        found["routing_probe"] = [adapter.routing_probe, adapter.decoder.routing_dim]
    return found


def _routing_source(found: Mapping[str, Any]) -> str:
    probe = found.get("routing_probe")
    return "the decoder's input" if probe is None else f"the input of {probe[0]} (width {probe[1]})"


def _record_from_dict(data: Mapping[str, Any]) -> SkillRecord:
    return SkillRecord(**dict(data))


@dataclass
class AdapterState:
    """An adapter's saved state, read from a checkpoint folder (see module docstring)."""

    meta: dict[str, Any]
    tensors: dict[str, Tensor]
    #: Each subspace basis's orthonormality defect, measured by :meth:`read` (which refuses a bad one).
    base_defects: dict[str, float] = field(default_factory=dict)

    # ---------------------------------------------------------------- writing
    @classmethod
    def capture(
        cls,
        adapter: OrthoSkillAdapter,
        consolidation: Consolidation | None = None,
        stage_info: Mapping[str, Any] | None = None,
        save_id: str | None = None,
    ) -> AdapterState:
        """The state of ``adapter`` now; ``consolidation`` is required while a skill is open."""
        if adapter.in_skill and consolidation is None:
            raise ValueError(
                f"skill {adapter.current_skill!r} is still open: consolidate it (adapter.consolidate(G_k)) "
                "before saving"
            )
        tensors: dict[str, Tensor] = {}
        dims: dict[str, list[int]] = {}
        stage = None
        for name, live in adapter.subspaces.items():
            tensors[f"subspace/{name}"] = live.basis.detach().to("cpu", torch.float32).contiguous()
            dims[name] = list(live.skill_dims)
        if consolidation is not None:
            grown_dims = {}
            for name, grown in consolidation.subspaces.items():
                tensors[f"consolidated/{name}"] = grown.basis.detach().to("cpu", torch.float32).contiguous()
                grown_dims[name] = list(grown.skill_dims)
            if consolidation.routing_basis is not None:
                tensors["consolidated/routing_basis"] = (
                    consolidation.routing_basis.detach().to("cpu", torch.float32).contiguous()
                )
            if consolidation.routing_mean is not None:
                tensors["consolidated/routing_mean"] = (
                    consolidation.routing_mean.detach().to("cpu", torch.float32).contiguous()
                )
                tensors["consolidated/routing_affine_basis"] = (
                    consolidation.routing_affine_basis.detach().to("cpu", torch.float32).contiguous()
                )
            stage = {
                "skill": adapter.current_skill,
                "expert_index": adapter.decoder.active_expert,
                "record": consolidation.record.to_dict(),
                "consolidated_skill_dims": grown_dims,
                **dict(stage_info or {}),
            }
        meta = {
            "format_version": FORMAT_VERSION,
            "save_id": save_id,
            "fingerprint": fingerprint(adapter),
            "num_experts": adapter.decoder.num_experts,
            "skills": [record.to_dict() for record in adapter.skills],
            "skill_dims": dims,
            "stage": stage,
        }
        return cls(meta=meta, tensors=tensors)

    def write(
        self, directory: str | Path | AtomicFileGroup, digests: Mapping[str, Mapping[str, Any]] | None = None
    ) -> None:
        """Write both files (into an :class:`AtomicFileGroup` to commit them with other files). The JSON records
        the tensors file's digest, ``digests`` of the save's other tensor files (:func:`file_digest`) and its own."""
        if not isinstance(directory, AtomicFileGroup):
            with AtomicFileGroup(directory) as group:
                self.write(group, digests)
            return
        # every write is a save with an id of its own (captured without one: a fresh one), carried by both files
        save_id = self.meta.get("save_id") or uuid.uuid4().hex
        metadata = {"format_version": str(FORMAT_VERSION), "save_id": save_id}
        tensors = save_safetensors(self.tensors, metadata=metadata)
        directory.write_bytes(STATE_TENSORS, tensors)
        meta = {k: v for k, v in self.meta.items() if k != "integrity"}
        meta["save_id"], meta["format_version"] = save_id, FORMAT_VERSION
        meta["integrity"] = {
            "algorithm": DIGEST_ALGORITHM,
            "files": {**dict(digests or {}), STATE_TENSORS: bytes_digest(tensors)},
            "content": _content_digest(meta),
        }
        directory.write_bytes(STATE_JSON, (json.dumps(meta, indent=2) + "\n").encode())

    # ---------------------------------------------------------------- reading
    @classmethod
    def read(cls, json_file: str | Path, tensor_file: str | Path) -> AdapterState:
        json_file, tensor_file = Path(json_file), Path(tensor_file)
        for file in (json_file, tensor_file):
            if not file.is_file():
                raise OrthoSkillStateError(
                    f"{file.name} is missing next to the model weights ({file.parent}): this is not an orthoskill "
                    "checkpoint, or its save was interrupted; use a checkpoint written by lerobot-train "
                    "--policy.type=orthoskill (checkpoints/last/pretrained_model)"
                )
        try:
            meta = json.loads(json_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise OrthoSkillStateError(
                f"{json_file} is corrupted (not valid JSON: {err}); re-download or re-save the checkpoint"
            ) from err
        if not isinstance(meta, dict) or meta.get("format_version") not in READABLE_VERSIONS:
            version = meta.get("format_version") if isinstance(meta, dict) else None
            raise OrthoSkillStateError(
                f"{json_file} has format version {version!r}; this lerobot_policy_orthoskill reads versions "
                f"{list(READABLE_VERSIONS)} (a newer checkpoint needs a newer lerobot_policy_orthoskill)"
            )
        integrity = meta.get("integrity")
        if integrity is None and meta["format_version"] >= 2:
            raise OrthoSkillStateError(f"{json_file} is corrupted: it lacks its integrity block")
        if integrity is not None and integrity.get("content") != _content_digest(meta):
            raise OrthoSkillStateError(
                f"{json_file} is corrupted: its content does not match the digest its save recorded in it (edited "
                "or damaged); re-download the checkpoint (or copy it again), or use another checkpoint folder"
            )
        data = tensor_file.read_bytes()
        if integrity is not None:  # the save id first: a whole file from another save is not "corrupted"
            check_save_id(tensor_file, safetensors_metadata(data).get("save_id"), meta.get("save_id"))
            check_digest(tensor_file, integrity["files"].get(STATE_TENSORS, {}), bytes_digest(data))
        try:
            tensors = load_safetensors(data)
        except (SafetensorError, ValueError, OSError) as err:
            raise OrthoSkillStateError(
                f"{tensor_file} is corrupted ({err}); re-download or re-save the checkpoint"
            ) from err
        required = ("fingerprint", "num_experts", "skills", "skill_dims", "stage")
        absent = [key for key in required if key not in meta]
        if absent:
            raise OrthoSkillStateError(f"{json_file} is corrupted: it lacks {absent}")
        state = cls(meta=meta, tensors=tensors)
        state.base_defects = state.check_bases()
        return state

    def verify_file(self, name: str, path: str | Path, save_id: str | None) -> bool:
        """Check another tensor file of this save (``model.safetensors``) against the save id (``save_id``: the
        one in its metadata) and the digest recorded here; False when the state predates digests (format 1)."""
        integrity = self.meta.get("integrity")
        if integrity is None:
            return False
        check_save_id(path, save_id, self.meta.get("save_id"))
        if name not in integrity["files"]:
            raise OrthoSkillStateError(f"{STATE_JSON} is corrupted: it records no digest for {name}")
        check_digest(path, integrity["files"][name], file_digest(path))
        return True

    def check_bases(self, tolerance: float = ORTHONORMALITY_TOLERANCE) -> dict[str, float]:
        """Every subspace basis's :func:`orthonormality_defect`, refused above ``tolerance``."""
        defects = {}
        for key, basis in self.tensors.items():
            if not key.startswith(("subspace/", "consolidated/")) or key in _ROUTING_TENSORS:
                continue
            if basis.ndim != 2:
                raise OrthoSkillStateError(f"{STATE_TENSORS} is corrupted: {key!r} has shape {tuple(basis.shape)}")
            defects[key] = orthonormality_defect(basis)
            if defects[key] > tolerance:
                raise OrthoSkillStateError(
                    f"{STATE_TENSORS} is corrupted: the basis {key!r} is not orthonormal (defect {defects[key]:.3g}, "
                    f"tolerance {tolerance:g}): the next skill would be learned on garbage; re-download the "
                    "checkpoint or use another checkpoint folder"
                )
        return defects

    @property
    def stage(self) -> dict[str, Any] | None:
        return self.meta["stage"]

    @property
    def skill_names(self) -> list[str]:
        names = [record["name"] for record in self.meta["skills"]]
        return names + ([self.stage["skill"]] if self.stage else [])

    def check_compatible(self, adapter: OrthoSkillAdapter) -> None:
        """Refuse a state written for another base, role map or LoRA rank."""
        saved, ours = self.meta["fingerprint"], fingerprint(adapter)
        if saved == ours:
            return
        problems = []
        if saved.get("rank") != ours["rank"]:
            problems.append(f"LoRA rank {saved.get('rank')} vs {ours['rank']}")
        if saved.get("decoder") != ours["decoder"]:
            problems.append(f"decoder {saved.get('decoder')} vs {ours['decoder']}")
        if saved.get("routing_probe") != ours.get("routing_probe"):
            problems.append(
                f"routing features: the checkpoint's statistics are of {_routing_source(saved)}, this model routes on "
                f"{_routing_source(ours)} (set --policy.routing_features / routing_probe as the checkpoint was trained)"
            )
        saved_layers = {tuple(x[:1]): x for x in saved.get("layers", [])}
        our_layers = {tuple(x[:1]): x for x in ours["layers"]}
        only_saved = sorted(k[0] for k in saved_layers.keys() - our_layers.keys())
        only_ours = sorted(k[0] for k in our_layers.keys() - saved_layers.keys())
        if only_saved or only_ours:
            problems.append(
                f"adapted layers differ (only in the checkpoint: {only_saved[:3]}, only in this model: {only_ours[:3]})"
            )
        changed = [k[0] for k in saved_layers.keys() & our_layers.keys() if saved_layers[k] != our_layers[k]]
        if changed:
            problems.append(f"layer shapes or roles differ, e.g. {changed[:3]}")
        raise OrthoSkillStateError(
            "the OrthoSkill state was written for another model: "
            + "; ".join(problems or ["fingerprints differ"])
            + ". Load the checkpoint with its own config (do not override base_config, lora_rank, role_map or "
            "min_adapted_dim)"
        )

    def decode(self, adapter: OrthoSkillAdapter) -> AdapterSnapshot:
        """The whole saved state as objects for ``adapter`` (on its device), every tensor checked first, so a bad
        file fails here, before any of it reaches the model (see :meth:`OrthoSkillAdapter.restore`)."""
        self.check_compatible(adapter)
        device = adapter.decoder.routing_bases.device

        def subspaces(prefix: str, dims: Mapping[str, list[int]]) -> dict[str, SkillSubspace]:
            found = {}
            for spec in adapter.layers:
                basis = self._tensor(f"{prefix}/{spec.name}", (spec.in_features, None)).to(device)
                found[spec.name] = SkillSubspace(spec.in_features, basis, list(dims[spec.name]))
            return found

        stage = None
        saved = self.stage
        if saved is not None:
            expert = None if saved["expert_index"] is None else int(saved["expert_index"])
            routing = mean = affine = None
            if expert is not None:
                decoder = adapter.decoder
                routing = self._tensor("consolidated/routing_basis", tuple(decoder.routing_bases.shape[1:]))
                if "consolidated/routing_mean" in self.tensors:  # (absent in states written before the affine rule)
                    mean = self._tensor("consolidated/routing_mean", (decoder.routing_dim,))
                    affine = self._tensor(
                        "consolidated/routing_affine_basis", tuple(decoder.routing_affine_bases.shape[1:])
                    )
            consolidation = Consolidation(
                subspaces=subspaces("consolidated", saved["consolidated_skill_dims"]),
                routing_basis=routing,
                record=_record_from_dict(saved["record"]),
                routing_mean=mean,
                routing_affine_basis=affine,
            )
            stage = OpenStage(saved["skill"], expert, int(saved.get("steps", 0)), consolidation)
        return AdapterSnapshot(
            num_experts=int(self.meta["num_experts"]),
            subspaces=subspaces("subspace", self.meta["skill_dims"]),
            skills=[_record_from_dict(r) for r in self.meta["skills"]],
            stage=stage,
        )

    def _tensor(self, key: str, shape: tuple[int | None, ...]) -> Tensor:
        if key not in self.tensors:
            raise OrthoSkillStateError(f"{STATE_TENSORS} is corrupted: it lacks {key!r}")
        tensor = self.tensors[key]
        if tensor.ndim != len(shape) or any(
            want is not None and got != want for got, want in zip(tensor.shape, shape, strict=True)
        ):
            raise OrthoSkillStateError(
                f"{STATE_TENSORS} is corrupted: {key!r} has shape {tuple(tensor.shape)}, expected {shape}"
            )
        if not torch.isfinite(tensor).all():
            raise OrthoSkillStateError(f"{STATE_TENSORS} is corrupted: {key!r} has non-finite entries")
        return tensor
