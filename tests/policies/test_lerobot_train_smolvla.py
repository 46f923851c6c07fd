"""SmolVLA through the real ``lerobot-train`` CLI, skill after skill (issue 15, first base after X-VLA).

A tiny random-init SmolVLA built offline (``orthoskill_bench.fixtures.other_bases``: a local SmolVLM folder with a
byte-level tokenizer), saved with LeRobot's own SmolVLA processors; stage 1 (flip) from ``--policy.base_path``,
stage 2 (pick) from the stage-1 checkpoint, both on the synthetic datasets of the X-VLA test.
"""

from __future__ import annotations

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from train_cli import last_checkpoint, state, train_two_stages, weights

from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
from lerobot_policy_orthoskill.stage import GradientPassData
from orthoskill_bench.fixtures.other_bases import ACTION_DIM, STATE_DIM, build_tiny_smolvla
from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

STAGE_STEPS = 20


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    root = tmp_path_factory.mktemp("smolvla")
    torch.manual_seed(0)
    policy = build_tiny_smolvla(root)
    base = root / "base"
    policy.save_pretrained(base)
    for pipeline in make_smolvla_pre_post_processors(policy.config):
        pipeline.save_pretrained(base)
    data = root / "data"
    for skill in ("flip", "pick"):
        write_skill_dataset(data / skill, skill, episodes=4, frames=16, state_dim=STATE_DIM, action_dim=ACTION_DIM)
    out = root / "out"
    steps = [f"--steps={STAGE_STEPS}", f"--save_freq={STAGE_STEPS}"]
    _, stage2 = train_two_stages(base, data, out, *steps)
    return {"data": data, "out": out, "stage2_log": stage2.stderr}


def _batches(policy, runs, skill, n=4):
    meta = LeRobotDatasetMetadata(f"orthoskill/{skill}", root=runs["data"] / skill)
    return list(GradientPassData(policy.config, meta).batches(shard=False))[:n]


def test_smolvla_stages_leave_consolidated_checkpoints_and_keep_the_old_expert(runs):
    flip, pick = last_checkpoint(runs["out"] / "flip"), last_checkpoint(runs["out"] / "pick")
    assert state(flip)["stage"]["skill"] == "flip" and [r["name"] for r in state(pick)["skills"]] == ["flip"]
    record = state(pick)["skills"][0]
    assert record["added_dims_by_role"]["vlm"] > 0 and record["added_dims_by_role"]["action_head"] > 0
    w1, w2 = weights(flip), weights(pick)
    key = next(k for k in w1 if k.endswith("experts.0"))
    assert torch.equal(w1[key], w2[key])
    # SmolVLA normalizes state and action with dataset statistics: the second stage says what that means
    assert "normalizes" in runs["stage2_log"] and "dataset statistics" in runs["stage2_log"]
    policy = OrthoSkillPolicy.from_pretrained(pick)
    assert [r.name for r in policy.adapter.skills] == ["flip", "pick"] and not policy.adapter.in_skill


def test_smolvla_router_sends_each_skill_to_its_own_expert(runs):
    policy = OrthoSkillPolicy.from_pretrained(last_checkpoint(runs["out"] / "pick"))
    for expert, skill in enumerate(("flip", "pick")):
        with policy.record_routing() as log:
            for batch in _batches(policy, runs, skill):
                policy.predict_action_chunk({k: v for k, v in batch.items() if k != "action"})
        share = (torch.cat([d.experts for d in log]) == expert).float().mean().item()
        assert share >= 0.9, f"{skill}: only {share:.0%} of decoder calls routed to expert {expert}"


def test_smolvla_checkpoint_reloads_and_predicts_the_same_actions(runs, tmp_path):
    policy = OrthoSkillPolicy.from_pretrained(last_checkpoint(runs["out"] / "pick"))
    batch = {k: v for k, v in _batches(policy, runs, "flip", n=1)[0].items() if k != "action"}
    torch.manual_seed(0)
    expected = policy.predict_action_chunk(batch)
    policy.save_pretrained(tmp_path / "again")
    reloaded = OrthoSkillPolicy.from_pretrained(tmp_path / "again")
    torch.manual_seed(0)
    assert torch.equal(reloaded.predict_action_chunk(batch), expected)
