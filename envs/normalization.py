"""Fixed normalization of the xArm7 + hand's state and action, as LeRobot processor steps.

A policy that regresses raw metres with plain MSE learns the mean trajectory (position variations of a few
centimetres weigh nothing against hand closures in ``[0, 1]``), so the state and action must be scaled. LeRobot's
own ``normalizer_processor`` takes its statistics from the dataset, and ``lerobot-train`` replaces them with each
new dataset's at every stage: in continual learning every earlier skill would then see its inputs rescaled by the
latest skill's statistics (a skill that never closes the hand has a closure std near 0). A pretrained VLA instead
normalizes per embodiment with constants fixed at pretraining, and so do these steps: the centres and scales
below come from the robot and its workspace (joint home posture, the table area the tasks use, the ``[0, 1]``
closure and ``[-1, 1]`` rotation ranges), not from any dataset, and they are saved with the pipeline under their
own registry names, which ``lerobot-train``'s dataset-statistics overrides do not touch.

Put :class:`EmbodimentNormalizerStep` after the base's normalizer (left at IDENTITY for STATE and ACTION) and
:class:`EmbodimentUnnormalizerStep` before its unnormalizer: :func:`add_embodiment_normalization` does both.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .spec import ACTION_DIM, ENV_STATE_DIM, JOINT_ACTION_DIM, STATE_DIM

try:  # LeRobot is a dependency of the distribution, but the envs themselves run without it
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.processor import ProcessorStepRegistry
    from lerobot.processor.normalize_processor import NormalizerProcessorStep, UnnormalizerProcessorStep
except ImportError:  # pragma: no cover - exercised only without lerobot
    ProcessorStepRegistry = None

# Centre / scale of each quantity (a value maps to (value - centre) / scale).
_TABLE_CENTRE = np.array([0.45, 0.0, 0.12])  # metres: the middle of the area the tasks place objects in
_TABLE_SCALE = np.array([0.1, 0.15, 0.1])  # about a task's spread of tcp positions
_HOME_JOINTS = np.array([0.0, -0.5, 0.0, 0.9, 0.0, 1.4, 0.0])  # rad, the home posture's neighbourhood
_JOINT_SCALE = 1.0  # rad: the wrist turns by up to ±π for yawed grasps


def _closure() -> tuple[np.ndarray, np.ndarray]:
    return np.full(6, 0.5), np.full(6, 0.5)


def _tcp() -> tuple[np.ndarray, np.ndarray]:
    return _TABLE_CENTRE, _TABLE_SCALE


def _rot6d() -> tuple[np.ndarray, np.ndarray]:
    return np.zeros(6), np.full(6, 0.5)  # every component lies in [-1, 1]


def _object_slot() -> tuple[np.ndarray, np.ndarray]:
    centre = np.concatenate([[0.45, 0.0, 0.05], np.zeros(4)])  # position on the table, quaternion
    scale = np.concatenate([[0.1, 0.15, 0.05], np.full(4, 0.5)])
    return centre, scale


def embodiment_stats(state_dim: int, action_dim: int = ACTION_DIM) -> dict[str, dict[str, np.ndarray]]:
    """``{"observation.state": {"mean", "std"}, "action": {"mean", "std"}}`` for the env's layouts.

    ``state_dim`` 22 is the proprio (joints 7, closure 6, tcp position 3, tcp rot6d 6); 38 appends the object
    poses (two slots of position 3 + quaternion 4, then 2 task flags). ``action_dim`` 15 is the end-effector
    action (position 3, rot6d 6, closure 6); 13 the joint-space one (joints 7, closure 6).
    """
    proprio = [(_HOME_JOINTS, np.full(7, _JOINT_SCALE)), _closure(), _tcp(), _rot6d()]
    if state_dim == STATE_DIM + ENV_STATE_DIM:
        proprio += [_object_slot(), _object_slot(), (np.full(2, 0.5), np.full(2, 0.5))]
    elif state_dim != STATE_DIM:
        raise ValueError(
            f"no embodiment normalization for a {state_dim}-dim state "
            f"(the env's are {STATE_DIM} and {STATE_DIM + ENV_STATE_DIM})"
        )
    if action_dim == ACTION_DIM:
        action = [_tcp(), _rot6d(), _closure()]
    elif action_dim == JOINT_ACTION_DIM:
        action = [(_HOME_JOINTS, np.full(7, _JOINT_SCALE)), _closure()]
    else:
        raise ValueError(
            f"no embodiment normalization for a {action_dim}-dim action "
            f"(the env's are {ACTION_DIM} and {JOINT_ACTION_DIM})"
        )

    def stack(parts):
        return {
            "mean": np.concatenate([c for c, _ in parts]).astype(np.float32),
            "std": np.concatenate([s for _, s in parts]).astype(np.float32),
        }

    return {"observation.state": stack(proprio), "action": stack(action)}


#: The packaged statistics files, one per layout (state dim, action dim): LeRobot's stats layout, for
#: ``lerobot-train --policy.stats_file=...`` (a first stage that plans the scaling of every skill to come).
STATS_FOLDER = Path(__file__).with_name("assets") / "stats"
LAYOUTS = ((STATE_DIM, ACTION_DIM), (STATE_DIM + ENV_STATE_DIM, ACTION_DIM), (STATE_DIM, JOINT_ACTION_DIM))


def embodiment_stats_file(state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM) -> Path:
    """The packaged JSON of :func:`embodiment_stats` for this layout (``{"observation.state": {"mean", "std"},
    "action": {...}}``, as a dataset's ``meta/stats.json``): pass it as ``--policy.stats_file`` to normalize every
    skill of the bundled robot with the embodiment's constants, whichever skill comes first."""
    if (state_dim, action_dim) not in LAYOUTS:
        embodiment_stats(state_dim, action_dim)  # the error that names the layouts
        raise ValueError(f"no packaged statistics for state {state_dim} / action {action_dim}: one of {LAYOUTS}")
    return STATS_FOLDER / f"xarm7_hand_state{state_dim}_action{action_dim}.json"


def stats_file_text(state_dim: int, action_dim: int) -> str:
    """What :func:`embodiment_stats_file` holds (``python -m lerobot_orthoskill_envs.normalization`` rewrites
    the files from it)."""
    stats = embodiment_stats(state_dim, action_dim)
    # 7 digits: the float32 constants as written above (0.9, not 0.8999999761581421)
    rounded = {k: {n: [float(f"{x:.7g}") for x in v] for n, v in sub.items()} for k, sub in stats.items()}
    return json.dumps(rounded, indent=2) + "\n"


if ProcessorStepRegistry is not None:
    _MEAN_STD = {FeatureType.STATE: NormalizationMode.MEAN_STD, FeatureType.ACTION: NormalizationMode.MEAN_STD}

    @ProcessorStepRegistry.register(name="orthoskill_embodiment_normalizer")
    @dataclass
    class EmbodimentNormalizerStep(NormalizerProcessorStep):
        """LeRobot's normalizer with the embodiment's fixed statistics (its own registry name, so the
        per-dataset statistics ``lerobot-train`` passes to ``normalizer_processor`` leave it alone)."""

    @ProcessorStepRegistry.register(name="orthoskill_embodiment_unnormalizer")
    @dataclass
    class EmbodimentUnnormalizerStep(UnnormalizerProcessorStep):
        """The inverse of :class:`EmbodimentNormalizerStep` for the policy's actions."""

    def embodiment_steps(state_dim: int, action_dim: int = ACTION_DIM) -> tuple[Any, Any]:
        """(normalizer, unnormalizer) for ``observation.state`` and ``action``."""
        stats = embodiment_stats(state_dim, action_dim)
        features = {
            "observation.state": PolicyFeature(FeatureType.STATE, (state_dim,)),
            "action": PolicyFeature(FeatureType.ACTION, (action_dim,)),
        }
        normalizer = EmbodimentNormalizerStep(features=features, norm_map=_MEAN_STD, stats=stats)
        unnormalizer = EmbodimentUnnormalizerStep(
            features={"action": features["action"]}, norm_map=_MEAN_STD, stats=stats
        )
        return normalizer, unnormalizer

    def add_embodiment_normalization(preprocessor, postprocessor, state_dim: int, action_dim: int = ACTION_DIM):
        """Insert the fixed steps right after the preprocessor's ``normalizer_processor`` and right before the
        postprocessor's ``unnormalizer_processor`` (so they run on the device, like LeRobot's)."""
        normalizer, unnormalizer = embodiment_steps(state_dim, action_dim)
        pre_names = [type(s).__name__ for s in preprocessor.steps]
        post_names = [type(s).__name__ for s in postprocessor.steps]
        if "NormalizerProcessorStep" not in pre_names or "UnnormalizerProcessorStep" not in post_names:
            raise ValueError(
                "the pipelines need LeRobot's normalizer/unnormalizer steps to place the embodiment's next to"
            )
        if type(normalizer).__name__ in pre_names:
            raise ValueError("the preprocessor already normalizes with the embodiment's statistics")
        preprocessor.steps.insert(pre_names.index("NormalizerProcessorStep") + 1, normalizer)
        postprocessor.steps.insert(post_names.index("UnnormalizerProcessorStep"), unnormalizer)
        return preprocessor, postprocessor


if __name__ == "__main__":  # rewrite the packaged statistics files
    STATS_FOLDER.mkdir(exist_ok=True)
    for layout in LAYOUTS:
        embodiment_stats_file(*layout).write_text(stats_file_text(*layout))
        print(embodiment_stats_file(*layout))
