"""Bad input: a clear error that names the problem and the fix, and nothing written."""

from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
from train_cli import ORTHOSKILL, dataset_args, run_train

from lerobot_orthoskill import SubspaceCapacityWarning
from lerobot_orthoskill.state import OrthoSkillStateError
from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, write_skill_dataset, write_xvla_base

FAST = {"lora_rank": 4, "n_basis": 4, "grad_max_batches": 2, "device": "cpu"}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad")
    base = write_xvla_base(build_tiny_xvla(root), root / "base")
    for skill in ("flip", "pick"):
        write_skill_dataset(root / "data" / skill, skill, episodes=2, frames=12)
    write_skill_dataset(root / "data" / "arm7", "push", repo_id="orthoskill/arm7", episodes=1, frames=12, action_dim=7)
    features = {
        "observation.images.wrist": {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (15,), "names": None},
    }
    LeRobotDataset.create(
        "orthoskill/empty", fps=10, features=features, root=root / "data" / "empty", use_videos=False
    ).finalize()
    nan = LeRobotDataset.create(
        "orthoskill/nan", fps=10, features=features, root=root / "data" / "nan", use_videos=False
    )
    for _ in range(12):
        nan.add_frame(
            {
                "observation.images.wrist": np.zeros((32, 32, 3), np.uint8),
                "observation.state": np.zeros(8, np.float32),
                "action": np.full(15, np.nan, np.float32),
                "task": "flip the cup upright",
            }
        )
    nan.save_episode()
    nan.finalize()
    flip = OrthoSkillPolicy(
        OrthoSkillConfig(base_path=str(base), skill="flip", **FAST), dataset_meta=meta(root, "flip")
    )
    flip.save_pretrained(root / "ckpt_flip")
    return {"root": root, "base": base, "ckpt": root / "ckpt_flip"}


def meta(root, name):
    return LeRobotDatasetMetadata(f"orthoskill/{name}", root=root / "data" / name)


def snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def stage(world, name, skill, **overrides):
    config = OrthoSkillConfig.from_pretrained(world["ckpt"])
    config.skill = skill
    for key, value in overrides.items():
        setattr(config, key, value)
    return OrthoSkillPolicy.from_pretrained(
        world["ckpt"], config=config, dataset_meta=meta(world["root"], name), resume=False
    )


def test_dataset_with_another_action_space_is_refused(world):
    before = snapshot(world["ckpt"])
    with pytest.raises(ValueError, match=r"does not fit this policy: action is \(7,\) in the dataset but \(15,\)"):
        stage(world, "arm7", "push")
    assert snapshot(world["ckpt"]) == before


def test_a_skill_name_already_in_the_checkpoint_needs_resume_or_overwrite(world, tmp_path):
    with pytest.raises(
        ValueError, match=r"already has a skill named 'flip'.*--resume=true.*--policy.overwrite_skill=true"
    ):
        stage(world, "pick", "flip")
    policy = stage(world, "pick", "pick")
    policy.save_pretrained(tmp_path / "two")
    config = OrthoSkillConfig.from_pretrained(tmp_path / "two")
    config.skill, config.overwrite_skill = "flip", True
    again = OrthoSkillPolicy.from_pretrained(
        tmp_path / "two", config=config, dataset_meta=meta(world["root"], "flip"), resume=False
    )
    assert [r.name for r in again.adapter.skills] == ["flip@0", "pick"] and again.current_skill == "flip"
    assert again.adapter.decoder.has_routing_basis.tolist() == [False, True, False]


def test_resume_with_another_skill_is_refused(world):
    config = OrthoSkillConfig.from_pretrained(world["ckpt"])
    config.skill = "pick"
    with pytest.raises(ValueError, match=r"--resume=true continues the checkpoint's open skill \('flip'\)"):
        OrthoSkillPolicy.from_pretrained(
            world["ckpt"], config=config, dataset_meta=meta(world["root"], "pick"), resume=True
        )


def test_training_without_a_skill_name_is_refused(world):
    with pytest.raises(ValueError, match=r"--policy.skill is required"):
        OrthoSkillPolicy(
            OrthoSkillConfig(base_path=str(world["base"]), **FAST), dataset_meta=meta(world["root"], "flip")
        )
    with pytest.raises(ValueError, match="not a usable skill name"):
        OrthoSkillConfig(skill="flip@2")


def test_empty_dataset_is_refused(world):
    with pytest.raises(ValueError, match="has no frames: a skill cannot be learned from an empty dataset"):
        OrthoSkillPolicy(
            OrthoSkillConfig(base_path=str(world["base"]), skill="x", **FAST), dataset_meta=meta(world["root"], "empty")
        )


def test_non_finite_data_is_refused_before_anything_trains(world):
    # the dataset's statistics show it first (every base, every stage); with that check skipped, the gradient pass
    refused = r"dataset 'orthoskill/nan' .* cannot be normalized:\n  - action dims 0-\d+ hold NaN or inf"
    with pytest.raises(ValueError, match=refused):
        OrthoSkillPolicy(
            OrthoSkillConfig(base_path=str(world["base"]), skill="x", **FAST), dataset_meta=meta(world["root"], "nan")
        )
    with pytest.raises(ValueError, match=r"pre-skill gradient pass over 'orthoskill/nan'.*NaN/inf"):
        OrthoSkillPolicy(
            OrthoSkillConfig(base_path=str(world["base"]), skill="x", stats_check="skip", **FAST),
            dataset_meta=meta(world["root"], "nan"),
        )


def test_a_base_without_a_role_map_is_refused(tmp_path):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    act = ACTPolicy(
        ACTConfig(
            input_features={
                "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
                "observation.environment_state": PolicyFeature(FeatureType.ENV, (4,)),
            },
            output_features={"action": PolicyFeature(FeatureType.ACTION, (15,))},
            pretrained_backbone_weights=None,
            dim_model=32,
            n_encoder_layers=1,
            n_decoder_layers=1,
            chunk_size=4,
            n_action_steps=4,
            dim_feedforward=64,
            use_vae=False,
            device="cpu",
        )
    )
    act.save_pretrained(tmp_path / "act")
    before = snapshot(tmp_path / "act")
    with pytest.raises(ValueError, match="write a role map"):
        OrthoSkillPolicy(OrthoSkillConfig(base_path=str(tmp_path / "act"), device="cpu"))
    assert snapshot(tmp_path / "act") == before


def test_capacity_warning_when_a_role_fills_up(world, tmp_path):
    policy = stage(world, "pick", "pick", sor_warn_limit=0.0)
    with pytest.warns(SubspaceCapacityWarning, match="subspaces are .* full"):
        policy.save_pretrained(tmp_path / "full")


def test_a_checkpoint_of_another_base_is_refused(world, tmp_path):
    config = OrthoSkillConfig.from_pretrained(world["ckpt"])
    config.lora_rank = 8
    with pytest.raises(OrthoSkillStateError, match="written for another model: LoRA rank 4 vs 8"):
        OrthoSkillPolicy.from_pretrained(world["ckpt"], config=config)
    other = tmp_path / "other"
    shutil.copytree(world["ckpt"], other)
    saved = json.loads((other / "config.json").read_text())
    saved["base_config"]["hidden_size"] = 96
    (other / "config.json").write_text(json.dumps(saved))
    with pytest.raises(OrthoSkillStateError, match="another model"):
        OrthoSkillPolicy.from_pretrained(other)


# (flipped bytes, files of another save and killed saves: test_checkpoint_integrity.py)
@pytest.mark.parametrize("damage", ["json", "tensors", "model", "missing"])
def test_a_corrupted_state_file_is_refused(world, tmp_path, damage):
    broken = tmp_path / "broken"
    shutil.copytree(world["ckpt"], broken)
    if damage == "json":
        (broken / "orthoskill_state.json").write_text("{not json")
        match = "orthoskill_state.json is corrupted"
    elif damage == "tensors":
        data = (broken / "orthoskill_state.safetensors").read_bytes()
        (broken / "orthoskill_state.safetensors").write_bytes(data[: len(data) // 2])
        match = "orthoskill_state.safetensors is corrupted"
    elif damage == "model":
        (broken / "model.safetensors").write_bytes(b"\x00" * 64)
        match = "model.safetensors is corrupted"
    else:
        (broken / "orthoskill_state.json").unlink()
        match = "orthoskill_state.json is missing"
    with pytest.raises(OrthoSkillStateError, match=match):
        OrthoSkillPolicy.from_pretrained(broken)


def test_a_save_that_fails_midway_leaves_the_previous_checkpoint_intact(world, tmp_path, monkeypatch):
    folder = tmp_path / "ckpt"
    shutil.copytree(world["ckpt"], folder)
    before = snapshot(folder)
    policy = stage(world, "pick", "pick")

    def killed(*args, **kwargs):
        raise KeyboardInterrupt("killed while writing")

    import lerobot_orthoskill.state as state_module

    monkeypatch.setattr(state_module, "save_safetensors", killed)
    with pytest.raises(KeyboardInterrupt):
        policy.save_pretrained(folder)
    assert snapshot(folder) == before and not [p for p in folder.iterdir() if p.name.startswith(".")]
    assert [r.name for r in OrthoSkillPolicy.from_pretrained(folder).adapter.skills] == ["flip"]


def test_lerobot_train_refuses_a_known_skill_and_writes_nothing(world):
    out = world["root"] / "out_refused"
    result = run_train(
        f"--policy.path={world['ckpt']}",
        "--policy.skill=flip",
        *ORTHOSKILL,
        *dataset_args(world["root"] / "data", "pick"),
        f"--output_dir={out}",
        "--steps=2",
        check=False,
    )
    assert result.returncode != 0
    assert "already has a skill named 'flip'" in result.stderr
    assert not (out / "checkpoints").exists()


def test_the_routing_log_reads_decisions(world):
    policy = OrthoSkillPolicy.from_pretrained(world["ckpt"])
    decoder = policy.adapter.decoder
    batch = next(iter(decoder.parameters())).new_zeros(3, 5, decoder.in_features)
    decoder.set_routing_context(batch.new_zeros(3, 7, decoder.routing_dim))  # what the probe layer hands over
    with warnings.catch_warnings(), policy.record_routing() as log:
        policy.adapter.decoder(batch, torch.zeros(3, dtype=torch.long))
    assert len(log) == 1 and log[0].experts.tolist() == [0, 0, 0] and log[0].energies.shape == (3, 1)
