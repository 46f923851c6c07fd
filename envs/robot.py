"""The xArm7 + hand: the 15-dim end-effector action, differential IK on MuJoCo's Jacobians, proprio state.

Action (float32, 15): ``[x, y, z, r6d(6), hand(6)]``

* ``x, y, z`` — the tool point ``tcp`` (in the palm) in the world frame, metres; the arm's base is at the
  origin, the table top at ``z = 0``. Bounds :data:`POSITION_LOW` / :data:`POSITION_HIGH`.
* ``r6d`` — the tool orientation as the first two columns of its rotation matrix in the world frame
  (X-VLA's / LeRobot's ``mat_to_rotate6d`` convention), decoded by Gram–Schmidt; bounds ``[-1, 1]``.
* ``hand`` — closure of ``thumb_rotation, thumb_bend, index, middle, ring, pinky`` in ``[0, 1]``
  (0 open, 1 closed), mapped linearly onto each actuator's range.

Out-of-range values are clipped to the bounds; non-finite values raise :class:`ValueError`. Each step the
target pose is turned into joint targets for the arm's position servos by damped least squares on the
site Jacobian (a few iterations on a scratch ``MjData``), with a null-space pull toward the home posture (the
arm's start at every reset), which the model holds as its ``home`` keyframe.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .spec import ACTION_DIM, STATE_DIM  # noqa: F401 (re-exported: the robot's sizes)

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
HAND_ACTUATORS = ("thumb_rotation", "thumb_bend", "index", "middle", "ring", "pinky")
TCP_SITE = "tcp"

POSITION_LOW = np.array([0.10, -0.45, -0.02], dtype=np.float32)
POSITION_HIGH = np.array([0.75, 0.45, 0.60], dtype=np.float32)
ACTION_LOW = np.concatenate([POSITION_LOW, -np.ones(6, np.float32), np.zeros(6, np.float32)])
ACTION_HIGH = np.concatenate([POSITION_HIGH, np.ones(6, np.float32), np.ones(6, np.float32)])

#: The tool pointing straight down (palm toward -y): tool x = world x, tool z = world -z.
DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
#: The model's keyframe holding the home posture: the tool at :data:`HOME_POSITION`, pointing :data:`DOWN`.
HOME_KEY = "home"
#: Where the home posture puts the tool point: 0.25 m above the table.
HOME_POSITION = np.array([0.35, 0.0, 0.25])
#: The seed (and null-space rest) of the 200-iteration :meth:`ArmHand.solve_ik` that gave the ``home`` keyframe's arm
#: posture (the tests re-solve it and check the keyframe still agrees).
HOME_GUESS = np.array([0.0, -0.5, 0.0, 0.9, 0.0, 1.4, 0.0])


def rotation_to_6d(matrix: np.ndarray) -> np.ndarray:
    """First two columns of a rotation matrix, as ``lerobot.policies.xvla.utils.mat_to_rotate6d``."""
    return np.concatenate([matrix[:3, 0], matrix[:3, 1]]).astype(np.float32)


def rotation_from_6d(r6d: np.ndarray) -> np.ndarray:
    """Gram–Schmidt back to a rotation matrix (the inverse of :func:`rotation_to_6d`)."""
    a1, a2 = np.asarray(r6d[:3], float), np.asarray(r6d[3:6], float)
    b1 = a1 / max(np.linalg.norm(a1), 1e-9)
    b2 = a2 - b1 * (b1 @ a2)
    norm = np.linalg.norm(b2)
    if norm < 1e-6:  # degenerate (parallel columns): pick any orthogonal direction
        b2 = np.cross(b1, [0.0, 0.0, 1.0] if abs(b1[2]) < 0.9 else [0.0, 1.0, 0.0])
        norm = np.linalg.norm(b2)
    b2 = b2 / norm
    return np.stack([b1, b2, np.cross(b1, b2)], axis=1)


class ArmHand:
    """Indices, IK and state of the xArm7 + hand in one compiled scene."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.scratch = mujoco.MjData(model)
        self.arm_qpos = np.array([model.joint(n).qposadr[0] for n in ARM_JOINTS])
        self.arm_dof = np.array([model.joint(n).dofadr[0] for n in ARM_JOINTS])
        self.arm_actuators = np.array([model.actuator(n).id for n in ARM_JOINTS])
        self.hand_actuators = np.array([model.actuator(n).id for n in HAND_ACTUATORS])
        self.hand_qpos = np.array([model.joint(model.actuator(n).trnid[0]).qposadr[0] for n in HAND_ACTUATORS])
        self.hand_range = model.actuator_ctrlrange[self.hand_actuators].copy()
        self.arm_range = model.jnt_range[[model.joint(n).id for n in ARM_JOINTS]].copy()
        self.tcp = model.site(TCP_SITE).id
        self.home = model.key(HOME_KEY).qpos[self.arm_qpos].copy()

    # ------------------------------------------------------------------ kinematics
    def tcp_pose(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        return data.site_xpos[self.tcp].copy(), data.site_xmat[self.tcp].reshape(3, 3).copy()

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.scratch.qpos[self.arm_qpos] = q
        mujoco.mj_kinematics(self.model, self.scratch)
        return self.tcp_pose(self.scratch)

    def solve_ik(
        self,
        q_seed: np.ndarray,
        position: np.ndarray,
        rotation: np.ndarray,
        iterations: int = 8,
        damping: float = 0.05,
        rotation_weight: float = 0.5,
        null_gain: float = 0.05,
        rest: np.ndarray | None = None,
    ) -> np.ndarray:
        """Joint targets reaching ``(position, rotation)``: damped least squares from ``q_seed``.

        The null-space pull goes toward ``rest``, the home posture unless given.
        """
        q = np.array(q_seed, dtype=float)
        rest = self.home if rest is None else rest
        jacp = np.zeros((3, self.model.nv))
        jacr = np.zeros((3, self.model.nv))
        quat = np.zeros(4)
        error_rot = np.zeros(3)
        for _ in range(iterations):
            current_pos, current_rot = self.forward(q)
            mujoco.mj_comPos(self.model, self.scratch)
            mujoco.mj_jacSite(self.model, self.scratch, jacp, jacr, self.tcp)
            mujoco.mju_mat2Quat(quat, (rotation @ current_rot.T).ravel())
            mujoco.mju_quat2Vel(error_rot, quat, 1.0)
            error = np.concatenate([position - current_pos, rotation_weight * error_rot])
            jac = np.vstack([jacp[:, self.arm_dof], rotation_weight * jacr[:, self.arm_dof]])
            jjt = jac @ jac.T + damping**2 * np.eye(6)
            step = jac.T @ np.linalg.solve(jjt, error)
            pinv = jac.T @ np.linalg.solve(jjt, jac)
            step += (np.eye(7) - pinv) @ (null_gain * (rest - q))
            q = np.clip(q + step, self.arm_range[:, 0], self.arm_range[:, 1])
        return q

    # ------------------------------------------------------------------ action and state
    @staticmethod
    def check_action(action: np.ndarray, low: np.ndarray = ACTION_LOW, high: np.ndarray = ACTION_HIGH) -> np.ndarray:
        """Shape and finiteness checked (``ValueError``), then clipped to ``[low, high]``."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != low.shape:
            layout = "[xyz(3), rot6d(6), hand(6)]" if low.shape == (ACTION_DIM,) else "[arm joints(7), hand(6)]"
            raise ValueError(f"action must have shape {low.shape} = {layout}, got {action.shape}")
        if not np.isfinite(action).all():
            raise ValueError(
                f"action has non-finite entries at {np.flatnonzero(~np.isfinite(action)).tolist()}: the policy "
                "produced NaN/inf; check its inputs and normalization"
            )
        return np.clip(action, low, high)

    @property
    def joint_action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the joint-space action: the arm's joint limits (rad) and hand closure in [0, 1]."""
        low = np.concatenate([self.arm_range[:, 0], np.zeros(6)]).astype(np.float32)
        high = np.concatenate([self.arm_range[:, 1], np.ones(6)]).astype(np.float32)
        return low, high

    def hand_ctrl(self, closure: np.ndarray) -> np.ndarray:
        low, high = self.hand_range[:, 0], self.hand_range[:, 1]
        return low + np.clip(closure, 0.0, 1.0) * (high - low)

    def hand_closure(self, data: mujoco.MjData) -> np.ndarray:
        low, high = self.hand_range[:, 0], self.hand_range[:, 1]
        return np.clip((data.qpos[self.hand_qpos] - low) / (high - low), 0.0, 1.0)

    def state(self, data: mujoco.MjData) -> np.ndarray:
        """Proprio: arm joints (7, rad), hand closure (6, 0–1), tcp position (3, m), tcp rot6d (6)."""
        position, rotation = self.tcp_pose(data)
        return np.concatenate(
            [data.qpos[self.arm_qpos], self.hand_closure(data), position, rotation_to_6d(rotation)]
        ).astype(np.float32)

    def pose_action(self, position: np.ndarray, rotation: np.ndarray, closure: np.ndarray | float) -> np.ndarray:
        """The action that asks for ``position``/``rotation`` and hand ``closure`` (scalar: all six)."""
        closure = np.broadcast_to(np.asarray(closure, dtype=np.float32), (6,))
        return np.concatenate([np.asarray(position, np.float32), rotation_to_6d(rotation), closure]).astype(np.float32)
