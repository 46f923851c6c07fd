"""The LeRobot env type ``orthoskill``: ``lerobot-eval --env.type=orthoskill --env.task=flip --policy.path=…``.

Feature names follow LeRobot: ``observation.images.wrist``, ``observation.images.third_person``,
``observation.state`` (22; 38 with ``obs_type=pixels_agent_pos_objects``), optionally
``observation.environment_state`` (16), ``action`` (15).
Importing this module only registers the config; it does not import MuJoCo (sizes come from :mod:`.spec`), which
LeRobot imports only when it first makes an env (``package_name``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE

from lerobot_orthoskill.options import choice

from .spec import (
    CAMERAS,
    ENV_STATE_DIM,
    ControlMode,
    ObsType,
    action_dim,
    check_spread,
    check_task,
    state_dim,
)


@EnvConfig.register_subclass("orthoskill")
@dataclass
class OrthoSkillEnv(EnvConfig):
    task: str | None = "flip"
    fps: int = 10
    episode_length: int | None = None  # None: the task's own limit
    # pixels_agent_pos, pixels_agent_pos_env_state or pixels_agent_pos_objects (see env.py)
    obs_type: ObsType = ObsType.PIXELS_AGENT_POS
    image_size: int = 64
    # ee (15-dim end-effector pose + hand) or joint (13-dim joint targets + hand)
    control_mode: ControlMode = ControlMode.EE
    spread: float = 1.0  # share of each initial-state range used, about its centre (see tasks.Task.spread)
    render_mode: str = "rgb_array"
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_task(self.task, "--env.task")
        self.control_mode = choice(ControlMode, self.control_mode, "--env.control_mode")
        self.obs_type = choice(ObsType, self.obs_type, "--env.obs_type")
        check_spread(self.spread, "--env.spread")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim(self.control_mode),)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(state_dim(self.obs_type),)),
            **{
                f"pixels/{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3))
                for c in CAMERAS
            },
        }
        self.features_map = {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            **{f"pixels/{c}": f"{OBS_IMAGES}.{c}" for c in CAMERAS},
        }
        if self.obs_type is ObsType.PIXELS_AGENT_POS_ENV_STATE:
            self.features["environment_state"] = PolicyFeature(type=FeatureType.ENV, shape=(ENV_STATE_DIM,))
            self.features_map["environment_state"] = OBS_ENV_STATE

    @property
    def package_name(self) -> str:
        return "lerobot_orthoskill_envs"

    @property
    def gym_id(self) -> str:
        return f"orthoskill/{self.task}-v0"

    @property
    def gym_kwargs(self) -> dict:
        kwargs = {
            "obs_type": self.obs_type,
            "image_size": self.image_size,
            "render_mode": self.render_mode,
            "control_mode": self.control_mode,
            "spread": self.spread,
        }
        if self.episode_length is not None:
            kwargs["max_episode_steps"] = self.episode_length
        return kwargs
