"""``XArmHandEnv``: a Gymnasium MuJoCo env of the xArm7 + hand on one task, in LeRobot's observation layout.

Observation (``obs_type``):

* ``pixels_agent_pos`` (default): ``{"pixels": {"wrist": HxWx3 uint8, "third_person": HxWx3 uint8},
  "agent_pos": float32[22]}`` — LeRobot maps these to ``observation.images.wrist``,
  ``observation.images.third_person`` and ``observation.state``;
* ``pixels_agent_pos_env_state``: the same plus ``"environment_state": float32[16]`` (object poses,
  ``observation.environment_state``), for fast state-based experiments;
* ``pixels_agent_pos_objects``: the pixels, and ``"agent_pos": float32[38]`` = proprio (22) followed by the
  object poses (16), for policies that read only ``observation.state`` (X-VLA, SmolVLA, pi0 ignore
  ``observation.environment_state``).

Action (``control_mode``): ``"ee"`` (default) — 15-dim end-effector pose + hand closure, see
:mod:`lerobot_orthoskill_envs.robot`; ``"joint"`` — 13-dim: the seven arm joint targets (rad, within the joint
limits) + the six hand closures, straight to the servos (no IK). Control runs at
10 Hz (50 physics steps of 2 ms per env step). ``terminated`` is true when the task's success detector
fires; ``info["is_success"]`` carries it, as LeRobot's rollout expects. Reward: 1 on success, else 0.
"""

from __future__ import annotations

import os
from typing import Any, ClassVar

import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from lerobot_orthoskill.options import choice

from .robot import ACTION_HIGH, ACTION_LOW, ArmHand, rotation_from_6d
from .spec import CAMERAS, ENV_STATE_DIM, ControlMode, ObsType, state_dim
from .tasks import make_task


class XArmHandEnv(MujocoEnv):
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: str = "reach",
        obs_type: str = "pixels_agent_pos",
        image_size: int = 64,
        control_mode: str = "ee",
        render_mode: str | None = "rgb_array",
        render_size: int = 256,
        spread: float = 1.0,
    ) -> None:
        obs_type = choice(ObsType, obs_type, "obs_type")
        control_mode = choice(ControlMode, control_mode, "control_mode")
        if image_size < 16:
            raise ValueError(f"image_size must be at least 16 pixels, got {image_size}")
        self.task = make_task(task, spread)
        self.obs_type = obs_type
        self.image_size = image_size
        image = spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        observation = {
            "pixels": spaces.Dict(dict.fromkeys(CAMERAS, image)),
            "agent_pos": spaces.Box(-np.inf, np.inf, (state_dim(obs_type),), np.float32),
        }
        if obs_type is ObsType.PIXELS_AGENT_POS_ENV_STATE:
            observation["environment_state"] = spaces.Box(-np.inf, np.inf, (ENV_STATE_DIM,), np.float32)
        _require_gl()
        super().__init__(
            str(self.task.scene),
            frame_skip=50,
            observation_space=spaces.Dict(observation),
            render_mode=render_mode,
            width=render_size,
            height=render_size,
            camera_name="third_person",
        )
        self.robot = ArmHand(self.model)
        self.control_mode = control_mode
        low, high = (ACTION_LOW, ACTION_HIGH) if control_mode is ControlMode.EE else self.robot.joint_action_bounds
        self.action_space = spaces.Box(low, high, dtype=np.float32)
        self._cameras = None
        self._q_command = self.robot.home.copy()
        self.task_description = self.task.instruction

    # ------------------------------------------------------------------ gymnasium API
    def _set_action_space(self):  # the actuator-space default is replaced in __init__
        return None

    def reset_model(self) -> dict:
        qpos = self.init_qpos.copy()
        qpos[self.robot.arm_qpos] = self.robot.home
        self.set_state(qpos, self.init_qvel.copy())
        self.task.reset(self.model, self.data, self.np_random)
        self.data.ctrl[self.robot.arm_actuators] = self.robot.home
        self.data.ctrl[self.robot.hand_actuators] = self.robot.hand_ctrl(np.zeros(6))
        mujoco.mj_forward(self.model, self.data)
        # let objects settle on the table before the first observation
        for _ in range(100):
            mujoco.mj_step(self.model, self.data)
        self._q_command = self.robot.home.copy()
        return self._observation()

    def step(self, action):
        action = self.robot.check_action(action, self.action_space.low, self.action_space.high)
        if self.control_mode is ControlMode.EE:
            self._q_command = self.robot.solve_ik(self._q_command, action[:3], rotation_from_6d(action[3:9]))
        else:
            self._q_command = action[:7].copy()
        closure = action[-6:]
        ctrl = self.data.ctrl.copy()
        ctrl[self.robot.arm_actuators] = self._q_command
        ctrl[self.robot.hand_actuators] = self.robot.hand_ctrl(closure)
        self.do_simulation(ctrl, self.frame_skip)
        self.task.update(self.model, self.data, closure)  # commanded closure: passive finger deflection is not closing
        success = self.task.success(self.model, self.data)
        observation = self._observation()
        return observation, float(success), success, False, {"is_success": success}

    def render(self):
        if self.render_mode is None:
            return None
        return self.mujoco_renderer.render(self.render_mode)

    def close(self):
        if self._cameras is not None:
            self._cameras.close()
            self._cameras = None
        super().close()

    # ------------------------------------------------------------------ observation
    def _observation(self) -> dict:
        if self._cameras is None:
            self._cameras = mujoco.Renderer(self.model, self.image_size, self.image_size)
        pixels = {}
        for name in CAMERAS:
            self._cameras.update_scene(self.data, camera=name)
            pixels[name] = self._cameras.render().copy()
        observation = {"pixels": pixels, "agent_pos": self.robot.state(self.data)}
        if self.obs_type is ObsType.PIXELS_AGENT_POS_ENV_STATE:
            observation["environment_state"] = self.task.environment_state(self.model, self.data)
        elif self.obs_type is ObsType.PIXELS_AGENT_POS_OBJECTS:
            objects = self.task.environment_state(self.model, self.data)
            observation["agent_pos"] = np.concatenate([observation["agent_pos"], objects]).astype(np.float32)
        return observation

    def success(self) -> bool:
        return self.task.success(self.model, self.data)


def _require_gl() -> None:
    """Fail early with the fix when no offscreen OpenGL backend can be created."""
    backend = os.environ.get("MUJOCO_GL")
    try:
        context = mujoco.GLContext(16, 16)
        context.make_current()
        context.free()
    except Exception as err:
        raise RuntimeError(
            f"MuJoCo cannot create an offscreen OpenGL context (MUJOCO_GL={backend!r}): {err}. On a headless "
            "machine set MUJOCO_GL=egl (needs libEGL, e.g. Mesa) before importing mujoco"
        ) from err
