"""Two conflicting skills learned one after the other through the real ``lerobot-train``, on the tiny X-VLA.

``red_first`` and ``blue_first`` share one scene: the same states and images, opposite actions, told apart only by
the instruction (``orthoskill_bench.fixtures.tiny_bases.SYNTHETIC_SKILLS``). No shared weights can hold both, so
the default recipe keeps each skill's ActionHead adapters and decoder expert apart and lets the router pick them.
Measured on each skill's own frames, as the deployed policy predicts them (router, no skill id): its action error
right after it was learned, and after the other skill. Plain sequential LoRA from the same stage-1 model, and the
paper's recipe through the same CLI, are the references.
"""

from __future__ import annotations

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from peft import LoraConfig, inject_adapter_in_model
from train_cli import ORTHOSKILL, dataset_args, last_checkpoint, run_train

from lerobot_orthoskill_envs import spec
from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
from lerobot_policy_orthoskill.stage import GradientPassData, keep_checkpoint_statistics
from orthoskill_bench.fixtures.bases import write_tiny_base
from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

pytestmark = pytest.mark.slow
STEPS = 150
SKILLS = ("red_first", "blue_first")
#: How far an old skill's error may rise once its conflicting partner is learned (issue 39).
KEPT = 1.2


def _chain(base, data, out, *recipe):
    first = run_train(
        "--policy.type=orthoskill",
        f"--policy.base_path={base}",
        "--policy.skill=red_first",
        *ORTHOSKILL,
        *recipe,
        *dataset_args(data, "red_first"),
        f"--output_dir={out / 'red_first'}",
        f"--steps={STEPS}",
        f"--save_freq={STEPS}",
    )
    second = run_train(
        f"--policy.path={last_checkpoint(out / 'red_first')}",
        "--policy.skill=blue_first",
        *dataset_args(data, "blue_first"),
        f"--output_dir={out / 'blue_first'}",
        f"--steps={STEPS}",
        f"--save_freq={STEPS}",
    )
    return first, second


@pytest.fixture(scope="module")
def chains(tmp_path_factory):
    root = tmp_path_factory.mktemp("conflict")
    base = write_tiny_base("xvla", root)
    data = root / "data"
    for skill in SKILLS:
        write_skill_dataset(
            data / skill,
            skill,
            episodes=4,
            frames=16,
            state_dim=spec.STATE_DIM,
            action_dim=spec.ACTION_DIM,
            cameras=spec.CAMERAS,
            mixing_scale=0.3,
        )
    _chain(base, data, root / "default")
    _chain(base, data, root / "paper", "--policy.recipe=paper")
    return {"root": root, "data": data}


def _batches(policy, data, skill, n=4):
    """``skill``'s frames as a stage started from ``policy``'s checkpoint reads them (its statistics kept)."""
    meta = LeRobotDatasetMetadata(f"orthoskill/{skill}", root=data / skill)
    keep_checkpoint_statistics(policy.config, meta)
    return list(GradientPassData(policy.config, meta).batches(shard=False))[:n]


def _error(policy, batches, predict=None):
    """Mean squared error of the predicted action chunks against the demos' (normalized), same noise per batch."""
    predict = predict or policy.predict_action_chunk
    errors = []
    for i, batch in enumerate(batches):
        torch.manual_seed(i)
        with torch.no_grad():
            chunk = predict({k: v for k, v in batch.items() if not k.startswith("action")})
        target = batch["action"][:, : chunk.shape[1], : chunk.shape[2]]
        errors.append(float((chunk - target).square().mean()))
    return sum(errors) / len(errors)


def _errors(root, data, recipe):
    """{skill: (error right after it was learned, error after both)} for one chain."""
    first = OrthoSkillPolicy.from_pretrained(last_checkpoint(root / recipe / "red_first"))
    both = OrthoSkillPolicy.from_pretrained(last_checkpoint(root / recipe / "blue_first"))
    red, blue = _batches(first, data, "red_first"), _batches(first, data, "blue_first")
    return {
        "red_first": (_error(first, red), _error(both, red)),
        "blue_first": (_error(first, blue), _error(both, blue)),  # before it was learned, then after
    }


def test_the_default_recipe_keeps_both_conflicting_skills_where_sequential_lora_cannot(chains):
    root, data = chains["root"], chains["data"]
    errors = _errors(root, data, "default")
    red_learned, red_after = errors["red_first"]
    blue_before, blue_learned = errors["blue_first"]
    assert blue_learned < 0.5 * blue_before, f"blue_first was not learned: {blue_before:.4f} -> {blue_learned:.4f}"
    assert red_after <= KEPT * red_learned, f"red_first: {red_learned:.4f} -> {red_after:.4f} after blue_first"

    # plain sequential LoRA from the same stage-1 model, on the same layers, rank, lr and steps of blue_first
    seq = OrthoSkillPolicy.from_pretrained(last_checkpoint(root / "default" / "red_first"))
    adapter = seq.adapter
    targets = [spec.name for spec in adapter.layers] + [f"{spec.name}.base_layer" for spec in adapter.routed_layers]
    inject_adapter_in_model(LoraConfig(r=4, lora_alpha=4, target_modules=targets, lora_dropout=0.0), seq.base)
    params = [p for n, p in seq.base.named_parameters() if ".default." in n]  # peft's adapter, not the bank
    assert params
    optimizer = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.0)
    train = _batches(seq, data, "blue_first", n=32)
    seq.train()
    torch.manual_seed(0)
    for step in range(STEPS):
        loss, _ = seq.forward(train[step % len(train)])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    seq.eval()
    red = _batches(seq, data, "red_first")
    seq_after = _error(seq, red)
    print(f"errors default {errors}; sequential LoRA red_first after blue_first {seq_after:.4f}")
    assert _error(seq, _batches(seq, data, "blue_first")) < blue_before  # it learned the new skill too
    assert seq_after > KEPT * red_learned, (
        f"sequential LoRA kept red_first ({red_learned:.4f} -> {seq_after:.4f}): the pair does not conflict"
    )


def test_the_paper_recipe_learns_both_with_every_adapter_merged_and_protects_less(chains):
    """The paper's recipe (``--policy.recipe=paper``) still runs the whole lifecycle: every adapter orthogonal and
    merged, nothing routed but the decoder expert. On a conflicting pair its shared weights cannot hold both
    (docs/results/plasticity): the old skill's error rises further than with the default recipe."""
    root, data = chains["root"], chains["data"]
    both = OrthoSkillPolicy.from_pretrained(last_checkpoint(root / "paper" / "blue_first"))
    assert both.config.skill_adapters == "none" and not both.adapter.routed_layers
    assert both.config.basis_source == "gradient" and both.adapter.layers
    paper, default = _errors(root, data, "paper"), _errors(root, data, "default")
    assert paper["blue_first"][1] < 0.5 * paper["blue_first"][0]  # learned
    print(f"errors paper {paper}")
    rise = {
        name: after / learned
        for name, (learned, after) in (("paper", paper["red_first"]), ("default", default["red_first"]))
    }
    assert rise["default"] < rise["paper"], rise
