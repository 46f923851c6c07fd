"""One normalization for every skill: a new skill the kept statistics cannot represent is refused before it trains,
planned statistics let it train, and a stage that diverges stops without a checkpoint (issue 26).

The end-to-end case is the one a SmolVLA or pi0 user hits first, through the real ``lerobot-train``: skill A drives
action dimensions 0–6 and holds 7–14 at 0 (fingers kept open), skill B drives 7–14. With the default
``--policy.normalization_stats=checkpoint`` stage 2 kept A's statistics, whose std of dimensions 7–14 is 0, and trained
all its steps at a loss of ~1e15 without a word. The unit tests cover the check's arithmetic and the guard's.
"""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from train_cli import last_checkpoint, run_lerobot

from lerobot_orthoskill_envs import normalization, spec
from lerobot_policy_orthoskill import dataset_stats
from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
from lerobot_policy_orthoskill.stage import DivergenceGuard, StageDivergedError
from orthoskill_bench.fixtures.bases import write_tiny_base
from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset
from orthoskill_bench.studies.planned_stats import (
    ORTHOSKILL,
    TRAIN,
    action_mse,
    dataset_args,
    write_skills,
    zero_level,
)

#: The scenario's (``orthoskill_bench.studies.planned_stats``), at fewer steps.
STEPS = 300


# ---------------------------------------------------------------------- the check's arithmetic
def _stats(low, high, mean=None, std=None):
    low, high = np.asarray(low, float), np.asarray(high, float)
    return {
        "min": low,
        "max": high,
        "mean": (low + high) / 2 if mean is None else np.asarray(mean, float),
        "std": (high - low) / 4 if std is None else np.asarray(std, float),
    }


def test_a_dimension_held_still_that_moves_now_is_refused():
    kept = {"action": _stats([-1, 0, 0], [1, 0, 0])}
    new = {"action": _stats([-1, -0.5, 0], [1, 0.5, 0])}
    found = dataset_stats.compare(kept, new, ["action"], refuse_std=10, warn_std=2)
    assert [(m.kind, m.refused, m.dims) for m in found] == [("held_still", True, [1])]
    text = found[0].describe(10)
    assert "action dims 1" in text and "kept [0, 0], here [-0.5, 0.5]" in text and "~1e8" in text


def test_values_far_outside_the_kept_range_are_refused_and_a_mild_excess_warns():
    kept = {"s": _stats([0, 0, 0, 0], [1, 1, 1, 1], std=[0.25] * 4)}
    # dim 0 inside; dim 1 0.25 outside (1 std: fine); dim 2 1.0 outside (4 std: warn); dim 3 5.0 outside (20 std)
    new = {"s": _stats([0, 0, 0, 0], [1, 1.25, 2.0, 6.0])}
    found = dataset_stats.compare(kept, new, ["s"], refuse_std=10, warn_std=2)
    assert [(m.kind, m.refused, m.dims) for m in found] == [("outside", True, [3]), ("outside", False, [2])]
    assert found[0].excess_std[0] == pytest.approx(20.0) and found[1].excess_std[0] == pytest.approx(4.0)
    assert "up to 20.0 kept std outside the kept range (limit 10" in found[0].describe(10)


def test_statistics_without_min_max_span_three_stds_and_nan_is_refused():
    kept = {"s": {"mean": np.array([0.0, 0.0]), "std": np.array([1.0, 1.0])}}
    assert dataset_stats.kept_range(kept["s"])[1].tolist() == [3.0, 3.0]
    new = {"s": _stats([-2.5, float("nan")], [2.5, 1.0])}
    found = dataset_stats.compare(kept, new, ["s"], refuse_std=10, warn_std=2)
    assert [(m.kind, m.dims) for m in found] == [("not_finite", [1])]
    # with nothing kept (a first stage on its own statistics) only NaN/inf is refused
    assert [m.kind for m in dataset_stats.compare(None, new, ["s"], refuse_std=10, warn_std=2)] == ["not_finite"]


def test_dimension_lists_read_as_ranges():
    assert dataset_stats._dim_list([0, 1, 2, 5, 7, 8]) == "0-2, 5, 7-8"


def test_a_stats_file_is_read_in_lerobots_layout_and_bad_ones_are_named(tmp_path):
    good = tmp_path / "stats.json"
    good.write_text(json.dumps({"action": {"mean": [0.0, 1.0], "std": [1.0, 2.0]}}))
    assert dataset_stats.load_stats_file(good)["action"]["std"].tolist() == [1.0, 2.0]
    with pytest.raises(FileNotFoundError, match="does not exist"):
        dataset_stats.load_stats_file(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"action": [0.0, 1.0]}))
    with pytest.raises(ValueError, match="LeRobot's stats layout"):
        dataset_stats.load_stats_file(bad)
    from lerobot.configs import FeatureType, PolicyFeature

    features = {"action": PolicyFeature(FeatureType.ACTION, (3,))}
    with pytest.raises(ValueError, match=r"action.mean has 2 values for a feature of shape \(3,\)"):
        dataset_stats.check_covers(dataset_stats.load_stats_file(good), features, {"action": "MEAN_STD"}, "x")
    with pytest.raises(ValueError, match=r"lacks \['min', 'max'\]"):
        dataset_stats.check_covers(dataset_stats.load_stats_file(good), features, {"action": "MIN_MAX"}, "x")


@pytest.mark.parametrize("layout", normalization.LAYOUTS)
def test_the_bundled_robots_statistics_files_are_its_embodiment_constants(layout):
    """The packaged files hold exactly :func:`embodiment_stats` (``python -m lerobot_orthoskill_envs.normalization``
    rewrites them) and read as a ``--policy.stats_file``."""
    file = normalization.embodiment_stats_file(*layout)
    assert file.read_text() == normalization.stats_file_text(*layout)
    read, expected = dataset_stats.load_stats_file(file), normalization.embodiment_stats(*layout)
    for key in expected:
        for name in ("mean", "std"):
            np.testing.assert_allclose(read[key][name], expected[key][name], rtol=1e-6)


def test_the_options_are_checked(tmp_path):
    with pytest.raises(ValueError, match=r"--policy.stats_check must be one of 'refuse', 'warn' or 'skip'"):
        OrthoSkillConfig(stats_check="never")
    with pytest.raises(ValueError, match="not both"):
        OrthoSkillConfig(stats_file="a.json", stats_datasets=["b"])
    with pytest.raises(ValueError, match="stats_warn_std"):
        OrthoSkillConfig(stats_warn_std=20.0)
    with pytest.raises(ValueError, match="divergence_factor must be > 1"):
        OrthoSkillConfig(divergence_factor=0.5)


# ---------------------------------------------------------------------- the divergence guard
def _guard(window=5, factor=10.0):
    return DivergenceGuard("b", factor, window, 1e-3)


def test_the_guard_stops_a_nan_loss_at_once_and_names_the_step():
    guard = _guard()
    guard.observe(torch.tensor(1.0), 1)
    with pytest.raises(StageDivergedError, match=r"skill 'b' diverged at step 2 of this run: the training loss is nan"):
        guard.observe(torch.tensor(float("nan")), 2)


def test_the_guard_stops_a_loss_that_grows_past_the_factor_and_passes_a_noisy_decreasing_one():
    rng = np.random.default_rng(0)
    healthy = _guard()
    for step in range(1, 400):  # a decreasing loss with batch noise up to 3x, and single 30x spikes
        spike = 30.0 if step % 97 == 0 else 1.0
        healthy.observe(float(2.0 * math.exp(-step / 100) + 0.1) * float(rng.uniform(0.3, 3.0)) * spike, step)
    growing = _guard()
    with pytest.raises(StageDivergedError, match=r"median of its last 5 training losses is .*× the first step's"):
        for step in range(1, 100):
            growing.observe(1.0 if step <= 5 else 1.3 ** (step - 5), step)
    jumping = _guard()  # a learning rate that blows up the first update: stopped by step 3
    with pytest.raises(StageDivergedError, match="at step 3 "):
        for step, loss in enumerate([1.0, 1e4, 1e5, 1e6], start=1):
            jumping.observe(loss, step)


def test_the_guard_stops_a_step_that_left_weights_nan():
    guard = _guard()
    guard.check_parameters([torch.ones(3), torch.zeros(2)], 1)
    with pytest.raises(StageDivergedError, match="left trainable weights NaN/inf"):
        guard.check_parameters([torch.ones(3), torch.tensor([0.0, float("inf")])], 2)


# ---------------------------------------------------------------------- end to end, through lerobot-train
def _train(kind: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return run_lerobot("train", *TRAIN, *args, kind=kind, check=check)


def _digests(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture(scope="module", params=["smolvla", "pi0"])
def runs(request, tmp_path_factory):
    kind = request.param
    root = tmp_path_factory.mktemp(f"norm_{kind}")
    base = write_tiny_base(kind, root, image_size=32)
    data = root / "data"
    write_skills(data)
    write_skill_dataset(
        data / "broken",
        "flip",
        repo_id="orthoskill/broken",
        episodes=4,
        frames=20,
        state_dim=spec.STATE_DIM,
        action_dim=spec.ACTION_DIM,
        cameras=spec.CAMERAS,
        nan_from_episode=1,  # episode 0 is clean: the gradient passes of the guarded run read it alone
    )
    out = root / "out"
    first = ["--policy.type=orthoskill", f"--policy.base_path={base}", *ORTHOSKILL]
    # 1. The default: skill A alone sets the statistics, then B is refused before it trains.
    _train(
        kind,
        *first,
        "--policy.skill=skill_a",
        *dataset_args(data, "skill_a"),
        f"--output_dir={out / 'a'}",
        "--steps=10",
    )
    refused = _train(
        kind,
        f"--policy.path={last_checkpoint(out / 'a')}",
        "--policy.skill=skill_b",
        *dataset_args(data, "skill_b"),
        f"--output_dir={out / 'b_refused'}",
        f"--steps={STEPS}",
        check=False,
    )
    # 2. Planned statistics: A's stage takes both datasets' statistics, B's stage keeps them.
    planned = f"--policy.stats_datasets=[{data / 'skill_a'},{data / 'skill_b'}]"
    stage_a = _train(
        kind,
        *first,
        "--policy.skill=skill_a",
        planned,
        *dataset_args(data, "skill_a"),
        f"--output_dir={out / 'pa'}",
        f"--steps={STEPS}",
    )
    before = _digests(last_checkpoint(out / "pa"))
    stage_b = _train(
        kind,
        f"--policy.path={last_checkpoint(out / 'pa')}",
        "--policy.skill=skill_b",
        *dataset_args(data, "skill_b"),
        f"--output_dir={out / 'pb'}",
        f"--steps={STEPS}",
    )
    # 2b. Planned from a file (LeRobot's layout) that A's actions pass mildly: trains, with a warning on record.
    mild = json.loads((data / "skill_a" / "meta" / "stats.json").read_text())
    action = mild["action"]
    action["max"][0] = action["max"][0] - 3.0 * action["std"][0]  # A's dim 0 reaches 3 stds past this max
    (root / "mild_stats.json").write_text(json.dumps({k: mild[k] for k in ("action", "observation.state")}))
    warned = _train(
        kind,
        *first,
        "--policy.skill=skill_a",
        f"--policy.stats_file={root / 'mild_stats.json'}",
        *dataset_args(data, "skill_a"),
        f"--output_dir={out / 'mild'}",
        "--steps=10",
    )
    # 3. The reference: the same learner on B alone from the base, with the same statistics (nothing to keep).
    alone = [*first, "--policy.skill=skill_b", planned, *dataset_args(data, "skill_b"), f"--output_dir={out / 'b'}"]
    _train(kind, *alone, f"--steps={STEPS}")
    # 4. A broken recording: refused by the check; with the check skipped at a later stage (kept statistics, finite)
    #    and the gradient passes on its clean episode, the guard stops the first NaN loss.
    nan_refused = _train(
        kind,
        *first,
        "--policy.skill=broken",
        *dataset_args(data, "broken"),
        f"--output_dir={out / 'nan'}",
        "--steps=40",
        check=False,
    )
    nan_guarded = _train(  # from planned statistics (finite), so only the NaN frames make a NaN loss
        kind,
        f"--policy.path={last_checkpoint(out / 'pa')}",
        "--policy.skill=broken",
        *dataset_args(data, "broken"),
        f"--output_dir={out / 'nan_off'}",
        "--steps=40",
        "--policy.stats_check=skip",
        "--policy.grad_episodes=[0]",
        check=False,
    )
    # 5. A learning rate that diverges, at stage 2: stopped, no checkpoint, stage 1's checkpoint untouched.
    diverged = _train(
        kind,
        f"--policy.path={last_checkpoint(out / 'pa')}",
        "--policy.skill=skill_b",
        "--policy.optimizer_lr=30",
        *dataset_args(data, "skill_b"),
        f"--output_dir={out / 'diverged'}",
        "--steps=200",
        "--save_freq=200",
        check=False,
    )
    orthoskill = Path(sys.executable).with_name("orthoskill")
    return {
        "kind": kind,
        "data": data,
        "out": out,
        "refused": refused,
        "warned": warned,
        "stage_a": stage_a,
        "stage_b": stage_b,
        "nan_refused": nan_refused,
        "nan_guarded": nan_guarded,
        "diverged": diverged,
        "stage_a_digests": (before, _digests(last_checkpoint(out / "pa"))),
        "verify_a": subprocess.run([str(orthoskill), "verify", str(last_checkpoint(out / "pa"))], capture_output=True),
        "info_b": subprocess.run(
            [str(orthoskill), "info", "--json", str(last_checkpoint(out / "pb"))], capture_output=True, text=True
        ),
    }


@pytest.mark.slow
def test_the_default_refuses_a_skill_that_moves_what_the_first_held_still(runs):
    result = runs["refused"]
    assert result.returncode != 0
    error = result.stderr[result.stderr.rindex("DatasetStatisticsError") :]
    assert "dataset 'orthoskill/skill_b'" in error and "does not fit the normalization statistics" in error
    assert "action dims 7-14 were held still" in error and "kept [0, 0], here [" in error
    for way in ("--policy.stats_datasets=", "--policy.stats_file=", "--policy.normalization_stats=dataset"):
        assert way in error
    assert "Nothing was trained or written." in error
    assert not (runs["out"] / "b_refused").exists()


@pytest.mark.slow
def test_with_planned_statistics_b_learns_as_training_on_b_alone_does_and_a_is_kept(runs):
    """B after A comes near what the same learner reaches on B alone with the same statistics, well below what a kept
    std of 0 gives (predicting 0), and A's error stays. (LeRobot's plain full fine-tuning learns B further in as many
    steps: the adapter's capacity, not the normalization; ``python -m orthoskill_bench.studies.planned_stats``.)"""
    kind, data, out = runs["kind"], runs["data"], runs["out"]
    assert "normalizing ['action', 'observation.state'] with planned statistics" in runs["stage_a"].stderr
    assert "keeping the checkpoint's normalization statistics" in runs["stage_b"].stderr
    a_first = action_mse(last_checkpoint(out / "pa"), data / "skill_a", "orthoskill/skill_a", kind)
    a_after = action_mse(last_checkpoint(out / "pb"), data / "skill_a", "orthoskill/skill_a", kind)
    b_after = action_mse(last_checkpoint(out / "pb"), data / "skill_b", "orthoskill/skill_b", kind)
    b_alone = action_mse(last_checkpoint(out / "b"), data / "skill_b", "orthoskill/skill_b", kind)
    b_zero = zero_level(data, "skill_b")
    print(f"{kind}: A {a_first:.4f} -> {a_after:.4f}; B {b_after:.4f}, alone {b_alone:.4f}, zero {b_zero:.4f}")
    # measured at 300 steps: SmolVLA B 0.069 / alone 0.059 / zero 0.154, A 0.0569 -> 0.0575; pi0 0.093 / 0.063 /
    # 0.154, A 0.0566 -> 0.0603; pi0 on its own optimizer preset (clip 1.0, weight decay 0.01, betas 0.9/0.95, since
    # issue 38) 0.100 / 0.060 / 0.154, A 0.0567 -> 0.0600. What B lacks against "alone" is the room A's bases keep
    # (the method's protection).
    assert b_after <= 1.8 * b_alone and b_after <= 0.75 * b_zero
    assert a_after <= 1.1 * a_first + 1e-3


@pytest.mark.slow
def test_a_mild_excess_over_a_planned_file_warns_and_trains(runs):
    assert "lie up to 3.0 kept std outside the kept range (warning at 2" in runs["warned"].stderr
    record = json.loads((last_checkpoint(runs["out"] / "mild") / "orthoskill_state.json").read_text())["stage"]
    normalization = record["record"]["metadata"]["normalization"]
    assert normalization["source"] == "stats_file" and normalization["path"].endswith("mild_stats.json")
    assert len(normalization["warnings"]) == 1 and "action dims 0 " in normalization["warnings"][0]


@pytest.mark.slow
def test_info_shows_the_statistics_and_where_they_came_from(runs):
    summary = json.loads(runs["info_b"].stdout)["normalization"]
    assert summary["record"]["source"] == "checkpoint"
    assert summary["record"]["origin"]["source"] == "stats_datasets"
    assert summary["from"].startswith("the datasets [") and str(runs["data"] / "skill_b") in summary["from"]
    assert set(summary["features"]) == {"action", "observation.state"}
    assert (
        summary["features"]["action"]["dims"] == spec.ACTION_DIM and summary["features"]["action"]["held_still"] == ""
    )


@pytest.mark.slow
def test_a_nan_recording_is_refused_and_with_the_check_skipped_the_guard_stops_it(runs):
    refused = runs["nan_refused"]
    assert refused.returncode != 0 and "action dims 0 hold NaN or inf in this dataset" in refused.stderr
    assert "fix the recording" in refused.stderr and not (runs["out"] / "nan").exists()
    guarded = runs["nan_guarded"]
    assert guarded.returncode != 0 and "StageDivergedError: skill 'broken' diverged at step" in guarded.stderr
    assert "the training loss is nan" in guarded.stderr
    assert not (runs["out"] / "nan_off" / "checkpoints").exists()


@pytest.mark.slow
def test_a_diverging_learning_rate_stops_the_stage_and_keeps_the_previous_checkpoint(runs):
    diverged = runs["diverged"]
    assert diverged.returncode != 0 and "StageDivergedError: skill 'skill_b' diverged at step" in diverged.stderr
    assert "no checkpoint was written from here" in diverged.stderr
    assert not (runs["out"] / "diverged" / "checkpoints").exists()
    before, after = runs["stage_a_digests"]
    assert before == after and runs["verify_a"].returncode == 0
