"""The bundled MuJoCo envs: models, Gymnasium API, determinism, experts, success detectors, LeRobot env type."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lerobot_orthoskill_envs
from lerobot_orthoskill_envs.experts import EXPERTS, make_expert, run_expert
from lerobot_orthoskill_envs.robot import (
    ACTION_HIGH,
    ACTION_LOW,
    DOWN,
    HOME_GUESS,
    HOME_KEY,
    HOME_POSITION,
    ArmHand,
    rotation_from_6d,
    rotation_to_6d,
)
from lerobot_orthoskill_envs.tasks import TASKS

ALL_TASKS = sorted(TASKS)
#: Tasks whose scripted expert meets the ≥ 90 % bar (docs/envs.md, the task table); the others are still being tuned.
EXPERT_TASKS = (
    *("flip", "pick", "press", "push", "reach", "touch", "lift", "tap"),
    *("press_red_first", "press_blue_first", "slide_left", "slide_right", "tap_red"),
)


def make(task, **kwargs):
    return gym.make(lerobot_orthoskill_envs.gym_id(task), image_size=32, **kwargs)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_every_scene_compiles_with_the_arm_and_hand(task):
    model = mujoco.MjModel.from_xml_path(str(TASKS[task]().scene))
    assert model.nu == 13 and model.neq == 5  # 7 arm + 6 hand actuators; 5 coupled finger joints
    for camera in ("wrist", "third_person"):
        assert model.camera(camera).id >= 0


def test_arm_kinematics_follow_the_published_dh_table():
    """At q = 0 the flange (link7 origin) sits at x = a4 + a5 + a6, z = d1 + d3 − d5 − d7 (UFACTORY table)."""
    model = mujoco.MjModel.from_xml_path(str(TASKS["reach"]().scene))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(
        data.body("link7").xpos, [0.0525 + 0.0775 + 0.076, 0.0, 0.267 + 0.293 - 0.3425 - 0.097], atol=1e-6
    )
    masses = [model.body(f"link{i}").mass[0] for i in range(1, 8)]
    np.testing.assert_allclose(masses, [2.382, 1.869, 1.6383, 1.7269, 1.0, 1.3045, 0.17], rtol=1e-6)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_the_home_keyframe_is_the_ik_solution_it_was_written_from(task):
    """ArmHand reads the home posture from the ``home`` keyframe instead of solving for it at every construction: the
    keyframe must still be what that solve gives (regenerate it from the printed values if the robot changes)."""
    model = mujoco.MjModel.from_xml_path(str(TASKS[task]().scene))
    robot = ArmHand(model)
    solved = robot.solve_ik(HOME_GUESS, HOME_POSITION, DOWN, iterations=200, rest=HOME_GUESS)
    np.testing.assert_allclose(
        robot.home, solved, rtol=0, atol=1e-9, err_msg=f"home arm qpos: {' '.join(map(repr, solved.tolist()))}"
    )
    key = model.key(HOME_KEY)
    assert np.array_equal(key.ctrl[robot.arm_actuators], robot.home)  # the servos hold the posture
    assert not key.qpos[robot.hand_qpos].any() and not key.ctrl[robot.hand_actuators].any()  # hand open
    position, rotation = robot.forward(robot.home)
    np.testing.assert_allclose(position, HOME_POSITION, atol=1e-3)  # within a millimetre
    np.testing.assert_allclose(rotation, DOWN, atol=1e-3)


def test_check_env_and_render():
    env = make("press").unwrapped
    check_env(env, skip_render_check=True)
    env.reset(seed=0)
    assert env.render().shape == (256, 256, 3)
    env.close()


def test_same_seed_same_observations_and_the_declared_layout():
    def rollout(seed):
        env = make("push", obs_type="pixels_agent_pos_env_state")
        obs, _ = env.reset(seed=seed)
        frames = [obs]
        rng = np.random.default_rng(0)
        for _ in range(3):
            frames.append(env.step(rng.uniform(ACTION_LOW, ACTION_HIGH).astype(np.float32))[0])
        env.close()
        return frames

    a, b, c = rollout(3), rollout(3), rollout(4)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x["agent_pos"], y["agent_pos"]) and np.array_equal(
            x["environment_state"], y["environment_state"]
        )
        assert all(np.array_equal(x["pixels"][k], y["pixels"][k]) for k in ("wrist", "third_person"))
    assert not np.array_equal(a[0]["environment_state"], c[0]["environment_state"])  # the seed moves the objects
    assert a[0]["pixels"]["wrist"].shape == (32, 32, 3) and a[0]["agent_pos"].shape == (22,)
    assert a[0]["environment_state"].shape == (16,)


def test_non_finite_actions_are_refused_and_out_of_range_ones_clipped():
    env = make("reach")
    env.reset(seed=0)
    action = env.unwrapped.robot.pose_action([0.4, 0.0, 0.2], rotation_from_6d([1, 0, 0, 0, -1, 0]), 0.0)
    bad = action.copy()
    bad[4] = np.nan
    with pytest.raises(ValueError, match=r"non-finite entries at \[4\]"):
        env.step(bad)
    far = action.copy()
    far[:3] = [5.0, -5.0, 5.0]
    assert np.array_equal(ArmHand.check_action(far)[:3], [ACTION_HIGH[0], ACTION_LOW[1], ACTION_HIGH[2]])
    env.step(far)  # clipped, not an error
    env.close()


def test_rotation_6d_round_trips_in_lerobots_convention():
    from lerobot.policies.xvla.utils import mat_to_rotate6d

    rng = np.random.default_rng(0)
    for _ in range(5):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        np.testing.assert_allclose(rotation_to_6d(q), mat_to_rotate6d(q), atol=1e-6)
        np.testing.assert_allclose(rotation_from_6d(rotation_to_6d(q)), q, atol=1e-5)


@pytest.mark.parametrize("task", ALL_TASKS)
def test_success_is_false_at_reset(task):
    env = make(task).unwrapped
    for seed in range(4):
        env.reset(seed=seed)
        assert not env.success(), f"{task} seed {seed}"
    env.close()


@pytest.mark.parametrize("task", EXPERT_TASKS)
def test_the_expert_succeeds_and_the_detector_fires_at_its_end(task):
    env = make(task)
    for seed in (0, 1, 2):
        success, steps = run_expert(env, seed)
        assert success and steps < env.unwrapped.task.max_steps, f"{task} seed {seed}"
        assert env.unwrapped.success()
    env.close()


def test_run_expert_uses_the_expert_it_is_given():
    # an expert that has not planned yet has len 0, so `expert or default` would silently swap it
    env = make("reach")
    calls = []

    class Counting(EXPERTS["reach"]):
        def act(self, step):
            calls.append(step)
            return super().act(step)

    run_expert(env, 0, Counting(env))
    assert calls and calls[0] == 0
    env.close()


def test_every_task_has_an_expert_and_flip_stands_the_cup_up():
    assert set(EXPERTS) == set(ALL_TASKS) and set(EXPERT_TASKS) <= set(EXPERTS)
    env = make("flip")
    success, _steps = run_expert(env, 0)
    assert success and env.unwrapped.task.upright(env.unwrapped.data) > 0.95
    assert isinstance(make_expert(env), EXPERTS["flip"])
    env.close()


def test_missing_gl_backend_is_a_clear_error(monkeypatch):
    from lerobot_orthoskill_envs import env as env_module

    def broken(*args, **kwargs):
        raise RuntimeError("no display")

    monkeypatch.setattr(env_module.mujoco, "GLContext", broken)
    with pytest.raises(RuntimeError, match="set MUJOCO_GL=egl"):
        env_module.XArmHandEnv("reach")


def test_lerobot_env_type_features_and_vector_env():
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    from lerobot_orthoskill_envs.configs import OrthoSkillEnv

    config = OrthoSkillEnv(task="touch", image_size=32, obs_type="pixels_agent_pos_env_state")
    features = env_to_policy_features(config)
    assert features["observation.images.wrist"].shape == (3, 32, 32)
    assert features["observation.state"].shape == (22,) and features["observation.environment_state"].shape == (16,)
    assert features["action"].shape == (15,)
    envs = config.create_envs(n_envs=2)
    vec = envs["orthoskill"][0]
    obs, _ = vec.reset(seed=[0, 1])
    batch = preprocess_observation(obs)
    assert set(features) - {"action"} == set(batch)
    assert batch["observation.images.third_person"].shape == (2, 3, 32, 32)
    assert vec.call("task_description")[0] == "touch the orange block with the fingers"
    vec.close()
    with pytest.raises(ValueError, match="not a bundled task"):
        OrthoSkillEnv(task="juggle")


def test_lerobot_eval_runs_an_orthoskill_checkpoint_in_the_bundled_env(tmp_path):
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
    from lerobot_policy_orthoskill.processor_orthoskill import make_orthoskill_pre_post_processors
    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, write_xvla_base

    size = 32
    inputs = {
        f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, size, size)) for c in ("wrist", "third_person")
    }
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (22,))
    base = write_xvla_base(build_tiny_xvla(tmp_path, input_features=inputs), tmp_path / "base")
    policy = OrthoSkillPolicy(OrthoSkillConfig(base_path=str(base), lora_rank=4, device="cpu"))
    policy.save_pretrained(tmp_path / "ckpt")
    for processor in make_orthoskill_pre_post_processors(policy.config):
        processor.save_pretrained(tmp_path / "ckpt")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1", "MUJOCO_GL": "egl"}
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "lerobot.scripts.lerobot_eval",
            f"--policy.path={tmp_path / 'ckpt'}",
            "--env.type=orthoskill",
            "--env.task=press",
            f"--env.image_size={size}",
            "--env.episode_length=5",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--policy.device=cpu",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    assert "pc_success" in result.stderr + result.stdout


def test_joint_space_mode_drives_the_servos_directly():
    env = make("reach", control_mode="joint")
    env.reset(seed=0)
    robot = env.unwrapped.robot
    assert env.action_space.shape == (13,)
    target = robot.home + np.array([0.3, -0.2, 0.1, 0.2, 0.0, -0.2, 0.4])
    for _ in range(10):
        obs, *_ = env.step(np.concatenate([target, np.zeros(6)]).astype(np.float32))
    np.testing.assert_allclose(obs["agent_pos"][:7], target, atol=0.02)
    with pytest.raises(ValueError, match=r"shape \(13,\) = \[arm joints\(7\), hand\(6\)\]"):
        env.step(np.zeros(15, np.float32))
    env.close()
    from lerobot_orthoskill_envs.configs import OrthoSkillEnv

    assert OrthoSkillEnv(task="reach", control_mode="joint").features["action"].shape == (13,)


def test_objects_obs_type_puts_the_object_poses_in_the_state():
    from lerobot.envs.utils import env_to_policy_features

    from lerobot_orthoskill_envs.configs import OrthoSkillEnv

    plain = make("pick", obs_type="pixels_agent_pos_env_state")
    joined = make("pick", obs_type="pixels_agent_pos_objects")
    a, _ = plain.reset(seed=5)
    b, _ = joined.reset(seed=5)
    assert b["agent_pos"].shape == (38,) and joined.observation_space["agent_pos"].shape == (38,)
    assert np.array_equal(b["agent_pos"], np.concatenate([a["agent_pos"], a["environment_state"]]))
    assert "environment_state" not in b
    assert env_to_policy_features(OrthoSkillEnv(task="pick", obs_type="pixels_agent_pos_objects"))[
        "observation.state"
    ].shape == (38,)
    plain.close()
    joined.close()


def test_the_warm_up_primitives_are_not_the_skills():
    """tap counts the blue button alone (the red one does nothing); lift needs no plate (press and pick need more)."""
    from lerobot_orthoskill_envs.experts import PressExpert

    env = make("tap")

    class RedOnly(PressExpert):
        buttons = ("button_a",)

    success, _ = run_expert(env, 0, RedOnly(env))
    assert not success
    env.close()
    env = make("lift")
    success, _steps = run_expert(env, 0)
    apple, plate = env.unwrapped.data.body("apple").xpos, env.unwrapped.data.body("plate").xpos
    assert success and apple[2] > 0.12 and np.linalg.norm(apple[:2] - plate[:2]) > 0.07  # lifted, not placed
    env.close()


@pytest.mark.parametrize(("task", "partner"), [("press_red_first", "press_blue_first"), ("slide_left", "slide_right")])
def test_the_cpu_suite_pairs_share_a_scene_and_layouts_and_one_partners_expert_fails_the_other(task, partner):
    """The two skills of a pair differ only in the instruction: same scene, same object layout at every seed; the
    partner's expert (the other button first, the other way) fails the task, and so does doing nothing."""
    env, other = make(task, spread=0.5), make(partner, spread=0.5)
    assert env.unwrapped.task.scene == other.unwrapped.task.scene
    assert env.unwrapped.task_description != other.unwrapped.task_description
    for seed in (0, 1, 2):
        first, _ = env.reset(seed=seed)
        second, _ = other.reset(seed=seed)
        np.testing.assert_array_equal(first["agent_pos"], second["agent_pos"])
        np.testing.assert_array_equal(first["pixels"]["third_person"], second["pixels"]["third_person"])
        partner_expert = EXPERTS[partner](other)  # planned from the partner's task, executed in this env
        other.reset(seed=seed)
        partner_expert.reset()
        env.reset(seed=seed)
        for step in range(env.unwrapped.task.max_steps):
            _, _, terminated, _, info = env.step(partner_expert.act(step))
            assert not info["is_success"], f"{partner}'s expert solved {task} at seed {seed}"
            if terminated:
                break
        env.reset(seed=seed)
        hold = env.unwrapped.robot.pose_action(*env.unwrapped.robot.tcp_pose(env.unwrapped.data), np.zeros(6))
        for _ in range(env.unwrapped.task.max_steps):
            assert not env.step(hold)[4]["is_success"]
    env.close(), other.close()


def test_the_cpu_suite_detectors():
    """press_red_first: red down, then blue, the hand open; blue first is a failure from then on. slide: ≥ 6 cm the
    right way, upright, on its line."""
    from lerobot_orthoskill_envs.tasks import make_task

    env = make("press_red_first").unwrapped
    task, model, data = env.task, env.model, env.data
    red, blue = (model.joint(b).qposadr[0] for b in ("button_a", "button_b"))

    def press(*depths, closure=0.0):
        for a, b in depths:
            data.qpos[red], data.qpos[blue] = -a, -b
            task.update(model, data, np.full(6, closure))
        return task.success(model, data)

    env.reset(seed=0)
    assert not press((0.008, 0.0)) and press((0.0, 0.0), (0.0, 0.008))  # red, then blue
    env.reset(seed=0)
    assert not press((0.0, 0.003), (0.008, 0.0), (0.0, 0.008))  # blue touched first: failed for good
    env.reset(seed=0)
    assert not press((0.008, 0.0), (0.0, 0.008), closure=0.5)  # pressed with a closed hand
    env.close()

    env = make("slide_left").unwrapped
    env.reset(seed=0)
    task, model, data = env.task, env.model, env.data
    adr = model.joint("block").qposadr[0]
    start = data.qpos[adr : adr + 2].copy()
    for shift, expected in (((0, 0.059), False), ((0, 0.061), True), ((0.04, 0.07), False), ((0, -0.07), False)):
        data.qpos[adr : adr + 2] = start + np.asarray(shift)
        mujoco.mj_forward(model, data)
        assert task.success(model, data) is expected, shift
    data.qpos[adr : adr + 2] = start + np.array([0, 0.07])
    data.qpos[adr + 3 : adr + 7] = [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0]  # tipped over
    mujoco.mj_forward(model, data)
    assert not task.success(model, data)
    assert make_task("slide_right").direction == -1.0
    env.close()


def test_spread_narrows_the_initial_layouts_about_their_centres():
    from lerobot_orthoskill_envs.tasks import make_task

    task = make_task("press", spread=0.5)
    draws = np.stack([task.uniform(np.random.default_rng(s), [0.3, -0.2], [0.5, 0.2]) for s in range(200)])
    full = np.stack([np.random.default_rng(s).uniform([0.3, -0.2], [0.5, 0.2]) for s in range(200)])
    np.testing.assert_allclose(draws, [0.4, 0.0] + 0.5 * (full - [0.4, 0.0]))  # same draws, half the range
    wide, narrow = make("pick").unwrapped, make("pick", spread=0.5).unwrapped
    for env in (wide, narrow):
        env.reset(seed=3)
    offset = np.abs(narrow.data.body("apple").xpos[:2] - [0.45, 0.0])  # pick: x 0.35-0.55, y ±0.25 at full spread
    assert offset[0] <= 0.05 + 1e-3 and offset[1] <= 0.125 + 1e-3
    wide.close(), narrow.close()
    with pytest.raises(ValueError, match="spread must be in"):
        make_task("press", spread=1.5)
    # pick's apple and plate must be 20 cm apart: a quarter of its ranges cannot hold that (it used to loop forever)
    tight = make("pick", spread=0.25)
    with pytest.raises(ValueError, match=r"too narrow for 'pick'.*spread >= 0\.\d\d"):
        tight.reset(seed=0)
    tight.close()


def test_expert_rollout_is_the_one_loop_behind_run_expert():
    """Each step carries the observation the expert acted from and its action; run_expert counts the same steps."""
    from lerobot_orthoskill_envs.experts import expert_rollout

    env = make("reach", obs_type="pixels_agent_pos_env_state")
    first, _ = env.reset(seed=2)
    expert = make_expert(env)
    expert.reset()
    planned = [expert.act(step) for step in range(len(expert))]
    steps = list(expert_rollout(env, 2))
    assert np.array_equal(steps[0].observation["agent_pos"], first["agent_pos"])
    assert all(np.array_equal(s.action, a) for s, a in zip(steps, planned, strict=False))
    assert steps[-1].terminated and steps[-1].info["is_success"] and steps[-1].reward == 1.0
    assert not any(s.terminated or s.truncated for s in steps[:-1])
    observation, action, *_ = steps[1]  # a tuple too
    assert np.array_equal(action, planned[1]) and observation is steps[1].observation
    assert run_expert(env, 2) == (True, len(steps))
    noisy = list(expert_rollout(env, 2, action_noise=0.01))
    assert np.array_equal(noisy[0].action, steps[0].action)  # labels stay clean; the executed pose moves
    assert not np.array_equal(noisy[1].observation["agent_pos"], steps[1].observation["agent_pos"])
    env.close()


def test_options_are_checked_once_with_the_allowed_values():
    from lerobot_orthoskill_envs.configs import OrthoSkillEnv
    from lerobot_orthoskill_envs.env import XArmHandEnv
    from lerobot_orthoskill_envs.spec import ControlMode, ObsType, action_dim, state_dim
    from lerobot_orthoskill_envs.tasks import make_task

    listing = "'pixels_agent_pos', 'pixels_agent_pos_env_state' or 'pixels_agent_pos_objects', got 'pixels'"
    with pytest.raises(ValueError, match=rf"^obs_type must be one of {listing}$"):
        XArmHandEnv("reach", obs_type="pixels")
    with pytest.raises(ValueError, match=r"^control_mode must be one of 'ee' or 'joint', got 'cartesian'$"):
        XArmHandEnv("reach", control_mode="cartesian")
    with pytest.raises(ValueError, match=rf"^--env\.obs_type must be one of {listing}$"):
        OrthoSkillEnv(task="reach", obs_type="pixels")
    with pytest.raises(ValueError, match=r"^--env\.control_mode must be one of 'ee' or 'joint'"):
        OrthoSkillEnv(task="reach", control_mode="cartesian")
    with pytest.raises(ValueError, match=r"^--env\.spread must be in"):
        OrthoSkillEnv(task="reach", spread=2.0)
    with pytest.raises(ValueError, match=r"^task='juggle' is not a bundled task"):
        make_task("juggle")
    with pytest.raises(ValueError, match="obs_type must be one of"):
        state_dim("pixels")
    with pytest.raises(ValueError, match="control_mode must be one of"):
        action_dim("cartesian")
    config = OrthoSkillEnv(task="reach", obs_type="pixels_agent_pos_objects", control_mode="joint")
    assert config.obs_type is ObsType.PIXELS_AGENT_POS_OBJECTS and config.control_mode is ControlMode.JOINT
    assert config.gym_kwargs["obs_type"] == "pixels_agent_pos_objects"  # a StrEnum is its own string
