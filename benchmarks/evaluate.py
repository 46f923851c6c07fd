"""Evaluation of one stage checkpoint: success in the sim, routing, and action error on held-out demos.

Every method is evaluated the same way, through LeRobot's own pieces: ``make_policy`` (which also loads
PEFT adapters), the checkpoint's saved pre/post processors, the env's ``get_env_processors()`` and
``lerobot_eval.eval_policy`` over a vector env of the bundled MuJoCo task. (``lerobot-eval`` itself swaps in
LIBERO env processors for any ``XVLAConfig`` policy, which would feed the LIBERO layout to the X-VLA
baselines; calling ``env_cfg.get_env_processors()`` for all methods keeps the comparison fair.)
"""

from __future__ import annotations

import contextlib
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .data import IMAGE_DATASET_BACKEND
from .lerobot_train_compat import decode_only_queried_columns


def env_config(task: str, image_size: int, obs_type: str, spread: float = 1.0):
    from lerobot_orthoskill_envs.configs import OrthoSkillEnv

    return OrthoSkillEnv(task=task, image_size=image_size, obs_type=obs_type, spread=spread)


def load_policy(checkpoint: str | Path, env_cfg, device: str = "cpu", overrides: dict[str, Any] | None = None):
    """The checkpoint as ``lerobot-eval`` loads it: (policy, preprocessor, postprocessor). ``overrides`` sets
    inference-time fields of its config first, as ``--policy.<field>=…`` would (e.g. ``n_action_steps``)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # as lerobot-eval does: an orthoskill checkpoint needs the plugin's config class
    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    cfg.pretrained_path = Path(checkpoint)
    cfg.device = device
    for field, value in (overrides or {}).items():
        if not hasattr(cfg, field):
            raise ValueError(f"the {cfg.type} config has no field {field!r} to override")
        setattr(cfg, field, value)
    policy = make_policy(cfg, env_cfg=env_cfg)  # no dataset: an orthoskill checkpoint loads closed, for inference
    policy.eval()
    pre, post = make_pre_post_processors(
        policy_cfg=cfg, pretrained_path=str(checkpoint), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post


def _routing_adapter(policy):
    """The orthoskill adapter of a loaded policy, or None (baselines have no router)."""
    adapter = getattr(policy, "adapter", None)
    return adapter if adapter is not None and adapter.decoder.num_experts > 0 else None


def sim_success(
    checkpoint: str | Path,
    task: str,
    *,
    image_size: int,
    obs_type: str,
    rollouts: int,
    start_seed: int,
    batch: int = 5,
    oracle_expert: int | None = None,
    device: str = "cpu",
    overrides: dict[str, Any] | None = None,
    spread: float = 1.0,
) -> dict[str, Any]:
    """Success over ``rollouts`` episodes (seeds ``start_seed…``), and for orthoskill checkpoints the
    expert chosen at every decoder call (all denoising steps), or the forced ``oracle_expert``."""
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import close_envs
    from lerobot.scripts.lerobot_eval import eval_policy

    env_cfg = env_config(task, image_size, obs_type, spread)
    policy, pre, post = load_policy(checkpoint, env_cfg, device, overrides)
    envs = make_env(env_cfg, n_envs=max(1, min(batch, rollouts)))
    vec = next(iter(next(iter(envs.values())).values()))
    env_pre, env_post = env_cfg.get_env_processors()
    adapter = _routing_adapter(policy)
    experts: list[int] = []
    with contextlib.ExitStack() as stack:
        stack.enter_context(torch.no_grad())
        # the policy's sampling noise comes from torch's global RNG: seed it, so a cell's result depends on the
        # checkpoint and the seeds only, not on what this process evaluated before
        stack.enter_context(torch.random.fork_rng())
        torch.manual_seed(start_seed)
        log = None
        if adapter is not None:
            if oracle_expert is not None:
                stack.enter_context(adapter.decoder.oracle(oracle_expert))
            log = stack.enter_context(adapter.decoder.record_routing())
        info = eval_policy(vec, policy, env_pre, env_post, pre, post, n_episodes=rollouts, start_seed=start_seed)
        if log is not None:
            experts = [int(e) for decision in log for e in decision.experts.flatten().tolist()]
    close_envs(envs)
    successes = [bool(e["success"]) for e in info["per_episode"]]
    return {
        "success_rate": float(np.mean(successes)),
        "successes": successes,
        "seeds": [int(e["seed"]) for e in info["per_episode"]],
        "routed_experts": np.bincount(experts, minlength=adapter.decoder.num_experts).tolist() if adapter else None,
        "eval_s": info["aggregated"]["eval_s"],
    }


def heldout_batch(policy_config, dataset_root: str | Path, repo_id: str, frames: int) -> dict[str, Any]:
    """``frames`` evenly spaced frames of a dataset, collated (actions included), with the chunks the policy's
    config asks for."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from torch.utils.data import default_collate

    meta = LeRobotDatasetMetadata(repo_id, root=dataset_root)
    dataset = LeRobotDataset(
        repo_id,
        root=dataset_root,
        delta_timestamps=resolve_delta_timestamps(policy_config, meta),
        video_backend=IMAGE_DATASET_BACKEND,
    )
    index = np.linspace(0, len(dataset) - 1, min(frames, len(dataset))).round().astype(int)
    with decode_only_queried_columns():  # the same items, decoding only the cameras they use
        return default_collate([dataset[int(i)] for i in index])


def heldout_action_error(
    checkpoint: str | Path,
    dataset_root: str | Path,
    repo_id: str,
    *,
    image_size: int,
    obs_type: str,
    task: str,
    frames: int,
    seed: int = 0,
    device: str = "cpu",
    spread: float = 1.0,
) -> float:
    """The checkpoint's action error on ``frames`` evenly spaced held-out frames, as the fraction of the expert
    actions' variance it leaves unexplained (FVU: squared error summed over action dims, over the summed
    per-dim variance of the expert's chunks; 0 = exact, 1 = no better than always predicting their mean).
    Normalizing makes skills with large and small motions comparable in one matrix. Only valid (not padded)
    chunk steps count; sampling noise is seeded, so the number is a deterministic function of the checkpoint."""
    env_cfg = env_config(task, image_size, obs_type, spread)
    policy, pre, post = load_policy(checkpoint, env_cfg, device)
    batch = heldout_batch(policy.config, dataset_root, repo_id, frames)
    target, pad = batch["action"], batch.get("action_is_pad")
    observation = {k: v for k, v in batch.items() if not k.startswith("action")}
    with torch.no_grad(), torch.random.fork_rng():
        torch.manual_seed(seed)
        chunk = policy.predict_action_chunk(pre(observation))
        actions = post(chunk)
    actions = actions[..., : target.shape[-1]].to(target)
    steps = min(actions.shape[1], target.shape[1])
    error = (actions[:, :steps] - target[:, :steps]).square().sum(dim=-1)
    valid = torch.ones_like(error, dtype=torch.bool) if pad is None else ~pad[:, :steps].bool()
    expert = target[:, :steps][valid]  # (valid steps, action dims)
    variance = expert.var(dim=0, unbiased=False).sum().clamp_min(1e-12)
    return float(error[valid].mean() / variance)


def inference_latency(wrapped: Path, base: Path, env_cfg, reps: int = 20) -> dict[str, float]:
    """``predict_action_chunk`` of the orthoskill checkpoint vs its base on the same env observation, interleaved
    (:func:`orthoskill_bench.common.interleaved_timings`, as :mod:`orthoskill_bench.perf.inference_overhead`)."""
    import time

    from lerobot.envs.utils import preprocess_observation

    from .common import interleaved_timings, paired_ratio

    policies = {name: load_policy(path, env_cfg) for name, path in (("wrapped", wrapped), ("base", base))}
    env = env_cfg.create_envs(n_envs=1)
    vec = next(iter(next(iter(env.values())).values()))
    observation, _ = vec.reset(seed=0)
    raw = preprocess_observation(observation)
    raw["task"] = list(vec.call("task_description"))
    vec.close()
    inputs = {name: pre(dict(raw)) for name, (_, pre, _) in policies.items()}

    def call(name: str):
        def timed() -> float:
            start = time.perf_counter()
            policies[name][0].predict_action_chunk(inputs[name])
            return time.perf_counter() - start

        return timed

    with torch.no_grad():
        times = interleaved_timings({name: call(name) for name in policies}, reps=reps, warmup=2)
    return {
        "wrapped_ms": 1e3 * float(np.median(times["wrapped"])),
        "base_ms": 1e3 * float(np.median(times["base"])),
        "ratio": paired_ratio(times["wrapped"], times["base"]),
        "reps": reps,
    }
