"""OrthoSkillPolicy over a real X-VLA base folder: drop-in outputs, self-contained save/load."""

import json

import pytest
import torch
from lerobot.policies.xvla.modeling_xvla import XVLAPolicy
from xvla_helpers import xvla_batch

from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
from lerobot_policy_orthoskill.processor_orthoskill import make_orthoskill_pre_post_processors
from orthoskill_bench.fixtures.tiny_bases import write_xvla_base


@pytest.fixture
def base_dir(tiny_xvla, tmp_path):
    return write_xvla_base(tiny_xvla, tmp_path / "base")


def test_policy_from_base_path_is_the_base(base_dir):
    bare = XVLAPolicy.from_pretrained(base_dir)
    policy = OrthoSkillPolicy(OrthoSkillConfig(base_path=str(base_dir), lora_rank=4, device="cpu")).eval()
    assert policy.config.base.type == "xvla"
    assert policy.config.input_features.keys() == bare.config.input_features.keys()
    assert policy.config.action_delta_indices == bare.config.action_delta_indices
    batch = xvla_batch(bare)
    infer = {k: v for k, v in batch.items() if k != "action"}
    torch.manual_seed(3)
    expected = bare.predict_action_chunk(infer)
    torch.manual_seed(3)
    assert torch.equal(policy.predict_action_chunk(infer), expected)
    assert not any(p.requires_grad for p in policy.parameters())


def test_processors_are_the_bases(base_dir):
    config = OrthoSkillConfig(base_path=str(base_dir), device="cpu")
    pre, _post = make_orthoskill_pre_post_processors(config)
    names = [type(s).__name__ for s in pre.steps]
    assert "TokenizerProcessorStep" in names and "XVLAAddDomainIdProcessorStep" in names


def test_checkpoint_is_self_contained(base_dir, tmp_path):
    policy = OrthoSkillPolicy(OrthoSkillConfig(base_path=str(base_dir), lora_rank=4, device="cpu"))
    out = tmp_path / "ckpt"
    policy.save_pretrained(out)
    saved = json.loads((out / "config.json").read_text())
    assert saved["type"] == "orthoskill" and saved["base_config"]["type"] == "xvla"
    # The base's folder is gone: the checkpoint alone must load.
    for f in base_dir.iterdir():
        f.unlink() if f.is_file() else None
    loaded = OrthoSkillPolicy.from_pretrained(out)
    for (name, a), (_, b) in zip(policy.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), name


def test_missing_base_and_unknown_base_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match=r"--policy.base_path"):
        OrthoSkillPolicy(OrthoSkillConfig(device="cpu"))
    with pytest.raises(ValueError, match="must be in"):
        OrthoSkillConfig(eps_head=1.5, device="cpu")
    with pytest.raises(ValueError, match="'type'"):
        OrthoSkillConfig(base_config={"hidden_size": 3}, device="cpu")


def test_unknown_base_without_a_role_map_says_how_to_write_one():
    from torch import nn

    from lerobot_policy_orthoskill.role_maps import resolve_roles, role_map_from_dict

    with pytest.raises(ValueError, match="write a role map"):
        resolve_roles("act", nn.Linear(2, 2))
    custom = role_map_from_dict({"vlm": ["enc"], "action_head": "dec", "decoder": ["dec.out"]})
    assert custom.vlm == ("enc",) and custom.action_head == ("dec",) and custom.decoder == "dec.out"
    with pytest.raises(ValueError, match="unknown role map keys"):
        role_map_from_dict({"vlm": ["a"], "decoder": "b", "head": ["c"]})


def test_base_fields_are_overridable_from_the_command_line(base_dir):
    import draccus

    config = draccus.parse(
        OrthoSkillConfig,
        args=[f"--base_path={base_dir}", '--base_overrides={"num_denoising_steps": 2}', "--device=cpu"],
    )
    assert config.base.num_denoising_steps == 2 and config.base_config["num_denoising_steps"] == 2
    assert config.base.hidden_size == 64  # everything else still comes from base_path
    with pytest.raises(ValueError, match="does not have: \\['num_denoising_stepz'\\]"):
        OrthoSkillConfig(base_path=str(base_dir), base_overrides={"num_denoising_stepz": 2}, device="cpu")


def test_frozen_decoder_checkpoints_close_and_continue_without_experts(base_dir, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

    fast = {"lora_rank": 4, "grad_max_batches": 2, "device": "cpu", "decoder": "frozen"}
    for skill in ("flip", "pick"):
        write_skill_dataset(tmp_path / skill, skill, episodes=2, frames=12)
    flip_meta = LeRobotDatasetMetadata("orthoskill/flip", root=tmp_path / "flip")
    policy = OrthoSkillPolicy(OrthoSkillConfig(base_path=str(base_dir), skill="flip", **fast), dataset_meta=flip_meta)
    assert all("lora_B" in n for n, p in policy.named_parameters() if p.requires_grad)
    policy.save_pretrained(tmp_path / "flip_ckpt")
    closed = OrthoSkillPolicy.from_pretrained(tmp_path / "flip_ckpt")  # no dataset: the skill is closed
    assert [(s.name, s.index) for s in closed.adapter.skills] == [("flip", None)]
    assert closed.adapter.decoder.num_experts == 0
    config = OrthoSkillConfig.from_pretrained(tmp_path / "flip_ckpt")
    config.skill = "pick"
    pick_meta = LeRobotDatasetMetadata("orthoskill/pick", root=tmp_path / "pick")
    second = OrthoSkillPolicy.from_pretrained(
        tmp_path / "flip_ckpt", config=config, dataset_meta=pick_meta, resume=False
    )
    assert [s.name for s in second.adapter.skills] == ["flip"] and second.adapter.current_skill == "pick"
    with pytest.raises(ValueError, match="'moe' or 'frozen'"):
        OrthoSkillConfig(base_path=str(base_dir), decoder="shared")


def test_gradient_passes_read_only_the_given_episodes(tmp_path, base_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_policy_orthoskill.stage import GradientPassData
    from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

    write_skill_dataset(tmp_path / "flip", "flip", episodes=3, frames=10)
    meta = LeRobotDatasetMetadata("orthoskill/flip", root=tmp_path / "flip")
    every = GradientPassData(OrthoSkillConfig(base_path=str(base_dir), device="cpu"), meta)
    one = GradientPassData(OrthoSkillConfig(base_path=str(base_dir), device="cpu", grad_episodes=[1]), meta)
    assert len(every.dataset) == 30 and len(one.dataset) == 10
    assert {int(one.dataset[i]["episode_index"]) for i in range(len(one.dataset))} == {1}


def test_worker_read_and_cached_passes_equal_the_plain_in_process_pass(tmp_path, base_dir):
    """The fast ways of reading the passes' frames (dataloader workers, the cache the post-skill pass reuses)
    give bit-identical gradients to reading them in-process each time."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

    write_skill_dataset(tmp_path / "flip", "flip", episodes=2, frames=12)
    meta = LeRobotDatasetMetadata("orthoskill/flip", root=tmp_path / "flip")
    common = {"base_path": str(base_dir), "device": "cpu", "lora_rank": 4, "grad_max_batches": 3, "grad_batch_size": 4}
    plain = OrthoSkillPolicy(OrthoSkillConfig(**common, grad_num_workers=0, grad_cache_mb=0))
    fast = OrthoSkillPolicy(OrthoSkillConfig(**common, grad_num_workers=2))
    fast.load_state_dict(plain.state_dict())
    from lerobot_policy_orthoskill.stage import GradientPassData

    plain_data, fast_data = GradientPassData(plain.config, meta), GradientPassData(fast.config, meta)
    reference = plain._gradient_pass("pre", plain_data, shard=False)
    assert plain_data._read == {}  # grad_cache_mb=0 keeps nothing
    read_by_workers = fast._gradient_pass("pre", fast_data, shard=False)
    assert sorted(fast_data._read) == [0, 1, 2]
    reads = []
    original = type(fast_data.dataset).__getitem__
    type(fast_data.dataset).__getitem__ = lambda self, i: reads.append(i) or original(self, i)
    try:
        from_cache = fast._gradient_pass("pre", fast_data, shard=False)
        again = fast._gradient_pass("pre", fast_data, shard=False)
    finally:
        type(fast_data.dataset).__getitem__ = original
    assert reads == []  # the second and third passes read no frame
    for name, value in reference.items():
        assert torch.equal(read_by_workers[name], value), name
        assert torch.equal(from_cache[name], value), name
        assert torch.equal(again[name], value), name


def test_bad_gradient_reading_settings_name_the_fix(base_dir):
    with pytest.raises(ValueError, match="grad_num_workers must be ≥ 0"):
        OrthoSkillConfig(base_path=str(base_dir), grad_num_workers=-1)
    with pytest.raises(ValueError, match="grad_cache_mb must be ≥ 0"):
        OrthoSkillConfig(base_path=str(base_dir), grad_cache_mb=-5)


def test_gradient_passes_use_the_training_pipeline_with_the_bases_custom_steps(tmp_path, tokenizer_dir):
    """A base saved with extra processor steps (the bundled robot's fixed normalization) trains with them, so
    G′, G_k and the router's statistics must see them too, for a first stage and for a stage from a checkpoint."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_policy_orthoskill.stage import GradientPassData
    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, write_skill_dataset

    base = write_xvla_base(build_tiny_xvla(tmp_path, state_dim=22), tmp_path / "base", embodiment_normalization=True)
    write_skill_dataset(tmp_path / "flip", "flip", episodes=2, frames=10, state_dim=22)
    meta = LeRobotDatasetMetadata("orthoskill/flip", root=tmp_path / "flip")
    config = OrthoSkillConfig(base_path=str(base), skill="flip", lora_rank=4, grad_max_batches=1, device="cpu")
    training, _ = make_orthoskill_pre_post_processors(config, dataset_stats=meta.stats)
    steps = [type(s).__name__ for s in GradientPassData(config, meta).preprocessor.steps]
    assert "EmbodimentNormalizerStep" in steps and steps == [type(s).__name__ for s in training.steps]
    # a later stage: the checkpoint's saved pipeline (what lerobot-train --policy.path loads)
    folder = tmp_path / "ckpt"
    OrthoSkillPolicy(config, dataset_meta=meta).save_pretrained(folder)
    for part in make_orthoskill_pre_post_processors(config, dataset_stats=meta.stats):
        part.save_pretrained(folder)
    later = OrthoSkillConfig.from_pretrained(folder)
    later.pretrained_path = folder
    later.base_path = str(
        tmp_path / "moved"
    )  # the base folder is gone: the checkpoint's pipeline still holds the steps
    assert "EmbodimentNormalizerStep" in [type(s).__name__ for s in GradientPassData(later, meta).preprocessor.steps]
