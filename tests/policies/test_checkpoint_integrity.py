"""Checkpoint integrity on real files: damaged bytes, files of another save, saves killed at each rename, stale
temporaries, a folder without LeRobot's processor files. No mocks: the damage is done to files a real save wrote,
and the kills are real ``SIGKILL``s of a process in the middle of ``save_pretrained``."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap

import pytest
from xvla_helpers import save_mid_skill

from lerobot_orthoskill.files import file_digest
from lerobot_orthoskill.state import STATE_JSON, STATE_TENSORS, AdapterState, OrthoSkillStateError
from lerobot_policy_orthoskill.checkpoint import MODEL_FILE, STAGING_PREFIX
from lerobot_policy_orthoskill.cli import main as orthoskill_main
from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

TENSOR_FILES = (MODEL_FILE, STATE_TENSORS)


@pytest.fixture(scope="module")
def saves(tmp_path_factory):
    """Two saves of one model: ``a`` (mid-skill "flip": consolidated bases in the state) and ``b`` (a reload of
    ``a`` saved again: the same model under another save id), and a folder holding ``a`` plus its processors."""
    root = tmp_path_factory.mktemp("integrity")
    save_mid_skill(root, "a")
    OrthoSkillPolicy.from_pretrained(root / "a").save_pretrained(root / "b")
    return {"root": root, "a": root / "a", "b": root / "b"}


def copy(source, target):
    shutil.copytree(source, target)
    return target


def flip_bytes(path, count=64):
    """Invert ``count`` bytes in the middle of ``path`` (inside the tensor data of a safetensors file)."""
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + count] = bytes(b ^ 0xFF for b in data[middle : middle + count])
    path.write_bytes(bytes(data))


def load(folder):
    return OrthoSkillPolicy.from_pretrained(folder)


@pytest.mark.parametrize("name", TENSOR_FILES)
def test_flipped_bytes_in_a_tensor_file_are_refused_naming_the_file(saves, tmp_path, name):
    folder = copy(saves["a"], tmp_path / "damaged")
    flip_bytes(folder / name)
    with pytest.raises(OrthoSkillStateError, match=rf"{name} is corrupted: its content does not match .*re-download"):
        load(folder)
    assert orthoskill_main(["verify", str(folder)]) == 2


def test_a_truncated_tensor_file_is_refused_with_its_size(saves, tmp_path):
    folder = copy(saves["a"], tmp_path / "truncated")
    data = (folder / MODEL_FILE).read_bytes()
    (folder / MODEL_FILE).write_bytes(data[:-100])
    with pytest.raises(OrthoSkillStateError, match=rf"{MODEL_FILE} is corrupted: it has {len(data) - 100} bytes"):
        load(folder)


def test_an_edited_state_json_is_refused(saves, tmp_path):
    folder = copy(saves["a"], tmp_path / "edited")
    meta = json.loads((folder / STATE_JSON).read_text())
    meta["num_experts"] += 1  # valid JSON, a plausible value: only the content digest tells
    (folder / STATE_JSON).write_text(json.dumps(meta, indent=2))
    with pytest.raises(OrthoSkillStateError, match=rf"{STATE_JSON} is corrupted: its content does not match"):
        load(folder)


@pytest.mark.parametrize("name", TENSOR_FILES)
def test_a_tensor_file_of_another_save_is_refused_as_such(saves, tmp_path, name):
    folder = copy(saves["a"], tmp_path / "mixed")
    shutil.copy2(saves["b"] / name, folder / name)  # same model, same shapes: only the save id tells
    with pytest.raises(OrthoSkillStateError, match=rf"{name} is from another save .*use a folder written by one save"):
        load(folder)


def test_a_basis_that_is_not_orthonormal_is_refused_even_with_matching_digests(saves, tmp_path):
    folder = copy(saves["a"], tmp_path / "garbage_basis")
    state = AdapterState.read(folder / STATE_JSON, folder / STATE_TENSORS)
    key = next(k for k in sorted(state.tensors) if k.startswith("consolidated/model.") and state.tensors[k].shape[1])
    state.tensors[key][3, 0] = 2.4e5  # what the flipped bytes did to a basis entry
    state.write(folder, digests={MODEL_FILE: file_digest(folder / MODEL_FILE)})  # digests of the garbage: consistent
    with pytest.raises(OrthoSkillStateError, match=rf"the basis '{key}' is not orthonormal \(defect"):
        load(folder)


def test_a_state_written_before_digests_still_loads(saves, tmp_path):
    folder = copy(saves["a"], tmp_path / "format1")
    meta = json.loads((folder / STATE_JSON).read_text())
    del meta["integrity"]
    meta["format_version"] = 1
    (folder / STATE_JSON).write_text(json.dumps(meta, indent=2))
    assert [r.name for r in load(folder).adapter.skills] == ["flip"]
    report = subprocess.run(
        [sys.executable, "-m", "lerobot_policy_orthoskill.cli", "verify", str(folder)], capture_output=True, text=True
    )
    assert "digests: none (written before format 2)" in report.stdout
    # without digests the save ids still tell a model file of another save
    shutil.copy2(saves["b"] / MODEL_FILE, tmp_path / "model_of_b")
    shutil.copy2(folder / MODEL_FILE, tmp_path / "model_of_a")
    shutil.copy2(tmp_path / "model_of_b", folder / MODEL_FILE)
    with pytest.raises(OrthoSkillStateError, match=f"{MODEL_FILE} is from another save"):
        load(folder)
    shutil.copy2(tmp_path / "model_of_a", folder / MODEL_FILE)
    # a format-2 state that lost its digests is damaged, not old
    meta["format_version"] = 2
    (folder / STATE_JSON).write_text(json.dumps(meta, indent=2))
    with pytest.raises(OrthoSkillStateError, match="lacks its integrity block"):
        load(folder)


# A save into ``target`` that SIGKILLs itself after ``renames`` of its files were renamed into place (the staging
# folder's config.json moving to a temporary is not one of them), or with -1 at its first rename of any kind (while
# it writes: the staging folder is still there). The rename order is config.json, model.safetensors,
# orthoskill_state.safetensors, orthoskill_state.json.
KILLED_SAVE = textwrap.dedent(
    """
    import os, signal, sys
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    source, target, renames = sys.argv[1], sys.argv[2], int(sys.argv[3])
    policy = OrthoSkillPolicy.from_pretrained(source)
    real_replace, done = os.replace, [0]

    def replace(src, dst):
        if renames < 0:
            os.kill(os.getpid(), signal.SIGKILL)
        if not os.path.basename(dst).startswith("."):
            if done[0] == renames:
                os.kill(os.getpid(), signal.SIGKILL)
            done[0] += 1
        real_replace(src, dst)

    os.replace = replace
    policy.save_pretrained(target)
    """
)


def killed_save(source, target, renames):
    result = subprocess.run(
        [sys.executable, "-c", KILLED_SAVE, str(source), str(target), str(renames)], capture_output=True, text=True
    )
    assert result.returncode == -signal.SIGKILL, result.stderr[-3000:]


def leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


@pytest.mark.parametrize(
    ("renames", "outcome"),
    [
        (-1, "a"),  # killed while writing: save a, plus the temporaries and the staging folder
        (0, "a"),  # every file written, none renamed: the folder still holds save a, plus temporaries
        (1, "a"),  # config.json only (the same config): still save a
        (2, f"{MODEL_FILE} is from another save"),
        (3, f"{STATE_TENSORS} is from another save"),
    ],
)
def test_a_save_killed_between_renames_never_loads_mixed(saves, tmp_path, renames, outcome):
    folder = copy(saves["a"], tmp_path / "ckpt")
    killed_save(saves["b"], folder, renames)
    left = leftovers(folder)
    assert any(name.endswith(".tmp") for name in left)
    assert any(name.startswith(STAGING_PREFIX) for name in left) == (renames < 0)
    if outcome == "a":
        policy = load(folder)
        assert (
            json.loads((folder / STATE_JSON).read_text())["save_id"]
            == json.loads((saves["a"] / STATE_JSON).read_text())["save_id"]
        )
        assert [r.name for r in policy.adapter.skills] == ["flip"]
    else:
        with pytest.raises(OrthoSkillStateError, match=outcome):
            load(folder)
    assert leftovers(folder) == [], "the load removed the killed save's temporaries"
    # the next save into the folder repairs it
    load(saves["b"]).save_pretrained(folder)
    assert [r.name for r in load(folder).adapter.skills] == ["flip"] and leftovers(folder) == []


def test_the_next_save_removes_a_killed_saves_temporaries_and_nothing_else(saves, tmp_path):
    folder = copy(saves["a"], tmp_path / "ckpt")
    killed_save(saves["b"], folder, 0)
    stale = leftovers(folder)
    assert {name.split(".tmp")[0].rsplit(".", 1)[0] for name in stale if name.endswith(".tmp")} == {
        ".config.json",
        f".{MODEL_FILE}",
        f".{STATE_TENSORS}",
        f".{STATE_JSON}",
    }
    # not ours: a user's files that merely look alike stay
    for name in (".notes.tmp", f".{MODEL_FILE}.bak", "model.safetensors.tmp"):
        (folder / name).write_text("keep me")
    load(saves["b"]).save_pretrained(folder)
    assert sorted(p.name for p in folder.iterdir() if p.name.startswith(".") or p.suffix == ".tmp") == sorted(
        [".notes.tmp", f".{MODEL_FILE}.bak", "model.safetensors.tmp"]
    )


HOLD_LOCK = textwrap.dedent(
    """
    import fcntl, os, sys, time
    fd = os.open(sys.argv[1], os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX)
    print("locked", flush=True)
    sys.stdin.readline()
    """
)


@pytest.mark.skipif(os.name != "posix", reason="folder locks are POSIX flock")
def test_a_load_leaves_the_temporaries_of_a_live_save_alone(saves, tmp_path):
    folder = copy(saves["a"], tmp_path / "ckpt")
    live = folder / f".{MODEL_FILE}.abc123.tmp"  # as if another process were writing it now
    live.write_bytes(b"partial")
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(folder)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        load(folder)
        assert live.exists(), "a load removed a temporary while a save held the folder"
    finally:
        holder.communicate("\n", timeout=30)
    load(folder)
    assert not live.exists()


def test_verify_reports_a_complete_an_incomplete_and_a_damaged_checkpoint(saves, tmp_path, capsys):
    folder = copy(saves["a"], tmp_path / "ckpt")
    assert orthoskill_main(["verify", str(folder)]) == 1  # save_pretrained alone writes no processor files
    out = capsys.readouterr().out
    assert "INCOMPLETE: policy_preprocessor.json is missing" in out
    assert f"ok {MODEL_FILE}" in out and f"ok {STATE_TENSORS}" in out and "subspace bases orthonormal" in out
    assert orthoskill_main(["info", str(folder)]) == 0
    info = capsys.readouterr().out
    assert "policy_preprocessor.json: MISSING" in info and "integrity: xxh3_128 digests of model.safetensors" in info
    policy = load(folder)
    from lerobot.policies.factory import make_pre_post_processors

    pre, post = make_pre_post_processors(policy.config, dataset_stats=None)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    assert orthoskill_main(["verify", "--json", str(folder)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report["verified_files"]) == set(TENSOR_FILES) and report["missing_processor_files"] == []
    assert report["max_orthonormality_defect"] < 1e-4
    stale = folder / f".{MODEL_FILE}.x1y2z3.tmp"
    stale.write_bytes(b"partial")
    assert orthoskill_main(["verify", "--json", str(folder)]) == 0
    assert json.loads(capsys.readouterr().out)["stale_temporaries"] == [stale.name] and stale.exists()
    flip_bytes(folder / STATE_TENSORS)
    assert orthoskill_main(["verify", str(folder)]) == 2
    assert f"{STATE_TENSORS} is corrupted" in capsys.readouterr().err


def test_every_file_of_a_save_carries_its_save_id(saves):
    from safetensors import safe_open

    save_id = json.loads((saves["a"] / STATE_JSON).read_text())["save_id"]
    with safe_open(str(saves["a"] / MODEL_FILE), framework="pt") as handle:
        assert handle.metadata()["orthoskill_save_id"] == save_id
    with safe_open(str(saves["a"] / STATE_TENSORS), framework="pt") as handle:
        assert handle.metadata()["save_id"] == save_id
    assert set(json.loads((saves["a"] / STATE_JSON).read_text())["integrity"]["files"]) == set(TENSOR_FILES)


@pytest.mark.parametrize("extra", [0, 1, 4097])
def test_file_digest_in_windows_is_the_digest_of_the_whole(tmp_path, extra, monkeypatch):
    """The digest read through one memory-map window after another (so a model's pages are not all resident at
    once) is the one-shot digest of the bytes, across window boundaries and for an empty file."""
    import mmap

    import lerobot_orthoskill.files as files

    monkeypatch.setattr(files, "DIGEST_WINDOW_BYTES", mmap.ALLOCATIONGRANULARITY)
    for size in (0, 3 * mmap.ALLOCATIONGRANULARITY + extra):
        data = os.urandom(size)
        path = tmp_path / f"{size}.bin"
        path.write_bytes(data)
        assert files.file_digest(path) == files.bytes_digest(data)
