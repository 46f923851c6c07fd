"""Pre/post processors of the ``orthoskill`` policy: exactly the base policy's.

OrthoSkill changes no input or output of the base (same features, normalization, tokenizer). When the base is
a pretrained folder with saved pipelines (``policy_preprocessor.json`` / ``policy_postprocessor.json``), those
are loaded as they are, custom steps included, and the dataset's statistics replace LeRobot's normalizer
statistics exactly as ``lerobot-train`` does for any ``--policy.path`` run; so a stage started with
``--policy.base_path`` sees the same processing as the base fine-tuned directly. A base without saved
pipelines (a bare config, a hub id) gets the ones its own factory builds. Every LeRobot path (train, eval,
rollout, async inference) keeps working unchanged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from .configuration_orthoskill import OrthoSkillConfig


def saved_base_pipelines(config: OrthoSkillConfig) -> Path | None:
    """The base folder holding saved pre/post pipelines, or None (hub id, or no saved pipelines)."""
    if config.base_path is None:
        return None
    folder = Path(config.base_path)
    names = (f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json", f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json")
    return folder if folder.is_dir() and all((folder / n).is_file() for n in names) else None


def _has_saved_pipelines(folder: str | Path | None) -> bool:
    if folder is None or not Path(folder).is_dir():
        return False
    names = (f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json", f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json")
    return all((Path(folder) / n).is_file() for n in names)


def make_training_preprocessor(config: OrthoSkillConfig, dataset_stats: dict[str, dict[str, Any]] | None = None):
    """The preprocessor ``lerobot-train`` trains this stage with, for the gradient passes to see the same inputs:
    a stage started from a checkpoint (``--policy.path``) loads the checkpoint's saved pipeline, a first stage
    the base's (:func:`make_orthoskill_pre_post_processors`); both take this dataset's statistics, as
    ``lerobot-train`` does outside ``--resume``."""
    base = config.require_base()
    if _has_saved_pipelines(config.pretrained_path):
        normalizer: dict[str, Any] = {
            "features": {**base.input_features, **base.output_features},
            "norm_map": base.normalization_mapping,
        }
        if dataset_stats is not None:
            normalizer["stats"] = dataset_stats
        preprocessor, _ = make_pre_post_processors(
            config,
            pretrained_path=str(config.pretrained_path),
            preprocessor_overrides={
                "device_processor": {"device": base.device or "cpu"},
                "normalizer_processor": normalizer,
            },
        )
        return preprocessor
    return make_orthoskill_pre_post_processors(config, dataset_stats=dataset_stats)[0]


def make_orthoskill_pre_post_processors(
    config: OrthoSkillConfig,
    dataset_stats: dict[str, dict[str, Any]] | None = None,
    dataset_meta: Any | None = None,
):
    base = config.require_base()
    folder = saved_base_pipelines(config)
    if folder is not None:
        normalizer: dict[str, Any] = {
            "features": {**base.input_features, **base.output_features},
            "norm_map": base.normalization_mapping,
        }
        unnormalizer: dict[str, Any] = {"features": dict(base.output_features), "norm_map": base.normalization_mapping}
        if dataset_stats is not None:
            normalizer["stats"] = unnormalizer["stats"] = dataset_stats
        return make_pre_post_processors(
            base,
            pretrained_path=str(folder),
            preprocessor_overrides={
                "device_processor": {"device": base.device or "cpu"},
                "normalizer_processor": normalizer,
            },
            postprocessor_overrides={"unnormalizer_processor": unnormalizer},
        )
    kwargs: dict[str, Any] = {"dataset_stats": dataset_stats}
    if dataset_meta is not None:
        kwargs["dataset_meta"] = dataset_meta
    return make_pre_post_processors(base, **kwargs)
