"""Two CPU processes (gloo), as ``accelerate launch`` runs lerobot-train: gradient passes are summed
across ranks before any SVD, the SVD runs once, and every rank ends with the same adapters."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from safetensors.torch import load_file
from train_cli import COMMON, ORTHOSKILL

from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
from lerobot_policy_orthoskill.stage import GradientPassData
from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, write_skill_dataset, write_xvla_base

HERE = Path(__file__).parent


def torchrun(*args, cwd):
    env = {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "TQDM_DISABLE": "1",
        "ACCELERATE_USE_CPU": "1",
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]),
    }
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone", *args]
    result = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, timeout=600)
    assert result.returncode == 0, result.stderr[-6000:]
    return result


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    base = write_xvla_base(build_tiny_xvla(root), root / "base")
    write_skill_dataset(root / "flip", "flip", episodes=3, frames=16)
    return {"root": root, "base": base, "data": root / "flip"}


def test_two_ranks_sum_gradients_and_share_one_svd(world):
    out = world["root"] / "worker"
    out.mkdir()
    torchrun(str(HERE / "distributed_worker.py"), str(world["base"]), str(world["data"]), str(out), cwd=world["root"])
    rank0, rank1 = load_file(out / "rank0.safetensors"), load_file(out / "rank1.safetensors")
    assert rank0.keys() == rank1.keys() and any(k.startswith("A/") for k in rank0)
    for key in rank0:  # all-reduced gradients and broadcast A: identical on both ranks
        assert torch.equal(rank0[key], rank1[key]), key

    # The same pass in one process over all the batches gives the same mean gradient and subspace.
    config = OrthoSkillConfig(base_path=str(world["base"]), lora_rank=4, n_basis=4, grad_max_batches=6, device="cpu")
    single = OrthoSkillPolicy(config)
    meta = LeRobotDatasetMetadata("orthoskill/flip", root=world["data"])
    reference = single._gradient_pass("pre", GradientPassData(single.config, meta), shard=False)
    for name, grad in reference.items():
        torch.testing.assert_close(rank0[f"grad/{name}"], grad, rtol=1e-4, atol=1e-7)
    inits = single.adapter.lora_inits(reference)
    for name, a in inits.items():
        a_dist = rank0[f"A/base.{name}"]
        torch.testing.assert_close(a_dist @ a_dist.T, a @ a.T, rtol=0, atol=1e-3)  # same span (SVD signs may differ)
    assert (out / "checkpoint" / "orthoskill_state.json").is_file()


def test_lerobot_train_under_two_processes(world):
    out = world["root"] / "train"
    result = torchrun(
        "-m",
        "lerobot.scripts.lerobot_train",
        "--policy.type=orthoskill",
        f"--policy.base_path={world['base']}",
        "--policy.skill=flip",
        *COMMON,
        *ORTHOSKILL,
        "--dataset.repo_id=orthoskill/flip",
        f"--dataset.root={world['data']}",
        f"--output_dir={out}",
        "--steps=4",
        "--save_freq=4",
        cwd=world["root"],
    )
    assert "Effective batch size: 4 x 2 = 8" in result.stderr
    assert (out / "checkpoints" / "last" / "pretrained_model" / "orthoskill_state.json").is_file()
    loaded = OrthoSkillPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model")
    assert [r.name for r in loaded.adapter.skills] == ["flip"]
