"""Pre/post processors of the ``orthoskill`` policy: exactly the base policy's.

OrthoSkill changes no input or output of the base (same features, normalization, tokenizer). When the base is
a pretrained folder with saved pipelines (``policy_preprocessor.json`` / ``policy_postprocessor.json``), those
are loaded as they are, custom steps included, and the dataset's statistics replace LeRobot's normalizer
statistics exactly as ``lerobot-train`` does for any ``--policy.path`` run; so a stage started with
``--policy.base_path`` sees the same processing as the base fine-tuned directly. The folder may be a hub repo id
(e.g. ``lerobot/smolvla_base``), whose saved pipelines are fetched the same way. A base without saved
pipelines (a bare config) gets the ones its own factory builds. Every LeRobot path (train, eval,
rollout, async inference) keeps working unchanged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from .configuration_orthoskill import OrthoSkillConfig

PIPELINE_FILES = (f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json", f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json")


def _has_saved_pipelines(location: str | Path | None, revision: str | None = None) -> bool:
    """Whether a local folder or a hub repo holds LeRobot's saved pre/post pipelines (a hub repo's JSONs are
    fetched into the hub cache, which LeRobot's loader reads next)."""
    if location is None:
        return False
    if Path(location).is_dir():
        return all((Path(location) / name).is_file() for name in PIPELINE_FILES)
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import (
        EntryNotFoundError,
        HFValidationError,
        LocalEntryNotFoundError,
        RepositoryNotFoundError,
    )

    try:
        for name in PIPELINE_FILES:
            hf_hub_download(str(location), name, revision=revision)
    except (EntryNotFoundError, HFValidationError, LocalEntryNotFoundError, RepositoryNotFoundError):
        return False  # a wrong revision (RevisionNotFoundError) is the caller's error and propagates
    return True


def saved_base_pipelines(config: OrthoSkillConfig) -> str | None:
    """Where the base's saved pre/post pipelines are (its folder or hub id), or None (a base without them)."""
    return str(config.base_path) if _has_saved_pipelines(config.base_path) else None


def make_training_preprocessor(config: OrthoSkillConfig, dataset_stats: dict[str, dict[str, Any]] | None = None):
    """The preprocessor ``lerobot-train`` trains this stage with, for the gradient passes to see the same inputs:
    a stage started from a checkpoint (``--policy.path``) loads the checkpoint's saved pipeline, a first stage
    the base's (:func:`make_orthoskill_pre_post_processors`); both take this dataset's statistics, as
    ``lerobot-train`` does outside ``--resume``."""
    base = config.require_base()
    if _has_saved_pipelines(config.pretrained_path, getattr(config, "pretrained_revision", None)):
        normalizer: dict[str, Any] = {
            "features": {**base.input_features, **base.output_features},
            "norm_map": base.normalization_mapping,
        }
        if dataset_stats is not None:
            normalizer["stats"] = dataset_stats
        preprocessor, _ = make_pre_post_processors(
            config,
            pretrained_path=str(config.pretrained_path),
            pretrained_revision=getattr(config, "pretrained_revision", None),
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
