"""orthoskill-record: expert demos as LeRobotDataset v3 that load and train with lerobot-train unmodified."""

from __future__ import annotations

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from train_cli import ORTHOSKILL, run_train

from lerobot_orthoskill_envs.record import main, record_dataset

SIZE = 32


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("recorded")
    assert (
        main(["--root", str(root), "--tasks", "press", "--warmup", "--episodes", "2", "--image-size", str(SIZE)]) == 0
    )
    return root


def test_recorded_datasets_round_trip_with_the_declared_features(recorded):
    press = LeRobotDataset("orthoskill/press", root=recorded / "press")
    assert press.meta.total_episodes == 2 and press.meta.fps == 10
    assert set(press.meta.tasks.index) == {"press two buttons in sequence red then blue"}
    frame = press[0]
    assert (
        frame["observation.images.wrist"].shape == (3, SIZE, SIZE)
        and frame["observation.images.wrist"].dtype == torch.float32
    )
    assert frame["observation.images.third_person"].shape == (3, SIZE, SIZE)
    assert frame["observation.state"].shape == (22,) and frame["observation.environment_state"].shape == (16,)
    assert frame["action"].shape == (15,) and torch.isfinite(frame["action"]).all()
    warmup = LeRobotDataset("orthoskill/warmup", root=recorded / "warmup")
    assert warmup.meta.total_episodes == 10 and len(warmup.meta.tasks) == 5  # reach, touch, lift, tap, tap_red


def test_objects_datasets_carry_the_object_poses_in_the_state(tmp_path):
    dataset = record_dataset(
        tmp_path / "reach", "orthoskill/reach", ["reach"], 1, SIZE, obs_type="pixels_agent_pos_objects", progress=False
    )
    frame = dataset[3]
    assert frame["observation.state"].shape == (38,)
    assert torch.equal(frame["observation.state"][-16:], frame["observation.environment_state"])


def test_noise_injected_demos_label_the_clean_expert_action(tmp_path):
    """DART: the executed tcp position is perturbed, the label is the expert's own action, and an episode's noise
    depends on its seed alone (the same seed records the same episode)."""
    import numpy as np

    def frames(folder, noise):
        dataset = record_dataset(
            tmp_path / folder, f"orthoskill/{folder}", ["reach"], 1, 16, progress=False, action_noise=noise
        )
        return torch.stack([dataset[i]["observation.state"] for i in range(len(dataset))]), torch.stack(
            [dataset[i]["action"] for i in range(len(dataset))]
        )

    clean_states, clean_actions = frames("clean", 0.0)
    noisy_states, noisy_actions = frames("noisy", 0.01)
    again_states, _ = frames("again", 0.01)
    # reach's expert plans once from the scene at reset, so its labels are the same plan whatever was executed
    torch.testing.assert_close(noisy_actions, clean_actions[: len(noisy_actions)])
    assert torch.equal(noisy_states[0], clean_states[0])  # the first frame comes before any noise
    tcp = slice(13, 16)
    offset = (noisy_states[1:, tcp] - clean_states[1 : len(noisy_states), tcp]).abs().max()
    assert 1e-3 < float(offset) < 0.05  # the visited states moved, by about the noise
    assert torch.equal(noisy_states, again_states)
    with pytest.raises(ValueError, match="--action-noise"):
        record_dataset(tmp_path / "loud", "orthoskill/loud", ["reach"], 1, 16, progress=False, action_noise=0.2)
    assert np.isfinite(noisy_actions.numpy()).all()


def test_bad_requests_write_nothing(recorded, tmp_path):
    with pytest.raises(FileExistsError, match="already exists"):
        record_dataset(recorded / "press", "orthoskill/press", ["press"], 1, SIZE, progress=False)
    with pytest.raises(ValueError, match="no scripted expert for \\['juggle'\\]"):
        record_dataset(tmp_path / "juggle", "orthoskill/juggle", ["juggle"], 1, SIZE, progress=False)
    assert not list(tmp_path.iterdir())


def test_lerobot_train_learns_a_skill_from_a_recorded_dataset(recorded, tmp_path):
    from lerobot.configs import FeatureType, PolicyFeature

    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, write_xvla_base

    inputs = {
        f"observation.images.{c}": PolicyFeature(FeatureType.VISUAL, (3, SIZE, SIZE)) for c in ("wrist", "third_person")
    }
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (22,))
    base = write_xvla_base(build_tiny_xvla(tmp_path, input_features=inputs), tmp_path / "base")
    run_train(
        "--policy.type=orthoskill",
        f"--policy.base_path={base}",
        "--policy.skill=press",
        *ORTHOSKILL,
        "--dataset.repo_id=orthoskill/press",
        f"--dataset.root={recorded / 'press'}",
        f"--output_dir={tmp_path / 'out'}",
        "--steps=2",
        "--save_freq=2",
    )
    assert (tmp_path / "out" / "checkpoints" / "last" / "pretrained_model" / "orthoskill_state.json").is_file()


def test_view_writes_a_rerun_recording_of_an_episode(recorded, tmp_path, capsys):
    from lerobot_orthoskill_envs.view import main as view

    assert view(["--root", str(recorded / "press"), "--episode", "1", "--out", str(tmp_path / "press.rrd")]) == 0
    episode_length = LeRobotDataset("orthoskill/press", root=recorded / "press").meta.episodes["length"][1]
    assert f"logged {episode_length} frames" in capsys.readouterr().out
    assert (tmp_path / "press.rrd").stat().st_size > 10_000
    assert view(["--task", "reach", "--image-size", "32", "--out", str(tmp_path / "reach.rrd")]) == 0


def test_record_takes_only_the_obs_types_with_an_environment_state(tmp_path):
    allowed = "'pixels_agent_pos_env_state' or 'pixels_agent_pos_objects'"
    with pytest.raises(ValueError, match=f"obs_type must be one of {allowed}, got 'pixels_agent_pos'$"):
        record_dataset(tmp_path / "r", "orthoskill/r", ["reach"], 1, SIZE, progress=False, obs_type="pixels_agent_pos")
    assert not list(tmp_path.iterdir())
