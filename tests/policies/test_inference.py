"""Drop-in inference of a skill checkpoint: LeRobot's rollout, the async server's load path, the hub."""

from __future__ import annotations

import fnmatch
import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import pytest
import torch
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.processor import PolicyProcessorPipeline
from xvla_helpers import start_flip

from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
from lerobot_policy_orthoskill.processor_orthoskill import make_orthoskill_pre_post_processors


class TinyWristEnv(gym.Env):
    """A small gymnasium env with LeRobot's observation layout (``pixels`` dict + ``agent_pos``)."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self):
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict({"wrist": gym.spaces.Box(0, 255, (32, 32, 3), np.uint8)}),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (8,), np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (15,), np.float32)
        self.task_description = "flip the cup upright"

    def _obs(self):
        image = self.np_random.integers(0, 255, (32, 32, 3), dtype=np.uint8)
        return {"pixels": {"wrist": image}, "agent_pos": self.np_random.normal(size=8).astype(np.float32)}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.steps = 0
        return self._obs(), {}

    def step(self, action):
        assert np.isfinite(action).all() and action.shape == (15,)
        self.steps += 1
        return self._obs(), 0.0, False, False, {"is_success": False}

    def render(self):
        return self._obs()["pixels"]["wrist"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A skill checkpoint laid out as lerobot-train writes it (with its processor files)."""
    root = tmp_path_factory.mktemp("inference")
    _, meta, policy = start_flip(root)
    folder = root / "ckpt"
    policy.save_pretrained(folder)
    pre, post = make_orthoskill_pre_post_processors(policy.config, dataset_stats=meta.stats)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder


def test_lerobot_rollout_runs_the_checkpoint_in_a_gym_env(checkpoint):
    from lerobot.scripts.lerobot_eval import rollout

    policy = OrthoSkillPolicy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    env = gym.vector.SyncVectorEnv([lambda: gym.wrappers.TimeLimit(TinyWristEnv(), max_episode_steps=10)] * 2)
    identity = PolicyProcessorPipeline(steps=[])
    with policy.record_routing() as log:
        result = rollout(env, policy, identity, identity, pre, post, seeds=[0, 1])
    env.close()
    assert result["action"].shape == (2, 10, 15) and torch.isfinite(result["action"]).all()
    assert log and all(d.experts.tolist() == [0, 0] for d in log)  # one skill learned: the router has one choice


def test_the_async_policy_servers_load_path_works(checkpoint):
    """LeRobot 0.6.1's policy server allow-lists built-in types (xvla is not on it either), so it refuses
    plugin types before loading; what it would run after that check is exactly this."""
    policy = get_policy_class("orthoskill").from_pretrained(str(checkpoint))
    policy.to("cpu")
    pre, post = make_pre_post_processors(
        policy.config,
        pretrained_path=str(checkpoint),
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
        },
        postprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    observation = {
        "observation.images.wrist": torch.rand(1, 3, 32, 32),
        "observation.state": torch.randn(1, 8),
        "task": ["flip the cup upright"],
    }
    chunk = post(policy.predict_action_chunk(pre(observation)))
    assert chunk.shape == (1, policy.config.base.chunk_size, 15)
    policy.reset()
    assert policy.select_action(pre(observation)).shape == (1, 15)


def test_push_to_hub_and_from_pretrained_by_repo_id(checkpoint, tmp_path, monkeypatch):
    """LeRobot's hub path with the network replaced by a local folder: upload, then download by repo id."""
    hub = tmp_path / "hub"

    class LocalHub:
        def __init__(self, *args, **kwargs):
            pass

        def create_repo(self, repo_id, **kwargs):
            return SimpleNamespace(repo_id=repo_id)

        def upload_folder(self, repo_id, folder_path, allow_patterns=None, **kwargs):
            for file in Path(folder_path).iterdir():
                if allow_patterns is None or any(fnmatch.fnmatch(file.name, p) for p in allow_patterns):
                    (hub / repo_id).mkdir(parents=True, exist_ok=True)
                    shutil.copy2(file, hub / repo_id / file.name)
            return SimpleNamespace(repo_url=SimpleNamespace(url=f"local://{repo_id}"))

    import huggingface_hub
    import lerobot.utils.hub

    monkeypatch.setattr(lerobot.utils.hub, "HfApi", LocalHub)
    policy = OrthoSkillPolicy.from_pretrained(checkpoint)
    policy.push_to_hub("me/orthoskill-flip")
    pushed = sorted(p.name for p in (hub / "me/orthoskill-flip").iterdir())
    assert {"config.json", "model.safetensors", "orthoskill_state.json", "orthoskill_state.safetensors"} <= set(pushed)
    # lerobot-train's push_model_to_hub uploads with these patterns: every OrthoSkill file passes them.
    lerobot_patterns = ["*.safetensors", "*.json", "*.yaml", "*.md"]
    assert all(any(fnmatch.fnmatch(name, p) for p in lerobot_patterns) for name in pushed)
    assert not [name for name in pushed if name.endswith((".bin", ".pt", ".pkl", ".pth"))]  # nothing pickled

    def download(repo_id, filename, **kwargs):
        return str(hub / repo_id / filename)

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", download)
    monkeypatch.setattr("lerobot.configs.policies.hf_hub_download", download, raising=False)
    loaded = OrthoSkillPolicy.from_pretrained("me/orthoskill-flip")
    assert [r.name for r in loaded.adapter.skills] == ["flip"]
    for (name, a), (_, b) in zip(policy.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), name


def test_export_closes_the_stage_and_info_reports_the_footprint(checkpoint, tmp_path, capsys):
    from lerobot_policy_orthoskill.cli import checkpoint_summary, main

    assert main(["info", str(checkpoint)]) == 0
    printed = capsys.readouterr().out
    assert "flip" in printed and "m_k: vlm" in printed and "expert bank: 1 experts" in printed
    assert "bookkeeping" in printed and "gradient passes" in printed
    summary = checkpoint_summary(checkpoint)
    bank = summary["expert_bank"]
    assert bank["routing_rank"] == 16  # the affine router's default directions per skill
    assert bank["routing_features"].startswith("input of model.vlm.") and bank["d_route"] > 0  # the frozen probe
    # the default recipe's routed ActionHead adapters: A and B of each routed layer, per skill
    assert bank["routed_layers"] > 0 and bank["skill_adapter_rank"] == 16  # the default rank
    assert summary["parameters"]["skill_adapters"] == bank["skill_adapter_floats"] > 0  # one skill's
    assert summary["floats_per_skill_at_inference"] == (
        bank["d_in"] * (bank["d_out"] + bank["n_basis"])
        + bank["d_route"] * (1 + bank["routing_rank"])
        + bank["skill_adapter_floats"]
    )
    expert = bank["d_in"] * bank["d_out"]
    per_skill = summary["floats_per_skill_at_inference"]
    assert summary["parameters"]["routing"] == per_skill - expert - bank["skill_adapter_floats"]
    assert summary["parameters"]["experts"] == expert and summary["parameters"]["lora"] > 0
    assert main(["export", str(checkpoint), str(tmp_path / "deploy")]) == 0
    exported = checkpoint_summary(tmp_path / "deploy")
    assert exported["open_stage"] is None and exported["parameters"]["lora"] == 0
    assert [s["name"] for s in exported["skills"]] == ["flip"]
    assert (tmp_path / "deploy" / "policy_preprocessor.json").is_file()
    assert main(["info", str(tmp_path / "nowhere")]) == 2
