"""Batches for the tiny X-VLA made by its real LeRobot preprocessor."""

import torch

IMAGE_KEY = "observation.images.wrist"


def xvla_batch(policy, batch_size=4, seed=0, tasks=None):
    """A training batch made by X-VLA's own LeRobot preprocessor from raw samples."""
    from lerobot.policies.xvla.processor_xvla import make_xvla_pre_post_processors

    cfg = policy.config
    g = torch.Generator().manual_seed(seed)
    pre, _ = make_xvla_pre_post_processors(cfg)
    raw = {
        IMAGE_KEY: torch.rand(batch_size, 3, 32, 32, generator=g),
        "observation.state": torch.randn(batch_size, 8, generator=g),
        "action": torch.randn(batch_size, cfg.chunk_size, cfg.output_features["action"].shape[0], generator=g),
        "task": tasks or ["pick up the apple and place it on the plate"] * batch_size,
    }
    return pre(raw)


#: What the checkpoint tests build a policy with: small and fast.
FAST = {"lora_rank": 4, "n_basis": 4, "grad_max_batches": 2, "device": "cpu"}


def start_flip(root, **config):
    """A tiny X-VLA base (``root / "base"``), a synthetic dataset of skill "flip" (``root / "data" / "flip"``) and an
    orthoskill policy that has begun that skill on it (``config``: further OrthoSkillConfig fields): ``(base folder,
    dataset metadata, policy)``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla, write_skill_dataset, write_xvla_base

    base = write_xvla_base(build_tiny_xvla(root), root / "base")
    write_skill_dataset(root / "data" / "flip", "flip", episodes=2, frames=12)
    meta = LeRobotDatasetMetadata("orthoskill/flip", root=root / "data" / "flip")
    policy = OrthoSkillPolicy(OrthoSkillConfig(base_path=str(base), skill="flip", **(FAST | config)), dataset_meta=meta)
    return base, meta, policy


def save_mid_skill(root, folder):
    """A tiny X-VLA orthoskill policy mid-skill "flip" (its state holds consolidated bases), saved to
    ``root / folder``; the base and the dataset are written under ``root``."""
    _, _, policy = start_flip(root)
    policy.save_pretrained(root / folder)
    return policy
