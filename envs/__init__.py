"""Bundled MuJoCo envs: an xArm7 with a 6-actuator dexterous hand on the paper's four skills and two warm-ups.

Importing this package registers the Gymnasium ids ``orthoskill/<task>-v0`` (tasks: flip, pick, push,
press, reach, touch); :mod:`lerobot_orthoskill_envs.configs` registers the LeRobot env type
``orthoskill`` (``lerobot-eval --env.type=orthoskill --env.task=flip``).
"""

from gymnasium.envs.registration import register, registry

from .tasks import SKILLS, TASKS, WARMUP_TASKS

GYM_NAMESPACE = "orthoskill"


def gym_id(task: str) -> str:
    return f"{GYM_NAMESPACE}/{task}-v0"


for _name, _task in TASKS.items():
    if gym_id(_name) not in registry:
        register(
            id=gym_id(_name),
            entry_point="lerobot_orthoskill_envs.env:XArmHandEnv",
            max_episode_steps=_task.max_steps,
            kwargs={"task": _name},
        )

__all__ = ["GYM_NAMESPACE", "SKILLS", "TASKS", "WARMUP_TASKS", "gym_id"]
