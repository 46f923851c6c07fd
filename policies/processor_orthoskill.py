"""Pre/post processors of the ``orthoskill`` policy: exactly the base policy's.

OrthoSkill changes no input or output of the base (same features, normalization, tokenizer), so the
pipelines are built by the base's own factory, which keeps every LeRobot path (train, eval, rollout,
async inference) working unchanged.
"""

from __future__ import annotations

from typing import Any

from lerobot.policies.factory import make_pre_post_processors

from .configuration_orthoskill import OrthoSkillConfig


def make_orthoskill_pre_post_processors(
    config: OrthoSkillConfig,
    dataset_stats: dict[str, dict[str, Any]] | None = None,
    dataset_meta: Any | None = None,
):
    base = config.require_base()
    kwargs: dict[str, Any] = {"dataset_stats": dataset_stats}
    if dataset_meta is not None:
        kwargs["dataset_meta"] = dataset_meta
    return make_pre_post_processors(base, **kwargs)
