"""LeRobot policy plugin ``orthoskill``.

LeRobot's ``register_third_party_plugins()`` imports this package (the distribution is named
``lerobot_policy_orthoskill``); importing the configuration registers the ``orthoskill`` type with
draccus, and LeRobot then finds ``modeling_orthoskill.OrthoSkillPolicy`` and
``processor_orthoskill.make_orthoskill_pre_post_processors`` by naming convention.
"""

from .configuration_orthoskill import OrthoSkillConfig

__all__ = ["OrthoSkillConfig"]

# The bundled MuJoCo envs ship in the same distribution: registering their LeRobot env type here makes
# `lerobot-eval --env.type=orthoskill` parse (LeRobot imports this package before parsing its CLI).
from lerobot_orthoskill_envs import configs as _env_configs  # noqa: F401

# ...and their robot's fixed state/action normalization steps, which the benchmark's bases save in their
# pipelines: LeRobot resolves saved processor steps by registry name when it loads a checkpoint.
from lerobot_orthoskill_envs import normalization as _embodiment_normalization  # noqa: F401
