"""Committed warm bases (orthoskill_bench.warm_base): an exported base installs into a fresh workdir as the trained
one loads, without lerobot-train; a changed setting, a tampered file or other warm-up demos are never used."""

from __future__ import annotations

import json
import logging
import shutil

import pytest
import torch

from orthoskill_bench import train, warm_base
from orthoskill_bench.config import BenchConfig, base_key, config_hash
from orthoskill_bench.data import bench_data
from orthoskill_bench.run import prepare_base

CHECKPOINT = ("warmup", "run", "checkpoints", "last", "pretrained_model")


@pytest.fixture
def committed(tmp_path, monkeypatch):
    """A committed-bases folder of the test's own (never the package's), and lerobot-train forbidden."""
    folder = tmp_path / "warm_bases"
    monkeypatch.setattr(warm_base, "COMMITTED_DIR", folder)
    # the export refuses uncommitted code; these tests run in any checkout (test_a_dirty_checkout_... checks that)
    monkeypatch.setattr(warm_base, "git_state", lambda: {"commit": "0" * 40, "uncommitted_changes": False})
    return folder


def no_training(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("lerobot-train ran")

    monkeypatch.setattr(train, "run_lerobot_train", refuse)


def smoke(workdir, **overrides) -> BenchConfig:
    return BenchConfig(preset="smoke", workdir=workdir, **{"warmup_steps": 2, **overrides})


def state_dict(checkpoint):
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    return XVLAPolicy.from_pretrained(checkpoint).state_dict()


def assert_same_weights(a, b) -> None:
    a, b = state_dict(a), state_dict(b)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a), [k for k in a if not torch.equal(a[k], b[k])]


def test_every_committed_base_passes_its_checks():
    """The package's own copies (CI catches one that git mangled: an end-of-line conversion, an LFS pointer)."""
    folders = sorted(p for p in warm_base.COMMITTED_DIR.glob("*") if p.is_dir())
    for folder in folders:
        assert warm_base.check(folder, folder.name)[1] == [], folder
    # the default's base is among them, so its runs skip the warm-up (re-export it with
    # `python -m orthoskill_bench.warm_base --preset=quick` when a setting or the vocabulary changes its hash)
    default = warm_base.recipe_hash(BenchConfig(preset="quick"))
    assert default in {folder.name for folder in folders}, f"no committed warm base for the quick preset ({default})"


def test_this_checkout_records_the_warm_up_demos_the_committed_base_was_trained_on(tmp_path):
    """The first episodes of each warm-up task, recorded here as the quick preset records them, are the committed
    base's at the install's tolerance: a changed task or expert fails here, not silently at a user's install."""
    import numpy as np

    from lerobot_orthoskill_envs.record import record_dataset
    from orthoskill_bench.data import WARMUP_SEED_OFFSET
    from orthoskill_bench.keys import demo_arrays

    cfg = BenchConfig(preset="quick")
    arrays, tasks = warm_base.read_demos(warm_base.committed_folder(cfg) / warm_base.DEMOS_FILE)
    per_task, kept = 2, []
    for task_index in range(len(tasks)):
        episodes = np.unique(arrays["episode_index"][arrays["task_index"] == task_index])
        kept += list(episodes[:per_task])
    rows = np.isin(arrays["episode_index"], kept)
    reference = {k: v[rows] for k, v in arrays.items()}
    renumber = {old: new for new, old in enumerate(kept)}
    reference["episode_index"] = np.array([renumber[e] for e in reference["episode_index"]])
    record_dataset(
        tmp_path / "warmup",
        "orthoskill/warmup",
        list(cfg.warmup_tasks),
        per_task,
        cfg.image_size,
        cfg.seed + WARMUP_SEED_OFFSET,
        obs_type=cfg.recorded_obs_type,
        progress=False,
    )
    assert warm_base.compare_demos((reference, tasks), demo_arrays(tmp_path / "warmup")) == []


# ---------------------------------------------------------------------- fast: a stand-in for the trained base
def fake_demos(shift=0.0, frames=6, tasks=("reach the green target",)):
    """Demos as :func:`orthoskill_bench.keys.demo_arrays` reads them: two episodes of one task."""
    import numpy as np

    rng = np.random.default_rng(0)
    arrays = {
        "episode_index": np.repeat([0, 1], frames // 2),
        "frame_index": np.tile(np.arange(frames // 2), 2),
        "task_index": np.zeros(frames, dtype=np.int64),
        "observation.state": rng.standard_normal((frames, 4)).astype(np.float32),
        "action": rng.standard_normal((frames, 3)).astype(np.float32) + np.float32(shift),
    }
    return arrays, list(tasks)


def test_the_demos_compare_at_the_documented_tolerance():
    reference = fake_demos()
    assert warm_base.compare_demos(reference, fake_demos()) == []
    assert warm_base.compare_demos(reference, fake_demos(shift=warm_base.DEMO_TOLERANCE / 10)) == []
    assert "action up to 0.001" in warm_base.compare_demos(reference, fake_demos(shift=1e-3))[0]
    assert "tasks" in warm_base.compare_demos(reference, fake_demos(tasks=("tap the red button",)))[0]
    assert "frames" in warm_base.compare_demos(reference, fake_demos(frames=8))[0]


@pytest.fixture
def fake_trained(tmp_path, monkeypatch, committed):
    """A base folder laid out as prepare_base leaves a trained one (the init copied as its checkpoint, so no
    lerobot-train), and a fixed fingerprint for the warm-up demos (none are recorded)."""
    from orthoskill_bench.fixtures.tiny_bases import write_xvla_base
    from orthoskill_bench.run import build_bench_xvla

    monkeypatch.setattr(warm_base, "demo_arrays", lambda root: fake_demos())
    cfg = smoke(tmp_path / "w1")
    folder = warm_base.base_folder(cfg)
    write_xvla_base(build_bench_xvla(cfg, folder, cfg.seed), folder / "init", embodiment_normalization=True)
    checkpoints = folder / "warmup" / "run" / "checkpoints"
    shutil.copytree(folder / "init", checkpoints / "000002" / "pretrained_model")
    config = checkpoints / "000002" / "pretrained_model" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "pretrained_path": str(folder / "init")}, indent=4))
    (checkpoints / "last").symlink_to("000002")
    record = {
        "entry": "lerobot.scripts.lerobot_train",
        "args": [
            f"--policy.path={folder / 'init'}",
            f"--dataset.root={bench_data(cfg).warmup_root}",
            f"--output_dir={folder / 'warmup' / 'run'}",
        ],
        "env": {},
        "seconds": 1.5,
        "checkpoint": str(folder.joinpath(*CHECKPOINT)),
    }
    (folder / "warmup" / "stage.json").write_text(json.dumps(record))
    (bench_data(cfg).warmup_root / "meta").mkdir(parents=True)
    (bench_data(cfg).warmup_root / "meta" / "info.json").write_text("{}")
    return cfg


def test_the_export_is_relocatable_and_installs_as_the_trained_base(fake_trained, committed, tmp_path, monkeypatch):
    cfg = fake_trained
    exported = warm_base.export(cfg, command="python -m orthoskill_bench.warm_base --preset=smoke")
    digest = config_hash(base_key(cfg))
    assert exported == committed / digest
    recipe = json.loads((exported / "recipe.json").read_text())
    assert recipe["hash"] == digest and recipe["base_key"] == json.loads(json.dumps(base_key(cfg), default=str))
    assert recipe["train_seconds"] == 1.5 and recipe["preset"] == "smoke" and recipe["step_dir"] == "000002"
    assert {"lerobot", "torch"} <= set(recipe["versions"])
    files = sorted(p.relative_to(exported).as_posix() for p in exported.rglob("*") if p.is_file())
    assert files == sorted([*recipe["files"], "recipe.json"])
    assert "pretrained_model/train_config.json" not in files and "pretrained_model/model.safetensors" in files
    for path in exported.rglob("*.json"):  # nothing of the exporting workdir in what loads
        if path.name != "recipe.json":
            assert str(tmp_path) not in path.read_text(), path

    no_training(monkeypatch)
    other = smoke(tmp_path / "w2")
    checkpoint = prepare_base(other, bench_data(other))
    folder = warm_base.base_folder(other)
    assert checkpoint == folder.joinpath(*CHECKPOINT) and checkpoint.resolve().parent.name == "000002"
    marker = json.loads((folder / "warmup" / "stage.json").read_text())
    assert marker["committed_base"] == digest and marker["seconds"] == 0.0 and marker["trained_seconds"] == 1.5
    assert not (folder / "warmup" / "train.log").exists() and (folder / "init" / "config.json").exists()
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["tokenizer_name"] == str(folder / "tokenizer") and config["pretrained_path"] == str(folder / "init")
    # the json files as a training in this workdir writes them: the trained ones with the workdir swapped
    trained = cfg.workdir.joinpath("base", digest, *CHECKPOINT)
    for name in warm_base.RELOCATED:
        expected = (trained / name).read_text().replace(str(cfg.workdir), str(other.workdir))
        assert (checkpoint / name).read_text() == expected, name
    assert_same_weights(checkpoint, trained)
    assert prepare_base(other, bench_data(other)) == checkpoint  # a second run reuses it


def test_a_changed_setting_or_a_bad_copy_trains_as_before(fake_trained, committed, tmp_path, monkeypatch, caplog):
    exported = warm_base.export(fake_trained)
    no_training(monkeypatch)
    # another base_key: no copy for it, nothing installed, prepare_base trains
    changed = smoke(tmp_path / "w2", warmup_steps=3)
    assert warm_base.install(changed) is None
    with pytest.raises(AssertionError, match="lerobot-train ran"):
        prepare_base(changed, bench_data(changed))

    other = smoke(tmp_path / "w3")
    weights = exported / "pretrained_model" / "model.safetensors"
    original = weights.read_bytes()
    weights.write_bytes(original[:-1] + bytes([original[-1] ^ 1]))  # one bit
    with caplog.at_level(logging.WARNING, logger=warm_base.__name__):
        assert warm_base.install(other) is None
    assert "fails its checks" in caplog.text and "model.safetensors does not match its sha256" in caplog.text
    assert not (warm_base.base_folder(other) / "warmup").exists()
    weights.write_bytes(original)

    (exported / "tokenizer" / "tokenizer.json").unlink()
    assert warm_base.check(exported, exported.name)[1] == ["tokenizer/tokenizer.json is missing"]
    shutil.copytree(exported, committed / "0123456789ab")  # a copy under another key's name
    assert "its recipe is for base_key" in warm_base.check(committed / "0123456789ab", "0123456789ab")[1][0]
    (committed / "0123456789ab" / "recipe.json").write_text("[]")
    assert warm_base.check(committed / "0123456789ab", "0123456789ab")[1] == [
        "recipe.json is not a recipe (no files listed)"
    ]


def test_other_warm_up_demos_are_not_the_ones_it_was_trained_on(fake_trained, committed, tmp_path, monkeypatch, caplog):
    warm_base.export(fake_trained)
    other = smoke(tmp_path / "w2")
    demos = bench_data(other).warmup_root
    (demos / "meta").mkdir(parents=True)
    (demos / "meta" / "info.json").write_text("{}")
    monkeypatch.setattr(warm_base, "demo_arrays", lambda root: fake_demos(shift=1e-3))
    with caplog.at_level(logging.WARNING, logger=warm_base.__name__):
        assert warm_base.install(other, data=bench_data(other)) is None
    assert "other warm-up demos" in caplog.text


def test_use_committed_base_false_trains_over_an_installed_copy(fake_trained, committed, tmp_path, monkeypatch):
    warm_base.export(fake_trained)
    other = smoke(tmp_path / "w2")
    assert warm_base.install(other)["committed_base"] == config_hash(base_key(other))
    with pytest.raises(warm_base.WarmBaseError, match="installed from a committed copy"):
        warm_base.export(other)
    no_training(monkeypatch)
    other.use_committed_base = False  # (the BenchConfig field)
    with pytest.raises(AssertionError, match="lerobot-train ran"):
        prepare_base(other, bench_data(other))
    assert not (warm_base.base_folder(other) / "warmup" / "stage.json").exists()
    # a base trained here is never replaced by the committed copy
    assert warm_base.install(fake_trained) is None and not warm_base.discard(warm_base.base_folder(fake_trained))


# ---------------------------------------------------------------------- slow: lerobot-train's base, end to end
@pytest.mark.slow
def test_a_trained_base_exports_and_a_fresh_workdir_loads_it_without_lerobot_train(committed, tmp_path, monkeypatch):
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    from orthoskill_bench.data import prepare_data
    from orthoskill_bench.run import stage_batches

    args = ["--preset=smoke", "--warmup_steps=2", "--jobs=1", f"--workdir={tmp_path / 'w1'}"]
    assert warm_base.main(args) == 0  # records the warm-up demos, trains the base with lerobot-train, exports it
    first = smoke(tmp_path / "w1")
    trained = warm_base.base_folder(first).joinpath(*CHECKPOINT)
    exported = committed / config_hash(base_key(first))
    recipe = json.loads((exported / "recipe.json").read_text())
    assert recipe["command"] == "python -m orthoskill_bench.warm_base " + " ".join(args)
    assert recipe["train_seconds"] > 0 and "--steps=2" in recipe["lerobot_train"]
    size = sum(p.stat().st_size for p in exported.rglob("*") if p.is_file())
    assert size < 2_000_000, size

    no_training(monkeypatch)
    second = smoke(tmp_path / "w2", jobs=1)
    data = prepare_data(second, progress=False, part="warmup")  # its own recording: the same demos
    checkpoint = prepare_base(second, data)
    folder = warm_base.base_folder(second)
    assert json.loads((folder / "warmup" / "stage.json").read_text())["committed_base"] == exported.name
    assert not (folder / "warmup" / "train.log").exists()
    assert_same_weights(checkpoint, trained)

    def load(path, dataset):
        config = PreTrainedConfig.from_pretrained(path)
        pre, post = make_pre_post_processors(config, pretrained_path=str(path))
        batch = stage_batches(second, path, dataset, pre)[0]
        policy = XVLAPolicy.from_pretrained(path).eval()
        torch.manual_seed(0)
        with torch.no_grad():
            actions = post(policy.predict_action_chunk(batch))
        return batch, actions

    (batch_a, actions_a), (batch_b, actions_b) = load(trained, bench_data(first).warmup), load(checkpoint, data.warmup)
    assert batch_a.keys() == batch_b.keys()
    for key, value in batch_a.items():
        if isinstance(value, torch.Tensor):
            assert torch.equal(value, batch_b[key]), key
        else:
            assert value == batch_b[key], key
    assert torch.equal(actions_a, actions_b)


def test_a_checkout_with_uncommitted_changes_does_not_export(fake_trained, monkeypatch):
    for state in (None, {"commit": "0" * 40, "uncommitted_changes": True}):
        monkeypatch.setattr(warm_base, "git_state", lambda state=state: state)
        with pytest.raises(warm_base.WarmBaseError, match="committed code only"):
            warm_base.export(fake_trained)
        assert not any(warm_base.COMMITTED_DIR.glob("*"))
