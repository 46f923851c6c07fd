"""Scripted experts: privileged waypoint plans in the same 15-dim action space a policy uses.

An expert reads the scene at reset (object poses, the hand's fingertip geometry) and plans a list of
waypoints ``(tcp position, tool rotation, hand closure, steps)``; :meth:`WaypointExpert.act` interpolates
positions linearly between them, one env step at a time. They are open-loop over the plan, so a demo is
a deterministic function of the seed.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .robot import DOWN


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yawed(yaw: float) -> np.ndarray:
    """The tool pointing down, turned by ``yaw`` about the world z axis."""
    return _rz(yaw) @ DOWN


def tilted(pitch: float, roll: float, yaw: float = 0.0) -> np.ndarray:
    """The tool pointing down, tilted by ``pitch`` about world y and ``roll`` about world x (then ``yaw``)."""
    return _rz(yaw) @ _ry(pitch) @ _rx(roll) @ DOWN


@dataclass
class Waypoint:
    position: np.ndarray
    rotation: np.ndarray
    closure: float | np.ndarray  # one value for all six hand actuators, or six
    steps: int


class WaypointExpert:
    """Base class: subclasses implement :meth:`plan`."""

    def __init__(self, env) -> None:
        self.env = env.unwrapped
        self.robot = self.env.robot
        self._actions: list[np.ndarray] = []

    # geometry of the open hand relative to the tcp, measured on the model (pointing down)
    def finger_offsets(self) -> tuple[float, float]:
        """(how far the lowest fingertip reaches below the tcp, the finger row's offset from the tcp along
        the tool's y axis) for the open hand."""
        model, data = self.env.model, self.env.data
        tcp = data.site_xpos[self.robot.tcp]
        rotation = data.site_xmat[self.robot.tcp].reshape(3, 3)
        ends = []
        for name in ("index_tip", "middle_tip", "ring_tip", "pinky_tip"):
            geom = model.geom(name).id
            center = data.geom_xpos[geom]
            axis = data.geom_xmat[geom].reshape(3, 3)[:, 2]
            half, radius = model.geom_size[geom][1], model.geom_size[geom][0]
            both = [rotation.T @ (center + sign * axis * half - tcp) for sign in (1.0, -1.0)]
            ends.append(max(both, key=lambda v: v[2]) + np.array([0, 0, radius]))
        ends = np.array(ends)
        return float(ends[:, 2].max()), float(ends[:, 1].mean())

    def reset(self) -> None:
        self._actions = []
        position, rotation = self.robot.tcp_pose(self.env.data)
        current = Waypoint(position, rotation, np.zeros(6), 0)
        for waypoint in self.plan():
            self._actions += self.segment(current, waypoint)
            current = waypoint

    def segment(self, start: Waypoint, end: Waypoint) -> list[np.ndarray]:
        """Actions moving linearly from ``start`` to ``end`` (position and hand closure) in ``end.steps``."""
        actions = []
        for k in range(1, end.steps + 1):
            alpha = k / end.steps
            position = (1 - alpha) * start.position + alpha * end.position
            closure = (1 - alpha) * np.broadcast_to(start.closure, (6,)) + alpha * np.broadcast_to(end.closure, (6,))
            actions.append(self.robot.pose_action(position, end.rotation, closure))
        return actions

    def act(self, step: int) -> np.ndarray:
        if not self._actions:
            self.reset()
        if step >= len(self._actions):
            feedback = self.feedback(step - len(self._actions))
            if feedback is not None:
                return feedback
        return self._actions[min(step, len(self._actions) - 1)]

    def feedback(self, step: int) -> np.ndarray | None:
        """Closed-loop actions after the planned waypoints (None: hold the last waypoint)."""
        return None

    def plan(self) -> list[Waypoint]:
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self._actions)


class ReachExpert(WaypointExpert):
    def plan(self):
        return [
            Waypoint(self.env.task.target(self.env.model), DOWN, 0.0, 15),
            Waypoint(self.env.task.target(self.env.model), DOWN, 0.0, 5),
        ]


class TouchExpert(WaypointExpert):
    def plan(self):
        reach, row = self.finger_offsets()
        rotation = DOWN
        block = self.env.data.body("block").xpos.copy()
        top = block[2] + self.env.model.geom("block").size[2]
        fingers_over = block - rotation[:, 1] * row  # put the finger row over the block centre
        above = np.array([fingers_over[0], fingers_over[1], top + reach + 0.08])
        touch = np.array([fingers_over[0], fingers_over[1], top + reach - 0.01])
        return [
            Waypoint(above, rotation, 0.0, 14),
            Waypoint(touch, rotation, 0.0, 10),
            Waypoint(touch, rotation, 0.0, 4),
        ]


class PressExpert(WaypointExpert):
    buttons = ("button_a", "button_b")  # in the order they are pressed

    def plan(self):
        reach, row = self.finger_offsets()
        rotation = DOWN
        plan = []
        for button in self.buttons:
            center = self.env.data.body(button).xpos.copy()
            top = center[2] + self.env.model.geom(button).size[1]
            over = center - rotation[:, 1] * row
            hover = np.array([over[0], over[1], top + reach + 0.06])
            press = np.array([over[0], over[1], top + reach - 0.04])
            plan += [
                Waypoint(hover, rotation, 0.0, 12),
                Waypoint(press, rotation, 0.0, 8),
                Waypoint(press, rotation, 0.0, 5),
                Waypoint(hover, rotation, 0.0, 6),
            ]
        return plan


class PushExpert(WaypointExpert):
    """Line the finger row up behind the tripod, just above the table, then push it closed-loop: each step
    the row aims at the point behind the tripod's current position on the line to the sponge."""

    object_radius = 0.05
    lead = 0.05  # how far past the contact point each step aims (sets the push speed)
    hand = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # thumb swung over the palm, out of the way; fingers straight

    def plan(self):
        reach, row = self.finger_offsets()
        tripod, sponge = self._positions()
        direction = (sponge - tripod) / max(np.linalg.norm(sponge - tripod), 1e-6)
        # the finger row (tool x) across the push direction; the palm side (tool y) facing it
        rotation = yawed(np.arctan2(direction[1], direction[0]) + np.pi / 2)
        if rotation[:2, 1] @ direction < 0:
            rotation = yawed(np.arctan2(direction[1], direction[0]) - np.pi / 2)
        self._rotation, self._offset, self._height = rotation, rotation[:, 1] * row, 0.012 + reach
        start = np.array([*(tripod - direction * (self.object_radius + 0.04)), self._height]) - self._offset
        return [
            Waypoint(start + np.array([0, 0, 0.1]), rotation, self.hand, 14),
            Waypoint(start, rotation, self.hand, 8),
        ]

    def _positions(self):
        data = self.env.data
        return data.body("tripod").xpos[:2].copy(), data.body("sponge").xpos[:2].copy()

    def feedback(self, step):
        tripod, sponge = self._positions()
        gap = sponge - tripod
        if np.linalg.norm(gap) < 0.015:  # on target: lift away
            position = self.robot.tcp_pose(self.env.data)[0] + np.array([0, 0, 0.05])
            return self.robot.pose_action(position, self._rotation, self.hand)
        direction = gap / np.linalg.norm(gap)
        row = tripod - direction * (self.object_radius - self.lead)
        return self.robot.pose_action(np.array([*row, self._height]) - self._offset, self._rotation, self.hand)


class PressInOrderExpert(PressExpert):
    """Press's approach and press on both buttons, in the task's order."""

    def plan(self):
        self.buttons = tuple(self.env.task.order)
        return super().plan()


class SlideExpert(WaypointExpert):
    """Lower the finger row beside the block, on the side away from the goal, just above the table; then sweep it
    across, closed-loop: each step the row aims ``lead`` past the block's trailing face, along the slide."""

    half = 0.03  # the block's half size
    lead = 0.03
    overshoot = 0.02  # slide this much past the success distance, then lift away
    hand = PushExpert.hand  # the thumb swung over the palm (straight, it catches the block)

    def plan(self):
        reach, row = self.finger_offsets()
        task = self.env.task
        self._direction = np.array([0.0, task.direction])
        # the finger row (tool x) across the slide; the palm side (tool y) facing it
        rotation = yawed(np.arctan2(self._direction[1], self._direction[0]) + np.pi / 2)
        if rotation[:2, 1] @ self._direction < 0:
            rotation = yawed(np.arctan2(self._direction[1], self._direction[0]) - np.pi / 2)
        self._rotation, self._offset, self._height = rotation, rotation[:, 1] * row, 0.012 + reach
        self._goal = task._progress["start"][1] + task.direction * (task.distance + self.overshoot)
        block = self.env.data.body("block").xpos[:2].copy()
        start = np.array([*(block - self._direction * (self.half + 0.04)), self._height]) - self._offset
        return [
            Waypoint(start + np.array([0, 0, 0.1]), rotation, self.hand, 12),
            Waypoint(start, rotation, self.hand, 8),
        ]

    def feedback(self, step):
        block = self.env.data.body("block").xpos[:2].copy()
        if self.env.task.direction * (block[1] - self._goal) >= 0:  # far enough: lift away
            position = self.robot.tcp_pose(self.env.data)[0] + np.array([0, 0, 0.05])
            return self.robot.pose_action(position, self._rotation, self.hand)
        row = block - self._direction * (self.half - self.lead)
        return self.robot.pose_action(np.array([*row, self._height]) - self._offset, self._rotation, self.hand)


class PickExpert(WaypointExpert):
    """A tilted top-down enveloping grasp: fingers and thumb straddle the apple, close, lift; then carry so the
    *apple* (not the tcp) ends over the plate, lower it to ~2 cm above the plate and let go.

    The tilt (pitch 0.35 rad, roll −0.7 rad) and the grasp height (4.5 cm above the apple's centre) were found by a
    grid search over grasps that hold the apple through a sideways move; the scene's noslip solver keeps it held.
    """

    rotation = tilted(0.35, -0.7)
    grasp_height = 0.045
    closed = np.array([0.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    carry_steps, lower_steps, release_steps, retreat_steps = 40, 10, 6, 8
    drop_height = 0.02

    def plan(self):
        self._carry: list[np.ndarray] | None = None
        return self.grasp_and_lift(self.env.data.body("apple").xpos.copy(), self.rotation)

    def grasp_and_lift(self, center: np.ndarray, rotation: np.ndarray) -> list[Waypoint]:
        """Approach along the tool axis, close around ``center`` from ``grasp_height`` above it, lift 15 cm."""
        grasp = center + np.array([0.0, 0.0, self.grasp_height])
        before = grasp - rotation[:, 2] * 0.08  # back off along the tool axis
        shut = self.closed
        return [
            Waypoint(before + np.array([0.0, 0.0, 0.05]), rotation, 0.0, 12),
            Waypoint(before, rotation, 0.0, 6),
            Waypoint(grasp, rotation, 0.0, 8),
            Waypoint(grasp, rotation, shut, 8),
            Waypoint(grasp + np.array([0.0, 0.0, 0.15]), rotation, shut, 12),
        ]

    def feedback(self, step):
        if self._carry is None:  # after the lift: aim the apple, wherever it sits in the hand, at the plate
            data = self.env.data
            tcp = self.robot.tcp_pose(data)[0]
            apple, plate = data.body("apple").xpos.copy(), data.body("plate").xpos.copy()
            offset = tcp - apple
            carry = np.array([plate[0] + offset[0], plate[1] + offset[1], tcp[2]])
            plate_top = plate[2] + self.env.model.geom("plate").size[1]
            radius = self.env.model.geom("apple").size[0]
            put = carry - np.array([0.0, 0.0, apple[2] - (plate_top + radius + self.drop_height)])
            rot, shut = self.rotation, self.closed
            lifted = Waypoint(tcp, rot, shut, 0)
            route = [
                Waypoint(carry, rot, shut, self.carry_steps),
                Waypoint(put, rot, shut, self.lower_steps),
                Waypoint(put, rot, 0.0, self.release_steps),
                Waypoint(put + np.array([0.0, 0.0, 0.1]), rot, 0.0, self.retreat_steps),
            ]
            self._carry = []
            for waypoint in route:
                self._carry += self.segment(lifted, waypoint)
                lifted = waypoint
        return self._carry[min(step, len(self._carry) - 1)]


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues: the rotation by ``angle`` about ``axis``."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


class FlipExpert(PickExpert):
    """Pick's grasp with the finger row along the lying cup's axis; lift; turn the hand about the horizontal axis
    that brings the cup's bottom down; lower it to just above the table and let go.
    """

    turn_steps = 20
    clearance = 0.012

    def plan(self):
        data = self.env.data
        axis = data.body("cup").xmat.reshape(3, 3)[:, 2].copy()
        axis[2] = 0.0
        row = self.rotation[:, 0].copy()
        row[2] = 0.0
        yaw = np.arctan2(axis[1], axis[0]) - np.arctan2(row[1], row[0])
        self._grip = _rz(yaw) @ self.rotation
        self._carry = None
        return self.grasp_and_lift(data.body("cup").xpos.copy(), self._grip)

    def feedback(self, step):
        if self._carry is None:
            data, shut = self.env.data, self.closed
            bottom = -data.body("cup").xmat.reshape(3, 3)[:, 2]
            down = np.array([0.0, 0.0, -1.0])
            turn_axis = np.cross(bottom, down)
            if np.linalg.norm(turn_axis) < 1e-6:
                turn_axis = np.array([1.0, 0.0, 0.0])
            angle = float(np.arccos(np.clip(bottom @ down, -1.0, 1.0)))
            tcp = self.robot.tcp_pose(data)[0]
            current = Waypoint(tcp, self._grip, shut, 0)
            self._carry = []
            for k in range(1, self.turn_steps + 1):
                waypoint = Waypoint(tcp, axis_rotation(turn_axis, angle * k / self.turn_steps) @ self._grip, shut, 1)
                self._carry += self.segment(current, waypoint)
                current = waypoint
            self._turned = current.rotation
            self._stand = None
        if step < len(self._carry):
            return self._carry[step]
        if self._stand is None:  # upright now: lower so the bottom clears the table by `clearance`, then let go
            data, shut, rot = self.env.data, self.closed, self._turned
            half = self.env.model.geom("cup_wall").size[1] + self.env.model.geom("cup_bottom").size[1]
            tcp = self.robot.tcp_pose(data)[0]
            put = tcp - np.array([0.0, 0.0, data.body("cup").xpos[2] - (half + self.clearance)])
            current = Waypoint(tcp, rot, shut, 0)
            self._stand = []
            for waypoint in (
                Waypoint(put, rot, shut, 12),
                Waypoint(put, rot, 0.0, 6),
                Waypoint(put - rot[:, 2] * 0.05 + [0, 0, 0.05], rot, 0.0, 8),
            ):
                self._stand += self.segment(current, waypoint)
                current = waypoint
        return self._stand[min(step - len(self._carry), len(self._stand) - 1)]


class LiftExpert(PickExpert):
    """Pick's grasp and lift, then hold."""

    def feedback(self, step):
        return None


class TapExpert(PressExpert):
    """Press's approach and press on the task's one button only."""

    def plan(self):
        self.buttons = (self.env.task.button,)
        return super().plan()


EXPERTS = {
    "lift": LiftExpert,
    "tap": TapExpert,
    "tap_red": TapExpert,
    "reach": ReachExpert,
    "touch": TouchExpert,
    "press": PressExpert,
    "press_red_first": PressInOrderExpert,
    "press_blue_first": PressInOrderExpert,
    "slide_left": SlideExpert,
    "slide_right": SlideExpert,
    "push": PushExpert,
    "pick": PickExpert,
    "flip": FlipExpert,
}


def noisy_execution(action: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """What the env executes in a noise-injected (DART) demo: the expert's ``action`` with N(0, scale²) metres added to
    its tcp position (a copy; the frame keeps the clean action as its label). ``scale`` 0: the action itself."""
    if not scale:
        return action
    executed = action.copy()
    executed[:3] += rng.normal(0.0, scale, 3)
    return executed


def make_expert(env) -> WaypointExpert:
    task = env.unwrapped.task.name
    if task not in EXPERTS:
        raise NotImplementedError(f"no scripted expert for task {task!r} yet (have {sorted(EXPERTS)})")
    return EXPERTS[task](env)


class ExpertStep(NamedTuple):
    """One env step of an expert episode: the ``observation`` the expert acted from, its clean ``action``, and what
    ``env.step`` returned for the action executed."""

    observation: dict
    action: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    info: dict


def expert_rollout(
    env, seed: int, expert: WaypointExpert | None = None, action_noise: float = 0.0
) -> Iterator[ExpertStep]:
    """One expert episode from ``env.reset(seed=seed)``, an :class:`ExpertStep` per env step, until the episode
    terminates or truncates or the task's step limit runs out.

    ``action_noise`` σ > 0 executes :func:`noisy_execution` of each action (DART), with noise drawn from the seed
    alone; the yielded action stays the expert's clean one. ``expert``: the task's own (:func:`make_expert`) unless
    given; it plans after the reset."""
    observation, _ = env.reset(seed=seed)
    expert = make_expert(env) if expert is None else expert  # not `or`: an unplanned expert has len 0
    expert.reset()
    noise = np.random.default_rng([seed, 0xDA27])  # the episode's noise depends on its seed only
    for step in range(env.unwrapped.task.max_steps):
        action = expert.act(step)
        following, reward, terminated, truncated, info = env.step(noisy_execution(action, noise, action_noise))
        yield ExpertStep(observation, action, reward, terminated, truncated, info)
        if terminated or truncated:
            return
        observation = following


def run_expert(env, seed: int, expert: WaypointExpert | None = None) -> tuple[bool, int]:
    """One expert episode; returns (success, steps)."""
    steps = 0
    for steps, step in enumerate(expert_rollout(env, seed, expert), start=1):
        if step.terminated or step.truncated:
            return bool(step.info["is_success"]), steps
    return bool(env.unwrapped.success()), steps
