"""Why the router reads frozen features: how far later skills move an old skill's decoder input, in closed loop.

    MUJOCO_GL=egl python -m orthoskill_bench.studies.routing_drift  # the workdir's newest orthoskill run, ~4 min

Reads a finished ``orthoskill-bench`` run (its OrthoSkill stage checkpoints, as the README's first command leaves
them under ``outputs/orthoskill-bench/runs/<key>/orthoskill/order0``) and measures, with nothing trained here:

* **drift**: each skill's training frames (all of them evenly spaced, and the episodes' first frames) through its
  own stage's checkpoint and through every later one; the mean change of the features over their mean spread
  around their own mean, for the decoder's input (what the paper's router and ``routing_features=decoder`` read)
  and for the routing probe's input (``routing_features=probe``, the default);
* **closed-loop routing**: episodes of every skill rolled out through the final checkpoint with the oracle expert
  (the trajectories a perfect router would see), the features recorded at every call, and the affine rule's
  accuracy on them with each skill's statistics taken from its *own* stage checkpoint on its own demos (what a
  replay-free router can know): on the decoder's input per decoder call, and on the probe's input per chunk.
  Split into the episodes' first chunk and the rest.

Results: ``benchmarks/results/routing_drift.json``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
from pathlib import Path
from typing import Any

import numpy as np
import torch

from orthoskill_bench.common import write_json

REPO = Path(__file__).resolve().parents[2]  # the repository (this file is benchmarks/studies/…)


def stage_checkpoints(run: Path) -> dict[str, Path]:
    """``{skill: checkpoint}`` in training order, from ``<run>/<i>_<skill>/run/checkpoints/last/pretrained_model``."""
    stages = sorted(
        (p for p in run.iterdir() if p.is_dir() and p.name.split("_", 1)[0].isdigit()),
        key=lambda p: int(p.name.split("_")[0]),
    )
    found = {p.name.split("_", 1)[1]: p / "run" / "checkpoints" / "last" / "pretrained_model" for p in stages}
    missing = [s for s, p in found.items() if not (p / "config.json").exists()]
    if not found or missing:
        raise FileNotFoundError(
            f"{run} holds no finished orthoskill stages (missing: {missing or 'all'}); run orthoskill-bench first"
        )
    return found


def newest_run(workdir: Path) -> Path:
    runs = sorted(workdir.glob("runs/*/orthoskill/order0"), key=lambda p: p.stat().st_mtime)
    if not runs:
        raise FileNotFoundError(f"no orthoskill run under {workdir}/runs: run the README's first command first")
    return runs[-1]


def dataset_root(checkpoint: Path) -> tuple[str, Path]:
    """The stage's training dataset, from the lerobot-train config saved beside the checkpoint."""
    train = json.loads((checkpoint / "train_config.json").read_text())
    return train["dataset"]["repo_id"], Path(train["dataset"]["root"])


class Recorder:
    """The decoder's and the probe's inputs of one loaded policy, as forward hooks collect them."""

    def __init__(self, policy) -> None:
        from lerobot_orthoskill.surgery import get_submodule

        adapter = policy.adapter
        self.decoder: list[torch.Tensor] = []
        self.probe: list[torch.Tensor] = []
        probe_name = adapter.routing_probe or adapter.layers[0].name
        self._handles = [
            adapter.decoder.register_forward_hook(lambda m, a, o: self.decoder.append(a[0].detach().float().clone())),
            get_submodule(adapter.model, probe_name).register_forward_pre_hook(
                lambda m, a: self.probe.append(a[0].detach().float().clone())
            ),
        ]

    def close(self) -> None:
        for handle in self._handles:
            handle.remove()


def frames(policy, pre, repo_id: str, root: Path, count: int, first_only: bool) -> dict[str, Any]:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from torch.utils.data import default_collate

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    dataset = LeRobotDataset(
        repo_id, root=root, delta_timestamps=resolve_delta_timestamps(policy.config, meta), video_backend="pyav"
    )
    if first_only:
        index = np.nonzero(np.asarray(dataset.hf_dataset["frame_index"]) == 0)[0][:count]
    else:
        index = np.linspace(0, len(dataset) - 1, min(count, len(dataset))).round().astype(int)
    return pre(default_collate([dataset[int(i)] for i in index]))


def training_features(policy, batch, expert: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(decoder inputs, probe inputs) of the training loss's forward on ``batch`` (noise and time seeded)."""
    recorder = Recorder(policy)
    try:
        with torch.no_grad(), torch.random.fork_rng(), policy.adapter.decoder.oracle(expert):
            torch.manual_seed(0)
            policy.base.forward(batch)
    finally:
        recorder.close()
    return recorder.decoder[0], recorder.probe[0]


def relative_drift(reference: torch.Tensor, other: torch.Tensor) -> float:
    spread = (reference - reference.reshape(-1, reference.shape[-1]).mean(0)).norm(dim=-1).mean()
    return float((other - reference).norm(dim=-1).mean() / spread)


def rollout_features(checkpoint: Path, task: str, expert: int, cfg, episodes: int) -> dict[str, Any]:
    """Decoder and probe inputs of oracle rollouts through ``checkpoint``, with each episode batch's boundaries."""
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import close_envs
    from lerobot.scripts.lerobot_eval import eval_policy

    from orthoskill_bench.evaluate import env_config, load_policy

    env_cfg = env_config(task, cfg.image_size, cfg.obs_type, cfg.spread)
    policy, pre, post = load_policy(checkpoint, env_cfg)
    envs = make_env(env_cfg, n_envs=5)
    vec = next(iter(next(iter(envs.values())).values()))
    env_pre, env_post = env_cfg.get_env_processors()
    recorder = Recorder(policy)
    starts: list[tuple[int, int]] = []
    reset = policy.reset
    policy.reset = lambda: (starts.append((len(recorder.decoder), len(recorder.probe))), reset())[1]
    try:
        with torch.no_grad(), torch.random.fork_rng(), policy.adapter.decoder.oracle(expert):
            torch.manual_seed(cfg.eval_seed)
            info = eval_policy(vec, policy, env_pre, env_post, pre, post, n_episodes=episodes, start_seed=cfg.eval_seed)
    finally:
        recorder.close()
        close_envs(envs)
    return {
        "decoder": recorder.decoder,
        "probe": recorder.probe,
        "starts": starts,
        "success": float(np.mean([e["success"] for e in info["per_episode"]])),
    }


def routed(
    calls: list[torch.Tensor], starts: list[int], first_calls: int, expert: int, means, bases
) -> dict[str, float]:
    """Affine-rule accuracy over ``calls``, split into each episode batch's first chunk (``first_calls``) and the
    rest."""
    from lerobot_orthoskill.routing import affine_scores

    bounds = [*starts, len(calls)]
    first, rest = [], []
    for begin, end in itertools.pairwise(bounds):
        for offset, x in enumerate(calls[begin:end]):
            hit = (affine_scores(x, means, bases).argmax(-1) == expert).float().mean().item()
            (first if offset < first_calls else rest).append(hit)
    return {"all": float(np.mean(first + rest)), "first_chunk": float(np.mean(first)), "rest": float(np.mean(rest))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=REPO / "outputs" / "orthoskill-bench")
    parser.add_argument("--run", type=Path, default=None, help="an orthoskill order folder (default: the newest)")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "routing_drift.json")
    parser.add_argument("--frames", type=int, default=256)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--rank", type=int, default=16, help="the affine rule's directions per skill")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    from lerobot_orthoskill.routing import FeatureMoments
    from orthoskill_bench.config import BenchConfig
    from orthoskill_bench.evaluate import env_config, load_policy

    cfg = BenchConfig(preset="quick", workdir=args.workdir)
    run = args.run or newest_run(args.workdir)
    stages = stage_checkpoints(run)
    skills = list(stages)
    policies = {s: load_policy(stages[s], env_config(s, cfg.image_size, cfg.obs_type, cfg.spread))[:2] for s in skills}
    drift: dict[str, Any] = {}
    stats = {"decoder": [], "probe": []}
    for k, skill in enumerate(skills):
        drift[skill] = {}
        for label, first_only in (("all_frames", False), ("first_frames", True)):
            own_policy, own_pre = policies[skill]
            batch = frames(own_policy, own_pre, *dataset_root(stages[skill]), args.frames, first_only)
            reference = training_features(own_policy, batch, k)
            if not first_only:  # the affine statistics a replay-free router has: own stage, own demos
                for source, features in zip(("decoder", "probe"), reference, strict=True):
                    moments = FeatureMoments(features.shape[-1])
                    moments.add(features)
                    stats[source].append(moments.affine_subspace(min(args.rank, features.shape[-1])))
            drift[skill][label] = {
                later: {
                    source: relative_drift(ref, now)
                    for source, ref, now in zip(
                        ("decoder", "probe"), reference, training_features(policies[later][0], batch, k), strict=True
                    )
                }
                for later in skills[k + 1 :]
            }
        print(
            skill,
            "drift (all frames, decoder input):",
            {s: round(v["decoder"], 3) for s, v in drift[skill]["all_frames"].items()},
            flush=True,
        )
    final = stages[skills[-1]]
    steps = int(json.loads((final / "config.json").read_text())["base_config"].get("num_denoising_steps", 10))
    closed: dict[str, Any] = {}
    for k, skill in enumerate(skills):
        rollout = rollout_features(final, skill, k, cfg, args.episodes)
        closed[skill] = {"oracle_success": rollout["success"]}
        for source, per_chunk in (("decoder", steps), ("probe", 1)):
            means = torch.stack([m for m, _ in stats[source]])
            bases = torch.stack([b for _, b in stats[source]])
            starts = [s[0] if source == "decoder" else s[1] for s in rollout["starts"]]
            closed[skill][source] = routed(rollout[source], starts, per_chunk, k, means, bases)
        print(
            skill,
            "closed-loop routing:",
            {s: round(closed[skill][s]["all"], 3) for s in ("decoder", "probe")},
            flush=True,
        )
    write_json(
        args.out,
        {
            "machine": f"{platform.machine()}, torch threads {args.threads}",
            "run": str(run.relative_to(args.workdir)),
            "skills": skills,
            "frames": args.frames,
            "episodes": args.episodes,
            "affine_rank": args.rank,
            "drift": drift,
            "closed_loop_routing": closed,
            "mean_closed_loop_accuracy": {
                s: float(np.mean([closed[k][s]["all"] for k in skills])) for s in ("decoder", "probe")
            },
        },
    )


if __name__ == "__main__":
    main()
