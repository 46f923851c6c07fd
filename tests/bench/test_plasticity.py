"""The plasticity study's variants differ from the benchmark's OrthoSkill stage only in what they say (no run)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from orthoskill_bench.config import BenchConfig
from orthoskill_bench.studies import plasticity


class Data:
    def train(self, skill: str) -> tuple[str, Path]:
        return f"orthoskill/{skill}_train", Path("/data") / skill


@pytest.fixture
def cfg(tmp_path):
    return BenchConfig(preset="quick", workdir=tmp_path)


def first_stage(variant, cfg):
    return plasticity.variant_args(variant, cfg, Data(), Path("/base"), "press_red_first", None, Path("/out"))


def test_each_variant_changes_one_thing_on_its_first_stage(cfg):
    paper = set(first_stage("paper", cfg))
    assert "--policy.type=orthoskill" in paper and f"--policy.lora_rank={cfg.lora_rank}" in paper
    changes = {
        "activation": {"--policy.basis_source=activation"},
        "passes64": {"--policy.grad_max_batches=64"},
        "rank16": {"--policy.lora_rank=16"},
        "lr3x": {f"--policy.optimizer_lr={3 * cfg.lr}"},
        "routed_head": {"--policy.skill_adapters=action_head"},
        "routed_head_activation": {
            "--policy.skill_adapters=action_head",
            "--policy.basis_source=activation",
            "--policy.skill_adapter_rank=8",
        },
        "routed_head_activation_rank16": {
            "--policy.skill_adapters=action_head",
            "--policy.basis_source=activation",
            "--policy.skill_adapter_rank=16",
        },
    }
    assert "--policy.recipe=paper" in paper  # the paper's recipe, whatever the plugin's default
    for variant, added in changes.items():
        assert set(first_stage(variant, cfg)) - paper == added, variant
    head = first_stage("activation_head099", cfg)
    assert "--policy.eps_head=0.99" in head and "--policy.eps_head=0.9999" not in head  # replaced, not appended
    # later stages start from the checkpoint, which carries the variant's settings
    later = plasticity.variant_args("activation", cfg, Data(), Path("/base"), "slide_left", Path("/ckpt"), Path("/o"))
    assert "--policy.path=/ckpt" in later and not any("basis_source" in a for a in later)
    assert plasticity.variant_plan("alone", cfg)[1] == ["press_blue_first"]
    assert plasticity.variant_plan("paper", cfg)[1] == ["press_red_first", "slide_left", "press_blue_first"]
    with pytest.raises(ValueError, match="unknown variant"):
        plasticity.variant_plan("dora", cfg)


def test_the_chains_are_the_default_orderings_first_three_and_the_adjacent_pair(cfg):
    from orthoskill_bench.config import CPU_ORDERING

    assert plasticity.CHAINS["default"] == tuple(CPU_ORDERING[:3])
    assert plasticity.variant_plan("paper", cfg, "adjacent")[1] == ["press_red_first", "press_blue_first", "slide_left"]
    assert sorted(plasticity.CHAINS["adjacent"]) == sorted(plasticity.CHAINS["default"])  # one table's columns
    assert (
        plasticity.run_key("paper", "default") == "paper"
        and plasticity.run_key("paper", "adjacent") == "paper@adjacent"
    )
    with pytest.raises(ValueError, match="unknown chain"):
        plasticity.variant_plan("paper", cfg, "reversed")


def test_the_record_is_read_from_an_open_or_a_closed_stage_and_tabled(tmp_path):
    record = {
        "metadata": {"pre_skill_gradient": {"vlm": {"in_old_subspaces": 0.82, "in_lora": 0.18}}},
        "added_dims_by_role": {"vlm": 3, "action_head": 9},
        "sor_by_role": {"vlm": 0.24, "action_head": 0.49},
    }
    (tmp_path / "orthoskill_state.json").write_text(json.dumps({"skills": [], "stage": {"record": record}}))
    assert plasticity.stage_record(tmp_path)["pre_skill_gradient"]["vlm"]["in_old_subspaces"] == 0.82
    (tmp_path / "orthoskill_state.json").write_text(json.dumps({"skills": [record], "stage": None}))
    stage = {
        **plasticity.stage_record(tmp_path),
        "skill": "press_blue_first",
        "loss": {"160": 0.01, "800": 0.003},
        "success": {
            "press_red_first": {"successes": 0, "rollouts": 20},
            "press_blue_first": {"successes": 13, "rollouts": 20},
        },
        "leak": {
            "press_red_first": {
                "vlm": {"protected": 0.65, "output_change": 0.58},
                "action_head": {"protected": 0.93, "output_change": 0.15},
            }
        },
    }
    payload = {
        "skills": ["press_red_first", "press_blue_first"],
        "runs": {"paper": {"variant": "paper", "stages": [stage]}},
    }
    table = plasticity.table(payload)
    assert "| paper | press_blue_first | 0 | 65 | 0.003 | 0.82 / 0.00 | 0.18 / 0.00 | 0.24 / 0.49 |" in table
    assert "| paper | press_blue_first | press_red_first | 0.65 / 0.93 | 0.58 / 0.15 |" in table
