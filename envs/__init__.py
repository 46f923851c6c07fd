"""Bundled MuJoCo envs: an xArm7 with a 6-actuator dexterous hand on the paper's four skills and two warm-ups.

Importing this package registers the Gymnasium ids ``orthoskill/<task>-v0`` (skills: flip, pick, push, press;
warm-ups: reach, touch, lift, tap); :mod:`lerobot_orthoskill_envs.configs` registers the LeRobot env type
``orthoskill`` (``lerobot-eval --env.type=orthoskill --env.task=flip``). Neither imports MuJoCo: the ids point at
``env:XArmHandEnv`` by name, and gymnasium imports it when an env is made. MuJoCo, gymnasium-robotics and rerun come
with the ``[sim]`` extra.
"""

from gymnasium.envs.registration import register, registry

from .spec import EPISODE_LIMITS, SKILLS, WARMUP_TASKS

GYM_NAMESPACE = "orthoskill"


def gym_id(task: str) -> str:
    return f"{GYM_NAMESPACE}/{task}-v0"


for _name, _limit in EPISODE_LIMITS.items():
    if gym_id(_name) not in registry:
        register(
            id=gym_id(_name),
            entry_point="lerobot_orthoskill_envs.env:XArmHandEnv",
            max_episode_steps=_limit,
            kwargs={"task": _name},
        )

__all__ = ["GYM_NAMESPACE", "SKILLS", "WARMUP_TASKS", "gym_id"]
