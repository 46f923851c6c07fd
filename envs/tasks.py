"""The tasks: scene, instruction, seeded initial conditions, success from physics state, object state.

Skills: the paper's four real-world skills ``flip``, ``pick``, ``push``, ``press`` (the ``full`` preset), and the
CPU suite ``press_red_first``, ``press_blue_first`` (press's scene), ``slide_left``, ``slide_right`` (a loose block),
short primitives in two conflicting pairs (the default preset). Warm-up tasks (none of the skills, for warming a base
up before continual learning): ``reach``, ``touch``, ``lift``, ``tap``, ``tap_red``.

``environment_state`` has a fixed layout for every task (so multi-task data stacks):
``[object₁ pos(3) quat(4), object₂ pos(3) quat(4), aux(2)]`` — see each task's ``objects`` and ``aux``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from .spec import (  # noqa: F401 (re-exported)
    CPU_SKILLS,
    CPU_WARMUP_TASKS,
    ENV_STATE_DIM,
    EPISODE_LIMITS,
    INSTRUCTIONS,
    PAPER_SKILLS,
    PAPER_WARMUP_TASKS,
    SKILLS,
    WARMUP_TASKS,
    check_spread,
    check_task,
)

SCENES = Path(__file__).parent / "assets" / "scenes"


@dataclass
class Task:
    """Base class; subclasses fill in the scene specifics."""

    name: str = ""
    instruction: str = ""
    max_steps: int = 100
    objects: tuple[str, ...] = ()  # bodies whose poses go into environment_state
    # Scale of the initial-state ranges about their centres (1: the full ranges; 0.5: half as wide on every axis).
    # The draws are the same at any spread (u ↦ centre + spread·(u − centre)), so a seed lays a scene out alike.
    spread: float = 1.0
    _progress: dict = field(default_factory=dict)

    def uniform(self, rng: np.random.Generator, low, high, size=None) -> np.ndarray:
        """``rng.uniform(low, high)`` with the range scaled by :attr:`spread` about its centre."""
        u = rng.uniform(low, high, size=size)
        centre = (np.asarray(low, dtype=float) + np.asarray(high, dtype=float)) / 2
        return centre + self.spread * (u - centre)

    @property
    def scene(self) -> Path:
        return SCENES / f"{self.name}.xml"

    def reset(self, model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
        """Place the objects (data.qpos / model.body_pos) from ``rng``; mj_forward is called afterwards."""
        self._progress = {}

    def update(self, model: mujoco.MjModel, data: mujoco.MjData, closure: np.ndarray) -> None:
        """Called after every env step (for sequence tasks)."""

    def success(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        raise NotImplementedError

    def aux(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        return np.zeros(2)

    def environment_state(self, model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
        slots = []
        for name in (*self.objects, None, None)[:2]:
            if name is None:
                slots.append(np.zeros(7))
            else:
                body = data.body(name)
                slots.append(np.concatenate([body.xpos, body.xquat]))
        return np.concatenate([*slots, self.aux(model, data)]).astype(np.float32)


def _place_free(model, data, joint: str, xy: np.ndarray, z: float, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
    """Put a free joint's body at ``(x, y, z)`` with orientation ``quat`` (gymnasium-robotics' joint setter checks the
    joint's name and the value's size against its type). Imported on first use: importing gymnasium_robotics
    registers its own envs and prints a notice, which every LeRobot command would show if the plugin imported it."""
    from gymnasium_robotics.utils import mujoco_utils

    mujoco_utils.set_joint_qpos(model, data, joint, [xy[0], xy[1], z, *quat])


def _at_rest(data, joint_dof: int, limit: float = 0.05) -> bool:
    return bool(np.linalg.norm(data.qvel[joint_dof : joint_dof + 6]) < limit)


def _separated_xy(task, rng, low, high, min_distance, count=2, tries=20_000):
    """``count`` points in the (spread-scaled) box, the first two ``min_distance`` apart (rejection sampling)."""
    diagonal = float(np.linalg.norm(np.asarray(high, float) - np.asarray(low, float)))
    for _ in range(tries):
        points = task.uniform(rng, low, high, size=(count, 2))
        if count < 2 or np.linalg.norm(points[0] - points[1]) >= min_distance:
            return points
    # near (or past) the spread whose box can no longer hold the separation the draws almost never fit
    raise ValueError(
        f"spread {task.spread} is too narrow for {task.name!r}: its objects must be {min_distance} m "
        f"apart, which needs spread >= {min_distance / diagonal:.2f} (and more for quick draws); "
        f"pass a larger spread"
    )


# ---------------------------------------------------------------------- warm-up
@dataclass
class Reach(Task):
    name: str = "reach"
    instruction: str = INSTRUCTIONS["reach"]
    max_steps: int = EPISODE_LIMITS["reach"]
    objects: tuple[str, ...] = ("world",)

    def reset(self, model, data, rng):
        super().reset(model, data, rng)
        model.site("target").pos = self.uniform(rng, [0.3, -0.25, 0.12], [0.6, 0.25, 0.35])

    def target(self, model) -> np.ndarray:
        return model.site("target").pos.copy()

    def success(self, model, data):
        return bool(np.linalg.norm(data.site("tcp").xpos - self.target(model)) < 0.03)

    def environment_state(self, model, data):
        return np.concatenate([self.target(model), [1, 0, 0, 0], np.zeros(9)]).astype(np.float32)


@dataclass
class Touch(Task):
    name: str = "touch"
    instruction: str = INSTRUCTIONS["touch"]
    max_steps: int = EPISODE_LIMITS["touch"]
    objects: tuple[str, ...] = ("block",)

    def reset(self, model, data, rng):
        super().reset(model, data, rng)
        model.body("block").pos[:2] = self.uniform(rng, [0.32, -0.25], [0.58, 0.25])

    def success(self, model, data):
        block = model.geom("block").id
        tips = {model.geom(f"{f}_tip").id for f in ("index", "middle", "ring", "pinky")}
        return any({c.geom1, c.geom2} & tips and block in (c.geom1, c.geom2) for c in data.contact[: data.ncon])


# ---------------------------------------------------------------------- skills
@dataclass
class Press(Task):
    """Press the red button, then the blue one, with the fingers open (closure ≤ 0.3)."""

    name: str = "press"
    instruction: str = INSTRUCTIONS["press"]
    max_steps: int = EPISODE_LIMITS["press"]
    objects: tuple[str, ...] = ("button_a", "button_b")
    pressed_depth: float = 0.005
    max_closure: float = 0.3

    def reset(self, model, data, rng):
        super().reset(model, data, rng)
        a, b = _separated_xy(self, rng, [0.33, -0.25], [0.57, 0.25], 0.15)
        model.body("button_a_base").pos[:2] = a
        model.body("button_b_base").pos[:2] = b
        self._progress = {"a": False, "b": False, "closed": False}

    def depth(self, data, button: str) -> float:
        return float(-data.joint(button).qpos[0])

    def update(self, model, data, closure):
        if closure.max() > self.max_closure and (
            self.depth(data, "button_a") > 0.002 or self.depth(data, "button_b") > 0.002
        ):
            self._progress["closed"] = True
        if self.depth(data, "button_a") > self.pressed_depth:
            self._progress["a"] = True
        if self.depth(data, "button_b") > self.pressed_depth and self._progress["a"]:
            self._progress["b"] = True

    def success(self, model, data):
        return bool(self._progress.get("a") and self._progress.get("b") and not self._progress.get("closed"))

    def aux(self, model, data):
        return np.array([float(self._progress.get("a", False)), float(self._progress.get("b", False))])


@dataclass
class Push(Task):
    """Push the tripod until its centre is over the sponge."""

    name: str = "push"
    instruction: str = INSTRUCTIONS["push"]
    max_steps: int = EPISODE_LIMITS["push"]
    objects: tuple[str, ...] = ("tripod", "sponge")

    def reset(self, model, data, rng):
        super().reset(model, data, rng)
        sponge_y = self.uniform(rng, 0.05, 0.25) * rng.choice([-1, 1])
        sponge = np.array([self.uniform(rng, 0.38, 0.55), sponge_y])
        tripod = np.array([self.uniform(rng, 0.38, 0.55), -np.sign(sponge_y) * self.uniform(rng, 0.0, 0.12)])
        model.body("sponge").pos[:2] = sponge
        yaw = self.uniform(rng, -np.pi, np.pi)
        _place_free(model, data, "tripod", tripod, 0.0385, (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)))

    def success(self, model, data):
        offset = data.body("tripod").xpos[:2] - data.body("sponge").xpos[:2]
        return bool(np.all(np.abs(offset) < 0.055))


@dataclass
class Pick(Task):
    """Put the apple on the plate (resting on it, released)."""

    name: str = "pick"
    instruction: str = INSTRUCTIONS["pick"]
    max_steps: int = EPISODE_LIMITS["pick"]
    objects: tuple[str, ...] = ("apple", "plate")

    def reset(self, model, data, rng):
        super().reset(model, data, rng)
        apple, plate = _separated_xy(self, rng, [0.35, -0.25], [0.55, 0.25], 0.2)
        model.body("plate").pos[:2] = plate
        _place_free(model, data, "apple", apple, 0.035)

    def success(self, model, data):
        apple = data.body("apple").xpos
        offset = np.linalg.norm(apple[:2] - data.body("plate").xpos[:2])
        dof = model.joint("apple").dofadr[0]
        return bool(offset < 0.07 and apple[2] < 0.06 and _at_rest(data, dof))


@dataclass
class Flip(Task):
    """Stand the cup (lying on its side) upright."""

    name: str = "flip"
    instruction: str = INSTRUCTIONS["flip"]
    max_steps: int = EPISODE_LIMITS["flip"]
    objects: tuple[str, ...] = ("cup",)

    def reset(self, model, data, rng):
        super().reset(model, data, rng)
        xy = self.uniform(rng, [0.36, -0.2], [0.48, 0.2])
        yaw = self.uniform(rng, -np.pi / 3, np.pi / 3)
        # lying on its side: cup axis horizontal, rotated about world z by yaw
        q_side = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
        q_yaw = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, q_yaw, q_side)
        _place_free(model, data, "cup", xy, 0.036, quat)

    def upright(self, data) -> float:
        return float(data.body("cup").xmat[8])

    def success(self, model, data):
        dof = model.joint("cup").dofadr[0]
        return bool(self.upright(data) > 0.95 and data.body("cup").xpos[2] < 0.07 and _at_rest(data, dof))


# ---------------------------------------------------------------------- the CPU suite: one primitive each
@dataclass
class PressInOrder(Press):
    """Press both buttons, ``order[0]`` first, with the fingers open; pressing ``order[1]`` (deeper than 2 mm) before
    ``order[0]`` fails the episode (stricter than ``press``, which a late second press still completes).

    Press's scene and layouts: ``press_red_first`` and ``press_blue_first`` differ only in their instruction.
    """

    order: tuple[str, str] = ("button_a", "button_b")

    @property
    def scene(self) -> Path:
        return SCENES / "press.xml"

    def update(self, model, data, closure):
        first, second = self.order
        progress = self._progress
        if closure.max() > self.max_closure and (self.depth(data, first) > 0.002 or self.depth(data, second) > 0.002):
            progress["closed"] = True
        if self.depth(data, second) > 0.002 and not progress.get("first"):
            progress["wrong"] = True
        if self.depth(data, first) > self.pressed_depth:
            progress["first"] = True
        if self.depth(data, second) > self.pressed_depth and progress.get("first"):
            progress["second"] = True

    def success(self, model, data):
        progress = self._progress
        return bool(
            progress.get("first")
            and progress.get("second")
            and not progress.get("wrong")
            and not progress.get("closed")
        )

    def aux(self, model, data):
        return np.array([float(self._progress.get("first", False)), float(self._progress.get("second", False))])


@dataclass
class PressRedFirst(PressInOrder):
    name: str = "press_red_first"
    instruction: str = INSTRUCTIONS["press_red_first"]
    max_steps: int = EPISODE_LIMITS["press_red_first"]
    order: tuple[str, str] = ("button_a", "button_b")


@dataclass
class PressBlueFirst(PressInOrder):
    name: str = "press_blue_first"
    instruction: str = INSTRUCTIONS["press_blue_first"]
    max_steps: int = EPISODE_LIMITS["press_blue_first"]
    order: tuple[str, str] = ("button_b", "button_a")


@dataclass
class Slide(Task):
    """Slide the block along the table, to the robot's left (+y) or right (−y), by at least ``distance``, staying
    upright and within ``max_drift`` of its line; ``slide_left`` and ``slide_right`` share one scene and its layouts.
    """

    objects: tuple[str, ...] = ("block",)
    direction: float = 1.0  # +1: left (+y), −1: right
    distance: float = 0.06
    max_drift: float = 0.03

    @property
    def scene(self) -> Path:
        return SCENES / "slide.xml"

    def reset(self, model, data, rng):
        super().reset(model, data, rng)
        # the same draws for both directions, with room for the slide on either side
        start = self.uniform(rng, [0.38, -0.12], [0.52, 0.12])
        _place_free(model, data, "block", start, 0.03)
        self._progress = {"start": start}

    def moved(self, data) -> np.ndarray:
        return data.body("block").xpos[:2] - self._progress["start"]

    def success(self, model, data):
        moved = self.moved(data)
        upright = data.body("block").xmat[8] > 0.95
        on_table = data.body("block").xpos[2] < 0.04
        return bool(
            self.direction * moved[1] >= self.distance and abs(moved[0]) <= self.max_drift and upright and on_table
        )


@dataclass
class SlideLeft(Slide):
    name: str = "slide_left"
    instruction: str = INSTRUCTIONS["slide_left"]
    max_steps: int = EPISODE_LIMITS["slide_left"]
    direction: float = 1.0


@dataclass
class SlideRight(Slide):
    name: str = "slide_right"
    instruction: str = INSTRUCTIONS["slide_right"]
    max_steps: int = EPISODE_LIMITS["slide_right"]
    direction: float = -1.0


# ---------------------------------------------------------------------- warm-up primitives in the skills' scenes
@dataclass
class Lift(Pick):
    """Warm-up: grasp the apple and hold it up (pick's scene; no carrying, no placing)."""

    name: str = "lift"
    instruction: str = INSTRUCTIONS["lift"]
    max_steps: int = EPISODE_LIMITS["lift"]
    lift_height: float = 0.12

    @property
    def scene(self) -> Path:
        return SCENES / "pick.xml"

    def success(self, model, data):
        return bool(data.body("apple").xpos[2] > self.lift_height)


@dataclass
class Tap(Press):
    """Warm-up: press the blue button alone, fingers open (press's scene; no sequence; the other button does
    nothing)."""

    name: str = "tap"
    instruction: str = INSTRUCTIONS["tap"]
    max_steps: int = EPISODE_LIMITS["tap"]
    button: str = "button_b"

    @property
    def scene(self) -> Path:
        return SCENES / "press.xml"

    def update(self, model, data, closure):
        if closure.max() > self.max_closure and self.depth(data, self.button) > 0.002:
            self._progress["closed"] = True
        if self.depth(data, self.button) > self.pressed_depth:
            self._progress[self.button[-1]] = True

    def success(self, model, data):
        return bool(self._progress.get(self.button[-1]) and not self._progress.get("closed"))


@dataclass
class TapRed(Tap):
    """Warm-up: ``tap`` on the red button. With ``tap`` it is the warm-up's pair in one scene told apart by one word
    of the instruction, so the warm base reads its instruction, as a pretrained VLA does."""

    name: str = "tap_red"
    instruction: str = INSTRUCTIONS["tap_red"]
    max_steps: int = EPISODE_LIMITS["tap_red"]
    button: str = "button_a"


TASKS: dict[str, type[Task]] = {
    t.name: t  # type: ignore[misc]
    for t in (
        *(Flip, Pick, Push, Press),
        *(PressRedFirst, PressBlueFirst, SlideLeft, SlideRight),
        *(Reach, Touch, Lift, Tap, TapRed),
    )
}
if set(TASKS) != set(EPISODE_LIMITS):  # the env ids are registered from spec.py, before this module is imported
    raise RuntimeError(f"spec.EPISODE_LIMITS lists {sorted(EPISODE_LIMITS)} but the tasks are {sorted(TASKS)}")


def make_task(name: str, spread: float = 1.0) -> Task:
    return TASKS[check_task(name)](spread=check_spread(spread))
