"""The decoder-reach study's recipes differ from the benchmark's stage only in what they train (no run)."""

from __future__ import annotations

from pathlib import Path

import pytest

from orthoskill_bench import train
from orthoskill_bench.config import BenchConfig
from orthoskill_bench.methods import METHODS
from orthoskill_bench.studies import decoder_reach


class Data:
    def train(self, skill: str) -> tuple[str, Path]:
        return f"orthoskill/{skill}_train", Path("/data") / skill


@pytest.fixture
def recipes(monkeypatch, tmp_path):
    monkeypatch.setattr(train, "adapted_layer_regex", lambda base: "^(layer)$")
    cfg = BenchConfig(preset="quick", workdir=tmp_path)
    return cfg, {
        r: decoder_reach.recipe_args(r, cfg, Data(), Path("/base"), "slide_right", tmp_path)
        for r in decoder_reach.RECIPES
    }


def test_the_peft_stage_trains_the_velocity_decoder(recipes):
    cfg, _ = recipes
    for name in ("seqlora", "inclora", "peft_osf", "ewc", "olora", "single"):
        args = train.stage_args(cfg, METHODS[name], "slide_right", None, Path("/base"), "^(layer)$")
        assert '--peft.full_training_modules=["model.transformer.action_decoder"]' in args, name
    orthoskill = train.stage_args(cfg, METHODS["keeplora"], "slide_right", None, Path("/base"), "")
    assert not any(a.startswith("--peft.") for a in orthoskill)  # the plugin's Frozen cell keeps its decoder


def test_the_recipes_change_only_what_they_say(recipes):
    cfg, args = recipes
    frozen, faster, trained, full = (args[r] for r in decoder_reach.RECIPES)
    assert set(trained) - set(frozen) == {'--peft.full_training_modules=["model.transformer.action_decoder"]'}
    assert set(faster) ^ set(frozen) == {f"--policy.optimizer_lr={cfg.lr}", f"--policy.optimizer_lr={3 * cfg.lr}"}
    assert not any(a.startswith("--peft.") for a in full) and "--policy.path=/base" in full
    assert f"--policy.optimizer_lr={decoder_reach.FULL_FINETUNE_LR}" in full
    with pytest.raises(ValueError, match="unknown recipe"):
        decoder_reach.recipe_args("dora", cfg, Data(), Path("/base"), "slide_right", Path("/out"))


def test_the_loss_curve_is_read_from_the_log(tmp_path):
    log = tmp_path / "train.log"
    log.write_text("INFO step:80 smpl:1K ep:5 loss:0.100 grdn:0.04\nINFO step:160 smpl:3K ep:9 loss:0.064 grdn:0.01\n")
    assert decoder_reach.loss_curve(log) == {"80": 0.100, "160": 0.064}
