"""Every cached benchmark result is keyed by what changes it: a changed setting or source reruns what it affects,
and nothing else."""

from __future__ import annotations

import json
import logging

import pytest

from orthoskill_bench import keys, train
from orthoskill_bench.cli import main


def fake_stage(monkeypatch):
    """lerobot-train replaced by a stand-in that writes a checkpoint and counts its runs."""
    runs = []

    def run(args, log, threads=None, extra_env=None):
        output = next(a.split("=", 1)[1] for a in args if a.startswith("--output_dir="))
        checkpoint = train.last_checkpoint(train.Path(output))
        checkpoint.mkdir(parents=True)
        (checkpoint / "model.safetensors").write_bytes(b"weights %d" % len(runs))
        log.write_text("ok")
        runs.append(args)
        return "fake"

    monkeypatch.setattr(train, "run_lerobot_train", run)
    return runs


def test_a_stage_reruns_when_its_key_changes_and_says_which_fields(tmp_path, monkeypatch, caplog):
    runs = fake_stage(monkeypatch)
    args = [f"--output_dir={tmp_path / 'stage' / 'run'}", "--steps=5"]
    key = {"args": args, "threads": 1, "sources": {"core": "a"}}
    first = train.train_stage(tmp_path / "stage", args, key=key)
    assert not first["reused"] and len(runs) == 1
    assert train.train_stage(tmp_path / "stage", args, key=dict(key))["reused"] and len(runs) == 1
    with caplog.at_level(logging.WARNING, logger=train.__name__):
        again = train.train_stage(tmp_path / "stage", args, key={**key, "sources": {"core": "b"}})
    assert not again["reused"] and len(runs) == 2
    assert "trained again" in caplog.text and "sources.core" in caplog.text
    # a stage finished without a key (an older run) is not trusted either
    record = json.loads((tmp_path / "stage" / "stage.json").read_text())
    del record["key"]
    (tmp_path / "stage" / "stage.json").write_text(json.dumps(record))
    assert not train.train_stage(tmp_path / "stage", args, key=key)["reused"] and len(runs) == 3


def test_a_stage_key_holds_the_content_of_its_start_and_its_demos(tmp_path):
    from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

    start = tmp_path / "start"
    start.mkdir()
    (start / "model.safetensors").write_bytes(b"a")
    (start / "config.json").write_text("{}")
    data = write_skill_dataset(tmp_path / "data", "flip", episodes=2, frames=6)
    args = [f"--policy.path={start}", f"--dataset.root={tmp_path / 'data'}", "--steps=5"]
    key = keys.stage_key(args, 1, None, ("core", "plugin"))
    assert keys.stage_key(list(args), 1, None, ("core", "plugin")) == key
    assert set(key["sources"]) == {"core", "plugin"} and set(key["inputs"]) == {"policy.path", "dataset.root"}
    assert keys.stage_key(args, 2, None, ("core", "plugin")) != key  # threads
    assert keys.stage_key(args, 1, None, ()) != key  # the sources it runs
    state = tmp_path / "regularizer.safetensors"
    state.write_bytes(b"fisher")
    regularized = keys.stage_key(args, 1, {"ORTHOSKILL_BENCH_REGULARIZER_STATE": str(state)}, ())
    state.write_bytes(b"other fisher")
    assert keys.stage_key(args, 1, {"ORTHOSKILL_BENCH_REGULARIZER_STATE": str(state)}, ()) != regularized
    (start / "model.safetensors").write_bytes(b"b")  # other weights at the same path: an earlier stage changed
    assert keys.stage_key(args, 1, None, ("core", "plugin")) != key
    assert data is not None


def test_sources_are_digested_per_package_and_follow_their_files(tmp_path, monkeypatch):
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("x = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    keys.source_digest.cache_clear()
    first = keys.source_digest("pkg")
    (package / "__init__.py").write_text("x = 2\n")
    keys.source_digest.cache_clear()
    assert keys.source_digest("pkg") != first
    keys.source_digest.cache_clear()
    assert len({keys.source_digest(name) for name in keys.PACKAGES}) == 3


def test_changed_fields_name_the_difference():
    assert keys.changed_fields({"a": 1, "b": {"c": 2}}, {"a": 1, "b": {"c": 3}}) == ["b.c"]
    assert keys.changed_fields(None, {"a": 1}) == ["key (none stored)"]


# ---------------------------------------------------------------------- end to end: what reruns
TINY = [
    "--orderings=[[press_red_first,slide_left]]",
    "--methods=[orthoskill,seqlora,base]",
    "--episodes=2",
    "--heldout_episodes=1",
    "--warmup_episodes=2",
    "--warmup_steps=4",
    "--stage_steps=4",
    "--eval_rollouts=1",
    "--heldout_frames=4",
    "--grad_max_batches=2",
    "--jobs=2",
    "--rerun=false",
]


def cache(workdir):
    return json.loads((workdir / "report" / "results.json").read_text())["raw"]["cache"]


@pytest.mark.slow
def test_a_changed_setting_or_source_reruns_what_it_affects_and_nothing_else(tmp_path, monkeypatch):
    workdir = tmp_path / "bench"
    assert main([f"--workdir={workdir}", *TINY]) == 0
    first = cache(workdir)
    # orthoskill's two stages, the LoRA stage 1 that SeqLoRA shares, SeqLoRA's stage 2 (the warm-up is the base's)
    assert first["stages_trained"] == 4 and first["stages_reused"] == 0
    assert first["cells_reused"] == 0 and first["cells_computed"] > 0

    assert main([f"--workdir={workdir}", *TINY]) == 0  # nothing changed: nothing reruns
    again = cache(workdir)
    assert again["stages_trained"] == 0 and again["cells_computed"] == 0
    assert again["cells_reused"] == first["cells_computed"]

    # the core's sources change: orthoskill's stages and cells rerun, SeqLoRA's and the base's do not
    real = keys.source_digest

    def changed(package):
        return "changed" if package == "core" else real(package)

    monkeypatch.setattr(keys, "source_digest", changed)
    assert main([f"--workdir={workdir}", *TINY]) == 0
    core = cache(workdir)
    assert core["stages_trained"] == 2 and core["stages_reused"] == 2
    assert 0 < core["cells_computed"] < first["cells_computed"]
    monkeypatch.setattr(keys, "source_digest", real)

    # another spread: new demos for the skills (not the warm-up), so every skill stage and cell reruns, the base stays
    assert main([f"--workdir={workdir}", *TINY, "--spread=0.4"]) == 0
    spread = cache(workdir)
    assert spread["stages_trained"] == 4 and spread["stages_reused"] == 0
    results = json.loads((workdir / "report" / "results.json").read_text())["raw"]
    assert results["warm_base"]["this_run"] is False


def test_the_longest_rows_start_first():
    from orthoskill_bench.config import BenchConfig
    from orthoskill_bench.methods import METHODS
    from orthoskill_bench.run import Pipeline, longest_first

    cfg = BenchConfig()
    pipeline = Pipeline(cfg, progress=False)
    steps = {name: pipeline.single_steps(METHODS[name]) for name in ("joint", "base")}
    assert steps == {"joint": cfg.joint_step_factor * cfg.stage_steps * len(cfg.skills), "base": 0}
    tasks = [("seqlora", None, 3200), ("orthoskill", None, 3200), ("joint", None, steps["joint"]), ("base", None, 0)]
    assert [t[0] for t in longest_first(tasks)] == ["joint", "seqlora", "orthoskill", "base"]
