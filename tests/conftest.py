"""Shared fixtures: tiny LeRobot bases built offline, and batches made by their real processors."""

from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

IMAGE_KEY = "observation.images.wrist"


@pytest.fixture(scope="session")
def tokenizer_dir(tmp_path_factory):
    from orthoskill_bench.fixtures.tiny_bases import write_word_tokenizer

    return write_word_tokenizer(tmp_path_factory.mktemp("tokenizer"))


@pytest.fixture
def tiny_xvla(tokenizer_dir):
    """A fresh random-init tiny XVLAPolicy (seeded, eval mode)."""
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    from orthoskill_bench.fixtures.tiny_bases import tiny_xvla_config

    torch.manual_seed(0)
    return XVLAPolicy(tiny_xvla_config(tokenizer_dir)).eval()
