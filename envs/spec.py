"""What LeRobot and the policy need to know about the bundled envs, without importing MuJoCo.

The plugin registers the ``orthoskill`` env type and its robot's normalization steps on import, and every
``lerobot-*`` command imports the plugin: those modules read their sizes and names from here, so a policy-only
install (no ``[sim]`` extra) imports and trains without MuJoCo. The simulation modules (``robot``, ``tasks``,
``env``) take their constants from here too, so the two cannot drift apart.
"""

from __future__ import annotations

from enum import StrEnum

from lerobot_orthoskill.options import choice

#: ``observation.state`` of the robot alone: 7 arm joints, 6 hand closures, tcp position (3) and rotation (6D).
STATE_DIM = 7 + 6 + 3 + 6
#: ``observation.environment_state``: two object poses (position 3 + quaternion 4 each) and 2 task-specific values.
ENV_STATE_DIM = 16
#: Action in ``ee`` control: tcp position (3), rotation (6D), hand closures (6).
ACTION_DIM = 15
#: Action in ``joint`` control: the seven arm joint targets and the six hand closures.
JOINT_ACTION_DIM = 13
CAMERAS = ("wrist", "third_person")


class ObsType(StrEnum):
    """What an observation holds (see :mod:`lerobot_orthoskill_envs.env`)."""

    PIXELS_AGENT_POS = "pixels_agent_pos"
    PIXELS_AGENT_POS_ENV_STATE = "pixels_agent_pos_env_state"
    PIXELS_AGENT_POS_OBJECTS = "pixels_agent_pos_objects"


class ControlMode(StrEnum):
    """How an action drives the robot: an end-effector pose (through IK) or joint targets."""

    EE = "ee"
    JOINT = "joint"


#: The observation types ``orthoskill-record`` writes: every dataset carries ``observation.environment_state``.
RECORD_OBS_TYPES = (ObsType.PIXELS_AGENT_POS_ENV_STATE, ObsType.PIXELS_AGENT_POS_OBJECTS)


#: Episode limit (env steps at 10 Hz) of every bundled task: the paper's four skills, the CPU suite, the warm-ups.
EPISODE_LIMITS: dict[str, int] = {
    "flip": 130,
    "pick": 130,
    "push": 100,
    "press": 80,
    "press_red_first": 80,
    "press_blue_first": 80,
    "slide_left": 50,
    "slide_right": 50,
    "reach": 40,
    "touch": 50,
    "lift": 60,
    "tap": 40,
    "tap_red": 40,
}
#: The language instruction of every bundled task (``task`` in its datasets, ``task_description`` in its env).
INSTRUCTIONS: dict[str, str] = {
    "flip": "flip the cup upright",
    "pick": "pick up apple and place it on plate",
    "push": "push tripod onto sponge",
    "press": "press two buttons in sequence red then blue",
    "press_red_first": "press the red button first then the other",
    "press_blue_first": "press the blue button first then the other",
    "slide_left": "slide the block to the left",
    "slide_right": "slide the block to the right",
    "reach": "reach the green target",
    "touch": "touch the orange block with the fingers",
    "lift": "lift the apple",
    "tap": "tap the blue button",
    "tap_red": "tap the red button",
}
#: The paper's four real-world skills (compound: grasp, carry and place; two buttons in sequence; reorienting a cup),
#: the ``full`` preset, sized for a GPU.
PAPER_SKILLS = ("flip", "pick", "push", "press")
#: The CPU suite, the default preset: short primitives (pressing, a lateral slide) in two conflicting pairs that share
#: a scene and its layouts and differ in one word of their instruction (which button first; which way), ordered so
#: that each skill's partner comes two stages after it.
CPU_SKILLS = ("press_red_first", "slide_left", "press_blue_first", "slide_right")
SKILLS = PAPER_SKILLS + CPU_SKILLS
#: What a base is warmed up on before continual learning: none of the skills, but the motions they are made
#: of (reaching, touching, grasping and lifting, pressing a button), as a pretrained VLA would know them.
WARMUP_TASKS = ("reach", "touch", "lift", "tap", "tap_red")
#: The ``full`` preset's warm-up (the paper's skills), as before the CPU suite.
PAPER_WARMUP_TASKS = ("reach", "touch", "lift", "tap")
#: The CPU suite's warm-up: ``tap_red`` joins ``tap`` so that the base has seen one scene with two instructions (a
#: pretrained VLA follows its instruction; a base warmed up on one task per scene learns to ignore it).
CPU_WARMUP_TASKS = WARMUP_TASKS


def state_dim(obs_type: str) -> int:
    """Size of ``agent_pos`` (``observation.state``) for an observation type."""
    objects = choice(ObsType, obs_type, "obs_type") is ObsType.PIXELS_AGENT_POS_OBJECTS
    return STATE_DIM + ENV_STATE_DIM if objects else STATE_DIM


def action_dim(control_mode: str) -> int:
    """Size of the action for a control mode."""
    return ACTION_DIM if choice(ControlMode, control_mode, "control_mode") is ControlMode.EE else JOINT_ACTION_DIM


def check_task(name: str, what: str = "task") -> str:
    """``name`` if it is a bundled task, else a ValueError that names ``what`` and lists the tasks."""
    if name not in EPISODE_LIMITS:
        raise ValueError(f"{what}={name!r} is not a bundled task; choose one of {sorted(EPISODE_LIMITS)}")
    return name


def check_spread(spread: float, what: str = "spread") -> float:
    """``spread`` if it is in [0, 1] (the share of each initial-state range used), else a ValueError."""
    if not 0.0 <= spread <= 1.0:
        raise ValueError(f"{what} must be in [0, 1] (the share of each initial-state range used), got {spread}")
    return spread
