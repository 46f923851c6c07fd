"""Routed skill adapters (``--policy.skill_adapters``) through the plugin's lifecycle on the tiny X-VLA: saved, loaded,
resumed and continued as LeRobot does, and an earlier skill's actions kept exactly by a routed LoRA bank."""

from __future__ import annotations

import pytest
import torch
from xvla_helpers import FAST, xvla_batch

from lerobot_orthoskill.bank import RoutedLoraLinear


def _stage(root, base, skill, previous=None, **config):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from orthoskill_bench.common import start_stage
    from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

    write_skill_dataset(root / "data" / skill, skill, episodes=2, frames=12)
    meta = LeRobotDatasetMetadata(f"orthoskill/{skill}", root=root / "data" / skill)
    policy = start_stage(skill, meta, base, previous, **FAST, **config)
    generator = torch.Generator().manual_seed(len(skill))
    with torch.no_grad():  # stands in for training: every trainable tensor moves
        for param in policy.adapter.trainable_parameters().values():
            param.add_(0.05 * torch.randn(param.shape, generator=generator))
    policy.save_pretrained(root / skill)
    return policy


def _actions(policy, batch, expert=None):
    torch.manual_seed(0)
    with torch.no_grad():
        if expert is None:
            return policy.predict_action_chunk(batch)
        with policy.adapter.decoder.oracle(expert):
            return policy.predict_action_chunk(batch)


@pytest.fixture
def base(tmp_path):
    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, write_xvla_base

    return write_xvla_base(build_tiny_xvla(tmp_path), tmp_path / "base")


def test_a_routed_bank_keeps_an_earlier_skills_actions_exactly_through_save_load_and_the_next_stage(tmp_path, base):
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    _stage(tmp_path, base, "flip", skill_adapters="all")
    first = OrthoSkillPolicy.from_pretrained(tmp_path / "flip")
    batch = {k: v for k, v in xvla_batch(first.base).items() if not k.startswith("action")}
    after_flip = _actions(first, batch, expert=0)
    assert torch.equal(_actions(first, batch), after_flip)  # one skill: the router has one choice

    trained = _stage(tmp_path, base, "pick", previous=tmp_path / "flip", skill_adapters="all")
    routed = [m for m in trained.modules() if isinstance(m, RoutedLoraLinear)]
    assert routed and {m.num_slots for m in routed} == {2} and not trained.adapter.layers
    second = OrthoSkillPolicy.from_pretrained(tmp_path / "pick")
    assert torch.equal(_actions(second, batch, expert=0), after_flip)
    assert not torch.equal(_actions(second, batch, expert=1), after_flip)


def test_routed_head_adapters_train_per_skill_resume_exactly_and_are_read_from_the_checkpoint(tmp_path, base):
    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    policy = _stage(tmp_path, base, "flip", skill_adapters="action_head")
    names = set(policy.adapter.trainable_parameters())
    head = {n for n in names if ".lora_B.0" in n}
    assert head and all(n.startswith("model.transformer.") for n in head)
    assert {layer.role.value for layer in policy.adapter.layers} == {"vlm"}
    saved = OrthoSkillConfig.from_pretrained(tmp_path / "flip")
    assert saved.skill_adapters == "action_head" and saved.skill_adapter_rank == 16  # the default

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("orthoskill/flip", root=tmp_path / "data" / "flip")
    saved.skill = "flip"
    resumed = OrthoSkillPolicy.from_pretrained(tmp_path / "flip", config=saved, dataset_meta=meta, resume=True)
    before, after = policy.adapter.trainable_parameters(), resumed.adapter.trainable_parameters()
    assert set(before) == set(after)
    for name in before:
        assert torch.equal(before[name], after[name]), name
        assert after[name].requires_grad


def test_routed_adapters_that_cannot_be_routed_are_refused_at_the_config(base):
    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig

    with pytest.raises(ValueError, match=r"--policy\.decoder=moe"):
        OrthoSkillConfig(base_path=str(base), skill_adapters="action_head", decoder="frozen")
    with pytest.raises(ValueError, match=r"--policy\.routing=affine"):
        OrthoSkillConfig(base_path=str(base), skill_adapters="action_head", routing="paper")
    with pytest.raises(ValueError, match="skill_adapters must be one of"):
        OrthoSkillConfig(base_path=str(base), skill_adapters="heads")
