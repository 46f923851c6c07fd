"""The bundled robot's fixed normalization: saved with a base's pipelines, untouched by lerobot-train's per-dataset
statistics, kept by the orthoskill policy's processors, and exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.factory import make_pre_post_processors

from lerobot_orthoskill_envs.normalization import embodiment_stats


def _base(tmp_path, state_dim=38):
    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, write_xvla_base

    inputs = {
        f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)) for c in ("wrist", "third_person")
    }
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    policy = build_tiny_xvla(tmp_path, input_features=inputs, max_state_dim=64)
    return write_xvla_base(policy, tmp_path / "base", embodiment_normalization=True), policy.config


def _lerobot_train_overrides(config, stats):
    """What lerobot-train passes when it loads a pretrained policy's pipelines for a new dataset."""
    features = {**config.input_features, **config.output_features}
    return (
        {
            "device_processor": {"device": "cpu"},
            "normalizer_processor": {"stats": stats, "features": features, "norm_map": config.normalization_mapping},
        },
        {
            "unnormalizer_processor": {
                "stats": stats,
                "features": config.output_features,
                "norm_map": config.normalization_mapping,
            }
        },
    )


def _step(pipeline, name):
    return next(s for s in pipeline.steps if type(s).__name__ == name)


def test_stats_cover_the_env_layouts_and_refuse_others():
    for state, action in ((22, 15), (38, 15), (22, 13), (38, 13)):
        stats = embodiment_stats(state, action)
        assert stats["observation.state"]["mean"].shape == (state,) and stats["action"]["std"].shape == (action,)
        assert (stats["observation.state"]["std"] > 0).all() and (stats["action"]["std"] > 0).all()
    with pytest.raises(ValueError, match="24-dim state"):
        embodiment_stats(24)
    with pytest.raises(ValueError, match="7-dim action"):
        embodiment_stats(22, 7)


def test_dataset_statistics_do_not_replace_the_embodiments(tmp_path):
    base, config = _base(tmp_path)
    skewed = {
        "observation.state": {"mean": np.full(38, 5.0), "std": np.full(38, 0.01)},
        "action": {"mean": np.full(15, 5.0), "std": np.full(15, 0.01)},
    }
    pre_over, post_over = _lerobot_train_overrides(config, skewed)
    pre, post = make_pre_post_processors(
        config, pretrained_path=str(base), preprocessor_overrides=pre_over, postprocessor_overrides=post_over
    )
    expected = embodiment_stats(38)
    normalizer = _step(pre, "EmbodimentNormalizerStep")
    assert np.allclose(normalizer.stats["observation.state"]["mean"], expected["observation.state"]["mean"])
    state = torch.rand(2, 38)
    transition = normalizer({"observation": {"observation.state": state}, "action": torch.rand(2, 10, 15)})
    mean, std = (torch.as_tensor(expected["observation.state"][k]) for k in ("mean", "std"))
    torch.testing.assert_close(transition["observation"]["observation.state"], (state - mean) / (std + normalizer.eps))
    # the postprocessor maps the policy's normalized actions back to metres and closures
    unnormalizer = _step(post, "EmbodimentUnnormalizerStep")
    action = torch.zeros(2, 15)
    out = unnormalizer({"action": action})["action"]
    torch.testing.assert_close(out, torch.as_tensor(expected["action"]["mean"]).expand(2, 15))


def test_the_orthoskill_policy_keeps_its_bases_saved_pipelines(tmp_path):
    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
    from lerobot_policy_orthoskill.processor_orthoskill import make_orthoskill_pre_post_processors

    base, _ = _base(tmp_path)
    config = OrthoSkillConfig(base_path=str(base), device="cpu")
    stats = {
        "observation.state": {"mean": np.zeros(38), "std": np.ones(38)},
        "action": {"mean": np.zeros(15), "std": np.ones(15)},
    }
    pre, post = make_orthoskill_pre_post_processors(config, dataset_stats=stats)
    names = [type(s).__name__ for s in pre.steps]
    assert names.index("EmbodimentNormalizerStep") == names.index("NormalizerProcessorStep") + 1
    assert "TokenizerProcessorStep" in names
    assert "EmbodimentUnnormalizerStep" in [type(s).__name__ for s in post.steps]
    assert _step(pre, "NormalizerProcessorStep").stats["observation.state"]["std"].tolist() == [1.0] * 38  # dataset's
