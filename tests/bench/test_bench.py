"""orthoskill-bench: a tiny end-to-end run (2 skills, few steps and rollouts), its cache, config and protocol."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from orthoskill_bench import libero
from orthoskill_bench.cli import main
from orthoskill_bench.config import PRESETS, BenchConfig
from orthoskill_bench.methods import METHODS

TINY = [
    "--orderings=[[press_red_first,slide_left]]",
    "--methods=[orthoskill,orthoskill_paper,routed_lora_bank,keeplora,seqlora,ewc,olora,joint,single,base]",
    "--episodes=2",
    "--heldout_episodes=1",
    "--warmup_episodes=2",
    "--warmup_steps=6",
    "--stage_steps=6",
    "--eval_rollouts=2",
    "--heldout_frames=6",
    "--grad_max_batches=2",
    "--jobs=2",
]


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("bench")
    assert main([f"--workdir={workdir}", *TINY]) == 0
    return workdir


def results(workdir):
    return json.loads((workdir / "report" / "results.json").read_text())


def test_the_run_writes_the_report_the_plots_and_a_rerun_recording(bench):
    report = (bench / "report" / "report.md").read_text()
    for section in (
        "## Main table",
        "## Ablation",
        "## Thresholds and subspace occupancy",
        "## Router",
        "## Footprint and latency",
    ):
        assert section in report, section
    for name in (
        "success_matrices.png",
        "retention_matrices.png",
        "average_over_stages.png",
        "sor_curves.png",
        "routing_confusion.png",
        "rollouts.rrd",
    ):
        assert (bench / "report" / name).stat().st_size > 0, name
    assert "OrthoSkill vs SeqLoRA" in report  # the verdicts are computed and written
    assert "Final SR 95 % interval" in report and "**Differences outside the intervals**" in report
    assert "Single skill (each alone from the warm base)" in report


def test_matrices_have_the_paper_layout(bench):
    summary = results(bench)["summary"]["methods"]
    assert set(summary) == {
        "orthoskill",
        "orthoskill_paper",
        "routed_lora_bank",
        "keeplora",
        "seqlora",
        "ewc",
        "olora",
        "joint",
        "single",
        "base",
    }
    for name, entry in summary.items():  # every success rate carries its 95 % Wilson interval
        low, high = entry["final_sr_ci"]["ci95"]
        assert 0 <= low <= entry["final_sr_ci"]["rate"] <= high <= 1, name
    assert set(summary["single"]["per_skill_sr"]) == {"press_red_first", "slide_left"}
    for name in ("orthoskill", "orthoskill_paper", "routed_lora_bank", "keeplora", "seqlora", "ewc", "olora"):
        for key in ("success_matrices", "retention_matrices"):
            (matrix,) = summary[name][key]
            matrix = np.asarray(matrix, dtype=float)
            assert matrix.shape == (2, 2) and math.isnan(matrix[0, 1]), (name, key)
            assert np.isfinite(matrix[np.tril_indices(2)]).all()
        assert set(summary[name]["metrics"]) == {"fwt", "nbt", "auc", "final_sr"}
    confusion = np.asarray(summary["orthoskill"]["routing_confusion"][0])
    assert confusion.shape == (2, 2) and np.allclose(confusion.sum(axis=1), 1.0)
    assert summary["orthoskill"]["floats_per_skill"] > 0 and "routing_confusion" not in summary["keeplora"]
    sor = summary["orthoskill_paper"]["sor_curves"][0]
    assert set(sor) == {"vlm", "action_head"} and all(len(v) == 2 for v in sor.values())
    assert sor["vlm"][1] >= sor["vlm"][0]  # bases only grow
    # the default's ActionHead is routed per skill: its only shared adapters are the VLM's
    assert summary["orthoskill"]["sor_curves"][0]["action_head"] == [0.0, 0.0]
    bank = summary["routed_lora_bank"]
    assert (
        bank["floats_per_skill"]
        > summary["orthoskill"]["floats_per_skill"]
        > summary["orthoskill_paper"]["floats_per_skill"]
    )
    assert set(summary["joint"]["per_skill_sr"]) == {"press_red_first", "slide_left"}


def test_a_second_run_reuses_everything_and_a_lost_stage_is_redone(bench):
    stage = next((bench / "runs").glob("*/seqlora/order0/2_slide_left"))
    kept = {p: p.stat().st_mtime for p in (bench / "runs").rglob("stage.json") if p.parent != stage}
    (stage / "stage.json").unlink()  # as if the run was killed during this stage
    assert main([f"--workdir={bench}", *TINY]) == 0
    assert (stage / "stage.json").exists()
    assert all(p.stat().st_mtime == t for p, t in kept.items())


def test_config_presets_and_errors():
    quick = BenchConfig()
    assert quick.preset == "quick" and {"orthoskill", "keeplora", "seqlora", "peft_osf", "joint"} <= set(quick.methods)
    assert len(quick.orderings) == 1 and len(BenchConfig(preset="full").orderings) == 3
    assert set(BenchConfig(preset="full").methods) == set(METHODS)
    # the default runs the CPU suite; `full` the paper's four real-world skills with their warm-up, unchanged
    from lerobot_orthoskill_envs.spec import CPU_SKILLS, CPU_WARMUP_TASKS, PAPER_SKILLS, PAPER_WARMUP_TASKS

    full = BenchConfig(preset="full")
    assert quick.skills == list(CPU_SKILLS) and quick.warmup_tasks == list(CPU_WARMUP_TASKS)
    assert full.skills == list(PAPER_SKILLS) and full.warmup_tasks == list(PAPER_WARMUP_TASKS)
    assert full.stage_steps == 3000 and all(set(o) == set(PAPER_SKILLS) for o in full.orderings)
    assert set(BenchConfig(preset="smoke").skills) <= set(CPU_SKILLS)
    assert BenchConfig(stage_steps=7).stage_steps == 7 and BenchConfig().stage_steps == PRESETS["quick"]().stage_steps
    with pytest.raises(ValueError, match="--preset"):
        BenchConfig(preset="huge")
    with pytest.raises(ValueError, match="unknown methods"):
        BenchConfig(methods=["lora++"])
    with pytest.raises(ValueError, match="distinct skills"):
        BenchConfig(orderings=[["flip", "flip"]])
    with pytest.raises(ValueError, match="same skills"):
        BenchConfig(orderings=[["flip", "pick"], ["flip", "push"]])
    assert main(["--preset=huge"]) == 2
    # the default runs every baseline of the paper's main table with 20 rollouts per cell;
    # CI's smoke preset the same methods
    assert {
        "orthoskill",
        "orthoskill_paper",
        "routed_lora_bank",
        "keeplora",
        "seqlora",
        "inclora",
        "ewc",
        "olora",
        "peft_osf",
        "joint",
        "single",
        "base",
    } == set(quick.methods)
    assert quick.eval_rollouts >= 20 and BenchConfig(preset="smoke").methods == quick.methods
    with pytest.raises(ValueError, match="--spread"):
        BenchConfig(spread=0.0)
    with pytest.raises(ValueError, match="--action_noise"):
        BenchConfig(action_noise=0.5)
    # noise-injected demos are other demos, for the same base (the base never sees the skills' demos)
    from orthoskill_bench.config import base_key, config_hash, data_key

    plain, noisy = BenchConfig(action_noise=0.0), BenchConfig(action_noise=0.01)
    assert config_hash(data_key(noisy)) != config_hash(data_key(plain)) and base_key(noisy) == base_key(plain)
    with pytest.raises(ValueError, match="--warmup_tasks"):
        BenchConfig(warmup_tasks=["flip"])  # a skill is not a warm-up task
    with pytest.raises(ValueError, match="cannot exceed --chunk_size"):
        BenchConfig(chunk_size=4, n_action_steps=5)


def test_osf_runs_through_lerobot_train_without_lora_keys():
    from lerobot.policies.pretrained import PreTrainedPolicy
    from peft import PeftType

    from orthoskill_bench.lerobot_train_compat import drop_foreign_peft_keys

    overrides = {"method_type": "OSF", "r": 16, "target_modules": "x", "lora_alpha": None}
    drop_foreign_peft_keys()
    osf = PreTrainedPolicy._preprocess_peft_cli_overrides(None, overrides, PeftType.OSF)
    lora = PreTrainedPolicy._preprocess_peft_cli_overrides(None, overrides, PeftType.LORA)
    assert "r" not in osf and osf["target_modules"] == "x" and lora["r"] == 16


def test_libero_protocol_is_the_papers():
    assert {g: len(t) for g, t in libero.SKILL_GROUPS.items()} == {"OpenClose": 4, "PickPlace": 4, "Turn": 2}
    instructions = [t for tasks in libero.SKILL_GROUPS.values() for t in tasks]
    assert len(set(instructions)) == 10
    assert libero.ORDERINGS[0] == ("OpenClose", "PickPlace", "Turn") and len(set(libero.ORDERINGS)) == 3
    assert all(sorted(o) == sorted(libero.SKILL_GROUPS) for o in libero.ORDERINGS)
    episodes = [
        (0, ["Turn on the stove"]),
        (1, ["open the microwave"]),
        (2, ["turn off  the stove"]),
        (3, ["put the bowl on the stove"]),
    ]
    assert libero.episodes_for(episodes, "Turn") == [0, 2] and libero.episodes_for(episodes, "OpenClose") == [1]
    with pytest.raises(ValueError, match="unknown skill group"):
        libero.episodes_for(episodes, "Pour")
    commands = libero.stage_commands(
        libero.ORDERINGS[0], "lib/ds", "base", {"OpenClose": [1], "PickPlace": [5], "Turn": [0, 2]}
    )
    assert "--policy.type=orthoskill" in commands[0] and "--policy.grad_episodes=[0,2]" in commands[2]
    assert (
        "--policy.path=out/libero/OpenClose-PickPlace-Turn/PickPlace/checkpoints/last/pretrained_model" in commands[2]
    )


def test_the_regularizer_states_are_written_and_read_by_the_next_stage(bench):
    from safetensors.torch import load_file

    ewc = load_file(next((bench / "runs").glob("*/ewc/order0/1_press_red_first")) / "regularizer.safetensors")
    olora = load_file(next((bench / "runs").glob("*/olora/order0/2_slide_left")) / "regularizer.safetensors")
    fisher = [k for k in ewc if k.startswith("fisher/")]
    assert fisher and all(f"anchor/{k[7:]}" in ewc for k in fisher) and all(bool((ewc[k] >= 0).all()) for k in fisher)
    past = [k for k in olora if k.startswith("past_A/")]
    assert past and all(olora[k].shape[0] == 2 * 8 for k in past)  # two skills' A, rank 8 each
    # EWC anchors the velocity decoder too: the peft baselines train it in full (peft's modules_to_save)
    assert "fisher/model.transformer.action_decoder.fc.weight" in ewc
    second = json.loads((next((bench / "runs").glob("*/ewc/order0/2_slide_left")) / "stage.json").read_text())
    assert second["entry"] == "orthoskill_bench.regularizers"
    assert second["env"]["ORTHOSKILL_BENCH_REGULARIZER_STATE"].endswith("1_press_red_first/regularizer.safetensors")


def test_penalties_vanish_at_the_anchor_and_grow_away_from_it():
    import torch

    from orthoskill_bench import regularizers as reg

    assert reg.lora_key("base_model.model.vlm.q.lora_A.default.weight") == "vlm.q.lora_A.weight"
    assert reg.lora_key("base_model.model.vlm.q.lora_B.weight") == "vlm.q.lora_B.weight"
    decoder = "base_model.model.model.transformer.action_decoder.modules_to_save.default.fc.weight"
    assert reg.lora_key(decoder) == "model.transformer.action_decoder.fc.weight"
    theta = {"l.lora_A.weight": torch.ones(2, 4), "l.lora_B.weight": torch.ones(4, 2)}
    state = {f"fisher/{k}": torch.full_like(v, 2.0) for k, v in theta.items()} | {
        f"anchor/{k}": v.clone() for k, v in theta.items()
    }
    assert float(reg.penalty("ewc", theta, state, 10.0)) == 0.0
    moved = {k: v + 0.5 for k, v in theta.items()}
    assert float(reg.penalty("ewc", moved, state, 10.0)) == pytest.approx(0.5 * 10 * 2 * 0.25 * 16)
    past = {"past_A/l.lora_A.weight": torch.eye(4)[:2]}  # rows e0, e1
    orthogonal = {"l.lora_A.weight": torch.eye(4)[2:]}
    assert float(reg.penalty("olora", orthogonal, past, 100.0)) == 0.0
    assert float(reg.penalty("olora", {"l.lora_A.weight": torch.eye(4)[:2]}, past, 100.0)) == pytest.approx(200.0)
    with pytest.raises(ValueError, match="the regularizer must be one of 'ewc' or 'olora', got 'l2'"):
        reg.penalty("l2", theta, state, 1.0)


def test_command_line_lists_parse_even_if_draccus_was_left_in_json_mode(capsys):
    import draccus

    # LeRobot's loaders switch draccus to JSON in a (not thread-safe) context manager; a race can leave it there
    with draccus.config_type("json"):
        assert main(["--methods=[lora++]"]) == 2
    assert "unknown methods ['lora++']" in capsys.readouterr().err


def test_the_lora_stage_from_the_base_is_trained_once_and_shared(bench):
    """SeqLoRA's, EWC's and O-LoRA's first stages and the single-skill row are one recipe: one lerobot-train run."""
    (shared,) = (bench / "runs").glob("*/shared/lora_press_red_first")
    assert (shared / "stage.json").exists()
    runs = bench / "runs" / shared.parent.parent.name
    raw = results(bench)["raw"]
    firsts = {raw["continual"][m][0]["stages"][0]["checkpoint"] for m in ("seqlora", "ewc", "olora")}
    assert firsts == {str(shared / "run" / "checkpoints" / "last" / "pretrained_model")}
    assert raw["single"]["single"]["checkpoint"]["press_red_first"] in firsts
    assert not (runs / "seqlora" / "order0" / "1_press_red_first" / "train.log").exists()
    assert (
        runs / "ewc" / "order0" / "1_press_red_first" / "regularizer.safetensors"
    ).exists()  # EWC's own state after it


def test_the_peft_baselines_train_the_velocity_decoder_and_carry_it_to_the_next_skill(bench):
    """The decoder is peft's ``modules_to_save`` in every peft stage (LoRA cannot adapt it), and SeqLoRA's second
    stage trains on from the first one's copy."""
    import torch
    from safetensors.torch import load_file

    from orthoskill_bench.train import last_checkpoint

    key = "base_model.model.model.transformer.action_decoder.fc.weight"
    runs = next((bench / "runs").glob("*/shared/lora_press_red_first")).parent.parent
    first = last_checkpoint(runs / "shared" / "lora_press_red_first" / "run")
    second = last_checkpoint(runs / "seqlora" / "order0" / "2_slide_left" / "run")
    first_adapter, second_adapter = (load_file(c / "adapter_model.safetensors") for c in (first, second))
    assert key in first_adapter and key in second_adapter and not torch.equal(first_adapter[key], second_adapter[key])
    config = json.loads((second / "adapter_config.json").read_text())
    assert config["modules_to_save"] == ["model.transformer.action_decoder"]


def test_every_method_trains_with_x_vlas_optimizer_groups(bench):
    """Each stage's saved optimizer (lerobot-train's training_state) is X-VLA's AdamW preset: the same groups, betas
    and lr ratio for orthoskill, the peft rows and the joint row; the orthoskill stages' VLM group is not empty."""
    stages = sorted(bench.glob("runs/*/**/checkpoints/last/training_state/optimizer_param_groups.json"))
    assert len(stages) >= 8, stages
    seen = {}
    for path in stages:
        groups = {g["name"]: g for g in json.loads(path.read_text())}
        assert set(groups) <= {"vlm", "soft_prompts", "other"} and "other" in groups, path
        assert all(tuple(g["betas"]) == (0.9, 0.99) for g in groups.values()), path
        if "vlm" in groups:
            assert groups["vlm"]["initial_lr"] == pytest.approx(0.1 * groups["other"]["initial_lr"]), path
        seen[path.relative_to(bench).parts[2]] = set(groups)
    # (the joint row trains every parameter, so X-VLA's soft prompts too, in their own group)
    assert seen["orthoskill"] == seen["seqlora"] == {"vlm", "other"} and {"vlm", "other"} <= seen["joint"]


def test_wilson_intervals_and_separated_pairs():
    from orthoskill_bench.report import separated_pairs, wilson_interval

    low, high = wilson_interval(16, 20)
    assert low == pytest.approx(0.584, abs=1e-3) and high == pytest.approx(0.919, abs=1e-3)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0
    methods = {
        "a": {"final_sr_ci": {"ci95": [0.6, 0.9]}},
        "b": {"final_sr_ci": {"ci95": [0.1, 0.4]}},
        "c": {"final_sr_ci": {"ci95": [0.3, 0.7]}},
    }
    assert separated_pairs(methods) == [("a", "b")]


def test_the_verdict_on_final_sr_calls_overlapping_intervals_a_draw():
    from orthoskill_bench.report.summary import honesty_notes

    def method(label, sr, ci):
        retention = {"final_fvu": {"mean": 0.1}, "final_fvu_median": 0.1, "mean_increase": {"mean": 0.1}}
        return {
            "label": label,
            "metrics": {"final_sr": {"mean": sr}},
            "final_sr_ci": {"ci95": ci},
            "retention": retention,
        }

    notes = honesty_notes(
        {
            "methods": {
                "orthoskill": method("OrthoSkill", 0.3125, [0.22, 0.42]),
                "seqlora": method("SeqLoRA", 0.25, [0.17, 0.36]),
                "keeplora": method("KeepLoRA", 0.0375, [0.01, 0.10]),
            }
        }
    )
    seq = next(n for n in notes if "vs SeqLoRA" in n)
    keep = next(n for n in notes if "vs KeepLoRA" in n)
    assert "cannot be told apart from it on Final SR (+6.2 points, within the 95 % intervals)" in seq
    assert "beats it on Final SR" not in seq
    assert "beats it on Final SR (+27.5 points, outside the 95 % intervals)" in keep
    assert "velocity decoder frozen" in keep and "frozen" not in seq  # a verdict that rests on a frozen decoder


def test_obs_type_is_an_enum_checked_once_and_keys_the_caches_as_a_string_did():
    import draccus

    from lerobot_orthoskill_envs.spec import ObsType
    from orthoskill_bench.config import config_hash, data_key, warmup_data_key

    with draccus.config_type("yaml"):
        cfg = draccus.parse(BenchConfig, args=["--obs_type=pixels_agent_pos"])
    assert cfg.obs_type is ObsType.PIXELS_AGENT_POS and cfg.recorded_obs_type is ObsType.PIXELS_AGENT_POS_ENV_STATE
    assert BenchConfig(obs_type="pixels_agent_pos").obs_type is ObsType.PIXELS_AGENT_POS  # from Python too
    assert BenchConfig().recorded_obs_type is ObsType.PIXELS_AGENT_POS_OBJECTS
    assert json.dumps(cfg.to_dict()["obs_type"]) == '"pixels_agent_pos"'
    with pytest.raises(ValueError, match="--obs_type"):
        BenchConfig(obs_type="pixels_agent_pos_env_state")  # an env observation, but not one a run can use
    with pytest.raises(SystemExit), draccus.config_type("yaml"):  # argparse: "invalid choice ... (choose from ...)"
        draccus.parse(BenchConfig, args=["--obs_type=bogus"])
    # the hashes of the settings name the cached demos: the same as with obs_type as a str (pinned for the CPU
    # suite's smoke preset; a change here means every cached dataset, and the committed warm bases, are remade)
    smoke = BenchConfig(preset="smoke")
    as_str = [{**key(smoke), "obs_type": smoke.obs_type.value} for key in (data_key, warmup_data_key)]
    assert [config_hash(key) for key in as_str] == [config_hash(data_key(smoke)), config_hash(warmup_data_key(smoke))]
    assert (config_hash(data_key(smoke)), config_hash(warmup_data_key(smoke))) == ("6f0aacc1e357", "e1df06b2b81e")


def test_atomic_writes_leave_the_previous_file_and_no_temporaries_on_error(tmp_path, monkeypatch):
    from lerobot_orthoskill.files import AtomicFileGroup
    from orthoskill_bench.common import atomic_write_text, dump_json

    target = tmp_path / "sub" / "result.json"
    dump_json(target, {"x": np.float32(0.5)}, default=float)
    assert target.read_text() == json.dumps({"x": 0.5}, indent=2)

    def half_written(self, name: str, data: bytes) -> None:
        with open(self.path(name), "wb") as handle:
            handle.write(data[:1])
        raise OSError("disk full")

    monkeypatch.setattr(AtomicFileGroup, "write_bytes", half_written)
    with pytest.raises(OSError, match="disk full"):
        atomic_write_text(target, "new")
    assert target.read_text() == json.dumps({"x": 0.5}, indent=2)
    assert [p.name for p in target.parent.iterdir()] == ["result.json"]
