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
