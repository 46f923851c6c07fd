"""What the benchmark scripts share: the two X-VLA sizes they measure and an atomic JSON write."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

#: The base the tests and the quick benchmark use (~0.39 M parameters), and a mid-size one (~14.4 M): an 8× wider
#: action head with 4 blocks and a wider Florence text side.
SIZES: dict[str, dict[str, Any]] = {"tiny": {}, "mid": {"hidden_size": 512, "depth": 4, "num_heads": 8}}


def build_xvla(size: str, workdir: Path):
    """A random-init LeRobot X-VLA of the given size (its tokenizer written under ``workdir``), in eval mode."""
    from lerobot_policy_orthoskill.tiny_bases import build_tiny_xvla, tiny_florence_config

    overrides = dict(SIZES[size])
    if size == "mid":
        overrides["florence_config"] = tiny_florence_config(text_dim=256, vision_dim=64)
    return build_tiny_xvla(workdir, seed=0, **overrides).eval()


def start_stage(skill: str, meta, base: Path | None = None, previous: Path | None = None, **config):
    """The policy's real stage path in-process: the first skill from ``base`` (``config``: OrthoSkillConfig fields),
    a later one from the ``previous`` skill checkpoint, as ``lerobot-train --policy.path`` starts it."""
    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    if previous is None:
        return OrthoSkillPolicy(OrthoSkillConfig(base_path=str(base), skill=skill, **config), dataset_meta=meta)
    stage_config = OrthoSkillConfig.from_pretrained(previous)
    stage_config.skill = skill
    return OrthoSkillPolicy.from_pretrained(previous, config=stage_config, dataset_meta=meta, resume=False)


def write_json(path: Path, payload: Any) -> None:
    """Write ``payload`` to ``path`` whole or not at all, and say where."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(path)
    print(f"wrote {path}")
