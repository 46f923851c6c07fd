"""File I/O a checkpoint save and load rely on, independent of what the files hold.

* :class:`AtomicFileGroup`: every file of a save is written in full under a temporary name, then all are renamed
  into place; a save that fails or is killed leaves the folder's previous files untouched, and the next save or
  load removes what a killed one left (:func:`remove_stale_temporaries`; :func:`folder_lock` keeps a live save's
  temporaries apart).
* :class:`CheckpointSaveError`: a failed write (no space, a file-size limit, any OS error) in words, with the fix.
* :func:`file_digest` / :func:`bytes_digest`: size and xxh3-128 digest, at memory speed (damage, not tampering).
* :func:`safetensors_metadata`: a safetensors file's metadata, read by safetensors itself.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import mmap
import os
import re
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Any

import safetensors
import xxhash
from safetensors import SafetensorError

try:  # POSIX: a save holds an advisory lock on its folder, so a cleanup never removes a live save's temporaries
    import fcntl
except ImportError:  # Windows: no flock; stale temporaries are then left for the user to delete
    fcntl = None

logger = logging.getLogger(__name__)

DIGEST_ALGORITHM = "xxh3_128"


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()  # read once, at import: os.umask can only be read by setting it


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


#: What :func:`file_digest` maps at a time: a multiple of every platform's mmap granularity, small next to a model.
DIGEST_WINDOW_BYTES = 64 * 2**20


def file_digest(path: str | Path) -> dict[str, Any]:
    """:func:`bytes_digest` of a file, read through memory maps of :data:`DIGEST_WINDOW_BYTES` one after another.

    A map reads at memory speed, and its pages are the ones a following ``safetensors`` load reads. One map of the
    whole file would count all of them toward the process's resident set: digesting a just-written 2 GB model that
    way raised a real-size stage's peak RSS by the model's size (benchmarks/results/real_size.json). Windows bound
    that to one window, at the same speed (a 16 MB ``readinto`` loop took 1.6× longer)."""
    state = xxhash.xxh3_128()
    with open(path, "rb") as handle:
        size = os.fstat(handle.fileno()).st_size
        for offset in range(0, size, DIGEST_WINDOW_BYTES):
            length = min(DIGEST_WINDOW_BYTES, size - offset)
            with mmap.mmap(handle.fileno(), length, offset=offset, access=mmap.ACCESS_READ) as window:
                state.update(window)
    return {"bytes": size, DIGEST_ALGORITHM: state.hexdigest()}


def safetensors_metadata(path: str | Path) -> dict[str, str]:
    """The ``__metadata__`` of a safetensors file (safetensors reads the header only); {} when it has none or the
    file is unreadable: the digest check or the full parse that follows reports that."""
    try:
        with safetensors.safe_open(str(path), framework="pt") as handle:
            return dict(handle.metadata() or {})
    except (SafetensorError, OSError, ValueError):
        return {}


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
