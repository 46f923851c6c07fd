"""A save that cannot finish (no space left, the file-size limit) on real files: it raises a
:class:`~lerobot_orthoskill.files.CheckpointSaveError` that names the folder and says the previous checkpoint is
intact, leaves no temporaries, and the previous checkpoint still loads. The file-size limit is a real one
(``RLIMIT_FSIZE`` in a subprocess, SIGXFSZ ignored so the write fails with EFBIG); no space left is a write raising
ENOSPC. And the folder is fsynced after the renames, so they survive a power loss."""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from safetensors import SafetensorError
from xvla_helpers import save_mid_skill

from lerobot_orthoskill.files import AtomicFileGroup, CheckpointSaveError, as_os_error, folder_lock
from lerobot_orthoskill.state import STATE_JSON
from lerobot_policy_orthoskill.checkpoint import MODEL_FILE
from lerobot_policy_orthoskill.cli import main as orthoskill_main
from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

INTACT = r"Nothing in that folder was replaced: the previous checkpoint there \(if any\) is intact and still loads"


@pytest.fixture(scope="module")
def previous(tmp_path_factory):
    """A complete checkpoint (mid-skill "flip"), with the processor files ``lerobot-train`` writes beside it, so
    ``orthoskill verify`` passes it whole."""
    from lerobot.policies.factory import make_pre_post_processors

    root = tmp_path_factory.mktemp("save_failure")
    policy = save_mid_skill(root, "a")
    pre, post = make_pre_post_processors(policy.config, dataset_stats=None)
    pre.save_pretrained(root / "a")
    post.save_pretrained(root / "a")
    return root / "a"


def contents(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder``, by relative path, with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def hidden(folder: Path) -> list[str]:
    """What a save leaves when it does not clean up: its temporaries (``.name.*.tmp``) and staging folder."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def assert_unlocked(folder: Path) -> None:
    with folder_lock(folder, blocking=False) as held:
        assert held, "the failed save still holds the folder's lock"


def assert_previous_checkpoint_loads(folder: Path, before: dict[str, bytes]) -> None:
    assert contents(folder) == before, "the failed save changed a file of the previous checkpoint"
    assert hidden(folder) == []
    assert [r.name for r in OrthoSkillPolicy.from_pretrained(folder).adapter.skills] == ["flip"]
    assert orthoskill_main(["verify", str(folder)]) == 0


# Load ``source``, then save it under a file-size limit of ``limit`` bytes (a write past it fails with EFBIG, SIGXFSZ
# being ignored) into each target: ``save_pretrained`` by the policy's own weights, ``state_dict`` by the state dict
# a trainer gathered (FSDP's path: huggingface_hub's save_torch_state_dict). Prints each error it got, as JSON.
LIMITED_SAVES = textwrap.dedent(
    """
    import json, resource, signal, sys
    from pathlib import Path
    from lerobot_orthoskill.files import CheckpointSaveError
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    source, limit, targets = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
    policy = OrthoSkillPolicy.from_pretrained(source)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    for target in map(Path, targets):
        try:
            if target.name == "state_dict":
                policy._save_pretrained(target, state_dict=policy.state_dict())
            else:
                policy.save_pretrained(target)
        except CheckpointSaveError as err:
            found = {"errno": err.errno, "oserror": isinstance(err, OSError), "cause": type(err.__cause__).__name__}
            print(json.dumps({**found, "message": str(err)}))
        else:
            print(json.dumps({"saved": str(target)}))
    """
)


@pytest.mark.skipif(sys.platform == "win32", reason="RLIMIT_FSIZE and SIGXFSZ are POSIX")
def test_a_save_past_the_file_size_limit_fails_naming_the_folder_and_keeps_the_previous_checkpoint(previous, tmp_path):
    folders = [shutil.copytree(previous, tmp_path / how) for how in ("save_pretrained", "state_dict")]
    before = contents(previous)
    limit = (previous / MODEL_FILE).stat().st_size // 2  # config.json fits, the model's weights do not
    assert limit > (previous / "config.json").stat().st_size
    result = subprocess.run(
        [sys.executable, "-c", LIMITED_SAVES, str(previous), str(limit), *map(str, folders)],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    reports = [json.loads(line) for line in result.stdout.strip().splitlines()[-len(folders) :]]
    for folder, found in zip(folders, reports, strict=True):
        assert found.get("errno") == errno.EFBIG and found["oserror"], found
        assert found["cause"] == "SafetensorError"  # safetensors' writer reports the OS error as its own error
        message = found["message"]
        assert message.startswith(f"could not save into {folder}: a file reached the file-size limit")
        assert "(EFBIG: File too large)" in message
        assert re.search(INTACT, message) and "Raise the limit (`ulimit -f unlimited`)" in message
        assert_previous_checkpoint_loads(folder, before)


def test_no_space_left_while_writing_the_state_fails_naming_the_folder_and_keeps_the_previous_checkpoint(
    previous, tmp_path, monkeypatch
):
    folder = shutil.copytree(previous, tmp_path / "ckpt")
    before = contents(folder)
    policy = OrthoSkillPolicy.from_pretrained(previous)
    real_write = AtomicFileGroup.write_bytes

    def write_bytes(self, name, data):  # the last file of the save: config.json and the weights are written by now
        if name != STATE_JSON:
            return real_write(self, name, data)
        with open(self.path(name), "wb") as handle:
            handle.write(data[:10])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(AtomicFileGroup, "write_bytes", write_bytes)
    with pytest.raises(
        CheckpointSaveError, match=re.escape(f"could not save into {folder}: no space is left on the device")
    ) as info:
        policy.save_pretrained(folder)
    monkeypatch.undo()
    assert isinstance(info.value, OSError) and info.value.errno == errno.ENOSPC and info.value.filename == str(folder)
    assert isinstance(info.value.__cause__, OSError) and info.value.__cause__.errno == errno.ENOSPC
    assert re.search(INTACT, str(info.value)) and "Free space on that device, then save again" in str(info.value)
    assert_unlocked(folder)
    assert_previous_checkpoint_loads(folder, before)
    policy.save_pretrained(folder)  # once there is space, the next save goes through
    assert hidden(folder) == [] and contents(folder)[STATE_JSON] != before[STATE_JSON]


# ------------------------------------------------------------------ AtomicFileGroup on its own (no policy)
def old_files(folder: Path) -> dict[str, bytes]:
    folder.mkdir(exist_ok=True)
    for name in ("a.bin", "b.bin"):
        (folder / name).write_bytes(b"old " + name.encode())
    return contents(folder)


@pytest.mark.parametrize(
    ("code", "words", "fix"),
    [
        (errno.ENOSPC, "no space is left on the device (ENOSPC: No space left on device)", "Free space on that device"),
        (getattr(errno, "EDQUOT", None), "the disk quota is exhausted (EDQUOT:", "Free space within the quota"),
        (errno.EFBIG, "a file reached the file-size limit", "Raise the limit"),
        (errno.EIO, "writing failed (EIO: Input/output error)", "Fix the cause the error names"),
    ],
)
def test_an_os_error_while_writing_is_a_save_error_that_replaces_nothing(tmp_path, code, words, fix):
    if code is None:
        pytest.skip("errno has no EDQUOT on this platform (Windows): no disk quota error to translate")
    before = old_files(tmp_path)
    with pytest.raises(CheckpointSaveError) as info, AtomicFileGroup(tmp_path) as group:
        group.write_bytes("a.bin", b"new a")
        with open(group.path("b.bin"), "wb") as handle:
            handle.write(b"half of b")
            raise OSError(code, os.strerror(code))
    err = info.value
    assert isinstance(err, OSError) and err.errno == code and err.__cause__.errno == code
    assert str(err).startswith(f"could not save into {tmp_path}: {words}")
    assert (
        re.search(INTACT, str(err)) and fix in str(err) and "then save again, or save into another folder." in str(err)
    )
    assert contents(tmp_path) == before and hidden(tmp_path) == []
    assert_unlocked(tmp_path)


def test_an_error_that_is_not_an_os_error_is_left_as_it_is(tmp_path):
    before = old_files(tmp_path)
    with pytest.raises(ValueError, match="not a write"), AtomicFileGroup(tmp_path) as group:
        group.write_bytes("a.bin", b"new a")
        raise ValueError("not a write")
    assert contents(tmp_path) == before and hidden(tmp_path) == []


def test_safetensors_write_errors_are_read_as_the_os_errors_they_report():
    for text in (
        "Error while serializing: I/O error: File too large (os error 27)",  # safetensors 0.4 and later
        'Error while serializing: IoError(Os { code: 27, kind: FileTooLarge, message: "File too large" })',
    ):
        err = as_os_error(SafetensorError(text))
        assert isinstance(err, OSError) and (err.errno, err.strerror) == (errno.EFBIG, "File too large")
    assert as_os_error(SafetensorError("Error while serializing: non contiguous tensor")) is None


def test_a_failed_fsync_before_the_renames_replaces_nothing(tmp_path, monkeypatch):
    before = old_files(tmp_path)
    real_fsync = os.fsync

    def fsync(fd):
        if stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # (NFS reports a full server at fsync)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(CheckpointSaveError, match=INTACT), AtomicFileGroup(tmp_path) as group:
        group.write_bytes("a.bin", b"new a")
        group.write_bytes("b.bin", b"new b")
    assert contents(tmp_path) == before and hidden(tmp_path) == []
    assert_unlocked(tmp_path)


def test_a_failed_rename_says_which_files_were_replaced(tmp_path, monkeypatch):
    old_files(tmp_path)
    real_replace, done = os.replace, []

    def replace(src, dst):
        if done:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        done.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(CheckpointSaveError) as info, AtomicFileGroup(tmp_path) as group:
        group.write_bytes("a.bin", b"new a")
        group.write_bytes("b.bin", b"new b")
    assert "1 of its files (a.bin) were already renamed into place" in str(info.value)
    assert "Nothing in that folder was replaced" not in str(info.value)
    assert contents(tmp_path) == {"a.bin": b"new a", "b.bin": b"old b.bin"} and hidden(tmp_path) == []
    assert_unlocked(tmp_path)


def test_commit_fsyncs_the_folder_after_the_renames(tmp_path, monkeypatch):
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        info = os.fstat(fd)
        events.append(("fsync", "folder" if stat.S_ISDIR(info.st_mode) else "file", info.st_ino))
        real_fsync(fd)

    def replace(src, dst):
        events.append(("rename", Path(dst).name))
        real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    with AtomicFileGroup(tmp_path) as group:
        group.write_bytes("a.bin", b"a")
        group.write_bytes("b.bin", b"b")
    kinds = [event[:2] for event in events]
    assert kinds == [
        ("fsync", "file"),
        ("fsync", "file"),
        ("rename", "a.bin"),
        ("rename", "b.bin"),
        ("fsync", "folder"),
    ]
    assert events[-1][2] == os.stat(tmp_path).st_ino, "the folder fsynced is not the one the files went into"


def test_the_folder_fsync_is_skipped_where_folders_cannot_be_opened_or_fsynced(tmp_path, monkeypatch, caplog):
    real_open, real_fsync = os.open, os.fsync
    folder = str(tmp_path)

    def no_folder_open(path, flags, *args, **kwargs):  # Windows: a folder cannot be opened
        if os.fspath(path) == folder and not flags & os.O_CREAT:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), path)
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", no_folder_open)
    with AtomicFileGroup(tmp_path) as group:
        group.write_bytes("a.bin", b"a")
    monkeypatch.undo()
    for code, warned in ((errno.EINVAL, False), (errno.EIO, True)):  # a filesystem that cannot fsync folders; EIO

        def fsync(fd, code=code):
            if stat.S_ISDIR(os.fstat(fd).st_mode):
                raise OSError(code, os.strerror(code))
            real_fsync(fd)

        monkeypatch.setattr(os, "fsync", fsync)
        caplog.clear()
        with AtomicFileGroup(tmp_path) as group:
            group.write_bytes("a.bin", f"{code}".encode())
        assert ("could not fsync the folder" in caplog.text) == warned
        assert (tmp_path / "a.bin").read_bytes() == f"{code}".encode() and hidden(tmp_path) == []
