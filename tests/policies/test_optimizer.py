"""The orthoskill policy trains with its base's own optimizer and scheduler presets, restricted to what trains."""

from __future__ import annotations

import pytest
import torch
from xvla_helpers import start_flip


@pytest.fixture(scope="module")
def xvla_stage(tmp_path_factory):
    """A tiny X-VLA base folder and an orthoskill policy that has begun a skill on a synthetic dataset."""
    base, _, policy = start_flip(tmp_path_factory.mktemp("optimizer"))
    return base, policy


def _groups(optimizer: torch.optim.Optimizer) -> dict[str, dict]:
    return {group["name"]: group for group in optimizer.param_groups}


def test_a_wrapped_x_vla_keeps_x_vlas_optimizer_groups_on_what_trains(xvla_stage):
    from lerobot.optim.optimizers import XVLAAdamWConfig
    from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig

    _, policy = xvla_stage
    config = policy.config
    preset = config.get_optimizer_preset()
    base_preset = config.base.get_optimizer_preset()
    assert isinstance(preset, XVLAAdamWConfig)
    assert preset.lr == config.optimizer_lr  # the orthoskill lr, X-VLA's betas, eps, decay and clipping
    assert (preset.betas, preset.eps, preset.weight_decay, preset.grad_clip_norm) == (
        base_preset.betas,
        base_preset.eps,
        base_preset.weight_decay,
        base_preset.grad_clip_norm,
    )
    scheduler = config.get_scheduler_preset()
    assert isinstance(scheduler, CosineDecayWithWarmupSchedulerConfig)
    assert (scheduler.peak_lr, scheduler.num_warmup_steps, scheduler.num_decay_steps) == (
        config.optimizer_lr,
        config.scheduler_warmup_steps,
        config.scheduler_decay_steps,
    )

    params = policy.get_optim_params()
    assert isinstance(params, dict)  # X-VLA's preset groups by name
    assert list(params.values()) == list(policy.adapter.trainable_parameters().values())  # the resume order
    groups = _groups(preset.build(params))
    trainable = {id(p): name for name, p in params.items()}
    in_group = {name: {trainable[id(p)] for p in group["params"]} for name, group in groups.items()}
    vlm_layers = {layer.name for layer in policy.adapter.layers if layer.role.value == "vlm"}
    assert vlm_layers, "the tiny X-VLA adapts VLM layers"
    # X-VLA's rule is by name: every VLM layer, and the head's projection of the VLM's features (vlm_proj)
    assert {f"{name}.lora_B.weight" for name in vlm_layers} <= in_group["vlm"]
    assert in_group["vlm"] == {name for name in params if "vlm" in name.lower()}
    assert in_group["other"] == set(params) - in_group["vlm"]
    assert any(".experts." in name for name in in_group["other"])  # the new decoder expert, at the full lr
    assert groups["vlm"]["lr"] == pytest.approx(0.1 * groups["other"]["lr"])
    assert groups["other"]["lr"] == config.optimizer_lr


def test_peft_on_the_same_base_gets_the_same_groups_and_hyperparameters(xvla_stage):
    """What the benchmark's peft baselines train with (lerobot-train --policy.path=<base> --peft.*)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    base, policy = xvla_stage
    base_config = PreTrainedConfig.from_pretrained(base)
    base_config.optimizer_lr = policy.config.optimizer_lr
    names = [layer.name for layer in policy.adapter.layers + policy.adapter.routed_layers]  # every adapted layer
    peft_policy = XVLAPolicy.from_pretrained(base)
    peft_policy.config.pretrained_path = base  # (lerobot-train sets it from --policy.path)
    peft_policy = peft_policy.wrap_with_peft(
        peft_cli_overrides={"method_type": "LORA", "target_modules": names, "r": 4}
    )
    peft_groups = _groups(base_config.get_optimizer_preset().build(peft_policy.get_optim_params()))
    ours = _groups(policy.config.get_optimizer_preset().build(policy.get_optim_params()))
    assert set(peft_groups) == set(ours) == {"vlm", "other"}
    for name in ours:
        for key in ("lr", "betas", "eps", "weight_decay"):
            assert ours[name][key] == peft_groups[name][key], (name, key)


def test_a_set_weight_decay_or_clipping_replaces_the_base_presets():
    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig

    config = OrthoSkillConfig(
        base_config={"type": "smolvla"}, optimizer_weight_decay=0.05, optimizer_grad_clip_norm=1.5
    )
    preset = config.get_optimizer_preset()
    base = config.base.get_optimizer_preset()
    assert type(preset) is type(base) and preset.betas == base.betas  # SmolVLA's (0.9, 0.95)
    assert (preset.lr, preset.weight_decay, preset.grad_clip_norm) == (config.optimizer_lr, 0.05, 1.5)
