"""Router-only benchmark: how often each training-free routing rule picks the right skill's expert.

    MUJOCO_GL=egl python -m orthoskill_bench.studies.routing  # tiny + mid base, 6 skills, ~10 min on 2 cores
    MUJOCO_GL=egl python -m orthoskill_bench.studies.routing --sizes tiny  # one base

Real features: an orthoskill policy learns six skills in turn (orthoskill-bench's four skills on the default's
data, then the warm-up tasks ``reach`` and ``touch`` as skills five and six, recorded here), through the plugin's
own stage path (``OrthoSkillPolicy`` with a dataset, ``save_pretrained``, ``from_pretrained`` for the next
stage). The stages train no steps: this measures the router on the base's own decoder features, which is what
the orthogonal adapters keep for earlier skills; the benchmark's default run measures it after real training.
Two bases: ``tiny`` (the benchmark's warm base, hidden 64) and ``mid`` (the same X-VLA 8× wider, hidden 512,
random init). Routing is scored per decoder call (every denoising step of ``predict_action_chunk``) on held-out
frames of every skill, with the experts of the first 2, 4 and 6 skills, and per chunk (the rule's scores summed
over a chunk's denoising steps, one decision for the chunk).

Rules: the plugin's two (``paper``: argmax ‖xU‖² over the experts' gradient bases, exactly as the decoder runs it;
``affine``: nearest affine subspace of the skill's own features, the default) and candidates computed here from
the same skills' training features: the paper's energy normalised by ‖x‖², the paper's energy on features minus
the skills' mean, the nearest normalised centroid, the affine rule with more directions, a Mahalanobis distance
with shrinkage on normalised features (FeCAM-style, O(d²) per skill) and a ridge classifier on the features'
second moments (RanPAC-style, one shared d × d matrix). Plus a synthetic case: every skill's features share one
direction 10× stronger than the skill's own. The same candidates are scored on the frozen features too
(``rules_frozen_features``: the input of the routing probe, the first adapted layer, once per chunk), which the
plugin's affine rule reads by default (``plugin_affine``). Results: ``benchmarks/results/routing.json``.

Held-out demo frames through untrained stages cannot show the decoder-input drift that later skills cause on the
frames of earlier ones in closed loop; ``benchmarks/studies/routing_drift.py`` measures that on a bench run's
checkpoints.
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from orthoskill_bench.common import SIZES, start_stage, write_json

REPO = Path(__file__).resolve().parents[2]  # the repository (this file is benchmarks/studies/…)
SKILLS = ("flip", "pick", "push", "press")
EXTRA = ("reach", "touch")  # warm-up tasks taken as skills five and six
CHECKPOINTS = (2, 4, 6)


# ---------------------------------------------------------------------- rules on collected features
def fit_rules(train: dict[str, torch.Tensor], gradient_bases: torch.Tensor, n_basis: int) -> dict[str, Any]:
    """Statistics of every candidate rule from each skill's training token features ``(N_k, d)``."""
    from lerobot_orthoskill.routing import FeatureMoments

    skills = list(train)
    dim = next(iter(train.values())).shape[-1]
    stats: dict[str, Any] = {"gradient_bases": gradient_bases}
    means, affine = [], {n: [] for n in sorted({n_basis, 8, 16})}
    for skill in skills:
        moments = FeatureMoments(dim)
        moments.add(train[skill])
        for n in affine:
            mean, basis = moments.affine_subspace(min(n, dim))
            affine[n].append(basis)
        means.append(mean)
    stats["means"] = torch.stack(means)
    stats["affine"] = {n: torch.stack(b) for n, b in affine.items()}
    normalised = {s: torch.nn.functional.normalize(train[s], dim=-1) for s in skills}
    stats["centroids"] = torch.nn.functional.normalize(torch.stack([normalised[s].mean(0) for s in skills]), dim=-1)
    # FeCAM: per-skill covariance of normalised features, shrunk towards its mean variance
    precisions, fecam_means = [], []
    for s in skills:
        x = normalised[s].double()
        mu = x.mean(0)
        cov = torch.cov(x.T) if len(x) > 1 else torch.zeros(dim, dim, dtype=torch.float64)
        shrunk = cov + (cov.diagonal().mean() + 1e-6) * torch.eye(dim, dtype=torch.float64)
        precisions.append(torch.linalg.inv(shrunk).float())
        fecam_means.append(mu.float())
    stats["fecam"] = (torch.stack(fecam_means), torch.stack(precisions))
    # RanPAC-style ridge: W = (Σ xxᵀ + λI)⁻¹ [Σ_{x∈k} x]_k on all skills' features
    gram = sum(train[s].double().T @ train[s].double() for s in skills)
    targets = torch.stack([train[s].double().sum(0) for s in skills], dim=1)
    ridge = 1e-3 * gram.diagonal().mean()
    stats["ridge"] = torch.linalg.solve(gram + ridge * torch.eye(dim, dtype=torch.float64), targets).float()
    return stats


def scores(rule: str, x: torch.Tensor, stats: dict[str, Any], experts: int) -> torch.Tensor:
    """``(B, experts)`` scores of one decoder call's features ``x (B, T, d)`` under ``rule`` (higher wins)."""
    from lerobot_orthoskill.routing import affine_scores, routing_energies

    x = x.float()
    if rule == "paper":
        return routing_energies(x, stats["gradient_bases"][:experts])
    if rule == "paper_normalised":
        return routing_energies(torch.nn.functional.normalize(x, dim=-1), stats["gradient_bases"][:experts])
    if rule == "paper_centred":
        return routing_energies(x - stats["means"][:experts].mean(0), stats["gradient_bases"][:experts])
    if rule.startswith("affine"):
        n = int(rule.split("_n")[1])
        return affine_scores(x, stats["means"][:experts], stats["affine"][n][:experts])
    if rule == "centroid":
        return (torch.nn.functional.normalize(x, dim=-1) @ stats["centroids"][:experts].T).mean(1)
    if rule == "fecam":
        mu, precision = stats["fecam"]
        z = torch.nn.functional.normalize(x, dim=-1).unsqueeze(2) - mu[:experts]  # (B, T, K, d)
        return -torch.einsum("btkd,kde,btke->btk", z, precision[:experts], z).mean(1)
    if rule == "ridge":
        return (x @ stats["ridge"][:, :experts]).mean(1)
    raise ValueError(rule)


def rule_names(n_basis: int, paper: bool = True) -> list[str]:
    names = ["paper", "paper_normalised", "paper_centred"] if paper else []
    return [*names, "centroid", *(f"affine_n{n}" for n in sorted({n_basis, 8, 16})), "fecam", "ridge"]


def accuracy_table(
    test: dict[str, list[torch.Tensor]], stats: dict[str, Any], n_basis: int, paper: bool = True
) -> dict[str, Any]:
    """Per rule and expert count: routing accuracy per skill, per decoder call and per chunk (``paper=False``: the
    features are not the decoder's, which the paper's gradient bases live in)."""
    skills = list(test)
    table: dict[str, Any] = {}
    for rule in rule_names(n_basis, paper):
        table[rule] = {}
        for experts in CHECKPOINTS:
            if experts > len(skills):
                continue
            per_call, per_chunk = {}, {}
            for index, skill in enumerate(skills[:experts]):
                calls = [scores(rule, x, stats, experts) for x in test[skill]]  # one (B, K) per denoising step
                per_call[skill] = float(np.mean([(c.argmax(-1) == index).float().mean().item() for c in calls]))
                per_chunk[skill] = float((torch.stack(calls).sum(0).argmax(-1) == index).float().mean())
            table[rule][str(experts)] = {
                "per_call": per_call,
                "per_chunk": per_chunk,
                "mean_per_call": float(np.mean(list(per_call.values()))),
                "mean_per_chunk": float(np.mean(list(per_chunk.values()))),
            }
    return table


# ---------------------------------------------------------------------- synthetic case
def synthetic(dim: int = 64, skills: int = 6, n_basis: int = 3, seed: int = 0) -> dict[str, Any]:
    """Every skill's features: one shared direction 10× stronger than the skill's own (a small offset and a unit
    variation along its own direction); the paper's bases from a gradient of random errors on those features."""
    from lerobot_orthoskill.routing import routing_basis_from_gradient

    g = torch.Generator().manual_seed(seed)

    def features(skill, samples):
        x = 0.05 * torch.randn(samples, 10, dim, generator=g)
        x[..., 0] += 10.0
        x[..., 1 + skill] += 0.3 + torch.randn(samples, 10, generator=g)
        return x

    train = {str(s): features(s, 128) for s in range(skills)}
    bases = torch.stack(
        [
            routing_basis_from_gradient(
                torch.einsum("btd,bta->da", x, torch.randn(*x.shape[:2], 15, generator=g)) / len(x), n_basis
            )
            for x in train.values()
        ]
    )
    stats = fit_rules({k: v.reshape(-1, dim) for k, v in train.items()}, bases, n_basis)
    test = {str(s): [features(s, 64) for _ in range(4)] for s in range(skills)}
    return accuracy_table(test, stats, n_basis)


# ---------------------------------------------------------------------- real features
def extra_datasets(workdir: Path, cfg) -> dict[str, dict[str, tuple[str, Path]]]:
    """reach and touch demos (train: 20 episodes from seed 0; held out: 3 from seed 1000), recorded once."""
    from lerobot_orthoskill_envs.record import record_dataset

    out = {}
    for task in EXTRA:
        paths = {}
        for split, episodes, seed in (("train", 20, 0), ("heldout", 3, 1000)):
            root = workdir / "routing" / "data" / f"{task}_{cfg.image_size}" / split
            repo_id = f"orthoskill/{task}_{split}"
            if not (root / "meta" / "info.json").exists():
                record_dataset(
                    root,
                    repo_id,
                    [task],
                    episodes,
                    image_size=cfg.image_size,
                    seed=seed,
                    progress=False,
                    obs_type=cfg.recorded_obs_type,
                )
            paths[split] = (repo_id, root)
        out[task] = paths
    return out


def mid_base(workdir: Path, cfg) -> Path:
    """The benchmark's X-VLA 8× wider (hidden 512, 4 blocks), random init, with the same I/O and normalization."""
    from orthoskill_bench.fixtures.tiny_bases import write_xvla_base
    from orthoskill_bench.run import build_bench_xvla

    folder = workdir / "routing" / "mid_base"
    if not (folder / "config.json").exists():
        policy = build_bench_xvla(cfg, workdir / "routing", seed=0, size="mid")
        write_xvla_base(policy, folder, embodiment_normalization=True)
    return folder


def frames_batch(repo_id: str, root: Path, policy_config, frames: int) -> dict[str, Any]:
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from torch.utils.data import default_collate

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    dataset = LeRobotDataset(
        repo_id, root=root, delta_timestamps=resolve_delta_timestamps(policy_config, meta), video_backend="pyav"
    )
    index = np.linspace(0, len(dataset) - 1, min(frames, len(dataset))).round().astype(int)
    return default_collate([dataset[int(i)] for i in index])


def decoder_inputs(policy, batch: dict[str, Any], train: bool) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """The decoder's input features at every call and the routing probe's input (the frozen features: once per
    forward pass): the training loss's forward (``train``), else every denoising step of ``predict_action_chunk``."""
    from lerobot_orthoskill.surgery import get_submodule

    captured: list[torch.Tensor] = []
    probed: list[torch.Tensor] = []
    decoder = policy.adapter.decoder
    handle = decoder.register_forward_hook(lambda module, args, output: captured.append(args[0].detach().float()))
    probe = get_submodule(policy.adapter.model, policy.adapter.routing_probe)
    probe_handle = probe.register_forward_pre_hook(lambda module, args: probed.append(args[0].detach().float()))
    try:
        with torch.no_grad(), torch.random.fork_rng():
            torch.manual_seed(0)
            if train:
                policy.base.forward(batch)
            else:
                with decoder.oracle(0):  # the expert used does not change the decoder's inputs within a call
                    policy.predict_action_chunk({k: v for k, v in batch.items() if not k.startswith("action")})
    finally:
        handle.remove()
        probe_handle.remove()
    return captured, probed


def real(
    size: str,
    base: Path,
    datasets: dict[str, dict[str, tuple[str, Path]]],
    workdir: Path,
    n_basis: int,
    train_frames: int,
    heldout_frames: int,
) -> dict[str, Any]:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_orthoskill.routing import affine_scores
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy

    started = time.perf_counter()
    chain = workdir / "routing" / f"chain_{size}"
    previous = None
    for skill, paths in datasets.items():
        folder = chain / skill
        if not (folder / "config.json").exists():
            repo_id, root = paths["train"]
            meta = LeRobotDatasetMetadata(repo_id, root=root)
            policy = start_stage(
                skill, meta, base, previous, lora_rank=8, n_basis=n_basis, grad_max_batches=16, device="cpu"
            )
            policy.save_pretrained(folder)
        previous = folder
    policy = OrthoSkillPolicy.from_pretrained(previous)
    base_config = PreTrainedConfig.from_pretrained(base)
    pre, _ = make_pre_post_processors(base_config, pretrained_path=str(base))
    train, test, train_frozen, test_frozen = {}, {}, {}, {}
    for skill, paths in datasets.items():
        features, frozen = decoder_inputs(policy, pre(frames_batch(*paths["train"], policy.config, train_frames)), True)
        train[skill] = torch.cat([x.reshape(-1, x.shape[-1]) for x in features])
        train_frozen[skill] = torch.cat([x.reshape(-1, x.shape[-1]) for x in frozen])
        test[skill], test_frozen[skill] = decoder_inputs(
            policy, pre(frames_batch(*paths["heldout"], policy.config, heldout_frames)), False
        )
    decoder = policy.adapter.decoder
    stats = fit_rules(train, decoder.routing_bases.clone(), n_basis)
    table = accuracy_table(test, stats, n_basis)
    # the same rules on the frozen features (the probe layer's input, once per chunk)
    table_frozen = accuracy_table(
        test_frozen, fit_rules(train_frozen, decoder.routing_bases.clone(), n_basis), n_basis, paper=False
    )
    # the plugin's own affine statistics (from the post-skill pass), through the decoder as it routes
    plugin = {}
    for experts in CHECKPOINTS:
        per_skill = {}
        for index, skill in enumerate(list(datasets)[:experts]):
            hits = []
            for x in test_frozen[skill] if decoder.routing_features == "probe" else test[skill]:
                s = affine_scores(x, decoder.routing_means[:experts], decoder.routing_affine_bases[:experts])
                hits.append((s.argmax(-1) == index).float().mean().item())
            per_skill[skill] = float(np.mean(hits))
        plugin[str(experts)] = {"per_call": per_skill, "mean_per_call": float(np.mean(list(per_skill.values())))}
    return {
        "size": size,
        "hidden": decoder.in_features,
        "n_basis": n_basis,
        "train_tokens": {k: len(v) for k, v in train.items()},
        "heldout_calls": {k: len(v) for k, v in test.items()},
        "rules": table,
        "rules_frozen_features": table_frozen,
        "routing_probe": policy.adapter.routing_probe,
        "plugin_affine": plugin,
        "seconds": time.perf_counter() - started,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="*", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--workdir", type=Path, default=REPO / "outputs" / "orthoskill-bench")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "routing.json")
    parser.add_argument("--train-frames", type=int, default=128)
    parser.add_argument("--heldout-frames", type=int, default=48)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    from orthoskill_bench.config import BenchConfig
    from orthoskill_bench.data import prepare_data
    from orthoskill_bench.run import prepare_base

    cfg = BenchConfig(preset="quick", workdir=args.workdir)
    # the paper's bases at the default's n_basis catch the skills' own directions in the synthetic case; with one
    # direction per skill they are left with the shared one
    result: dict[str, Any] = {
        "machine": f"{platform.machine()}, torch threads {args.threads}",
        "n_basis": cfg.n_basis,
        "synthetic": {str(n): synthetic(n_basis=n) for n in sorted({1, cfg.n_basis})},
        "bases": {},
    }
    data = prepare_data(cfg)
    datasets = {s: {"train": data.train(s), "heldout": data.heldout(s)} for s in SKILLS}
    datasets.update(extra_datasets(args.workdir, cfg))
    for size in args.sizes:
        base = prepare_base(cfg, data) if size == "tiny" else mid_base(args.workdir, cfg)
        result["bases"][size] = real(
            size, base, datasets, args.workdir, cfg.n_basis, args.train_frames, args.heldout_frames
        )
        for table in ("rules", "rules_frozen_features"):
            summary = {rule: round(v["6"]["mean_per_call"], 3) for rule, v in result["bases"][size][table].items()}
            print(size, table, "mean accuracy per call with 6 experts:", summary, flush=True)
    write_json(args.out, result)


if __name__ == "__main__":
    main()
