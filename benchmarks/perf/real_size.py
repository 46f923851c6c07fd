"""Real sizes on CPU: a SmolVLA at ``lerobot/smolvla_base``'s shapes (~450 M, random init, built offline) through
``lerobot-train --policy.type=orthoskill`` on bundled MuJoCo datasets, against plain ``--peft.method_type=LORA`` on
the same layers; plus pi0 / pi0.5 / X-VLA-0.9B on the ``meta`` device for the adapted-layer counts and footprint.

    python -m orthoskill_bench.perf.real_size --out benchmarks/results/real_size.json

What runs, each as its own ``lerobot-train`` process (peak RSS from ``wait4``, the process's own high-water mark):

1. ``orthoskill`` stage 1 (skill ``press``) from the base: pre-skill gradient pass, SVDs, ``--steps`` steps, the
   post-skill pass at the save;
2. ``peft_lora``: ``--policy.path=<base> --peft.method_type=LORA`` on exactly the layers orthoskill adapted, same
   rank, steps, batch and data (``--peft.full_training_modules=[]``: LoRA only, as orthoskill trains LoRA B only);
3. ``orthoskill`` stage 2 (skill ``reach``) from stage 1's checkpoint: the second skill's start (pre-skill pass
   against the stage-1 bases, SVDs), ``--steps`` steps and its save.

The pass and SVD seconds are the runs' own records (``orthoskill_state.json``); checkpoint bytes are the files on
disk against the base's ``model.safetensors``. Images are rendered at 64 px and resized by SmolVLA to its 512 px.

Then the SVDs' flop limit (:func:`svd_flop_limits`, its arithmetic written into the JSON) and, because the
machine's GEMM rate drifts between minutes, each stage's SVDs repeated in-process on the runs' own gradients
(:func:`svd_repeats`, ``--svd-repeats`` times against the rate sampled right before each), with a torch.profiler
breakdown of one more run by op.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from orthoskill_bench.common import write_json
from orthoskill_bench.perf.svd import FLORENCE_LARGE  # Florence-2-large: X-VLA-0.9B's VLM

FIRST, SECOND = "press", "reach"


def run_measured(args: list[str], log: Path) -> dict:
    """Run one command; its wall seconds and peak RSS (GiB), from the kernel's accounting of that child."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1", "WANDB_MODE": "disabled"}
    start = time.perf_counter()
    with log.open("w") as out:
        child = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, env=env)
        _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - start
    if child.returncode != 0:
        raise RuntimeError(f"{' '.join(args[:4])} … failed ({child.returncode}); its log: {log}")
    return {"wall_s": round(wall, 1), "peak_rss_gib": round(usage.ru_maxrss * 1024 / 2**30, 2)}


def _bytes(directory: Path) -> int:
    return sum(f.stat().st_size for f in directory.iterdir() if f.is_file())


def _train(*args: str) -> list[str]:
    return [sys.executable, "-m", "lerobot.scripts.lerobot_train", *args]


def smolvla_runs(
    workdir: Path, steps: int, batch_size: int, grad_batches: int, rank: int, svd_repeat_count: int = 3
) -> dict:
    import torch
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    from lerobot_orthoskill_envs.record import record_dataset
    from orthoskill_bench.fixtures.bases import env_features
    from orthoskill_bench.fixtures.other_bases import build_real_size_smolvla

    data = {skill: workdir / "data" / skill for skill in (FIRST, SECOND)}
    for skill, root in data.items():
        record_dataset(root, f"orthoskill/{skill}", [skill], episodes_per_task=2, image_size=64, progress=False)
    inputs, outputs = env_features(64)
    torch.manual_seed(0)  # the same random base every run: its gradients set the grown dims the JSON reports
    policy = build_real_size_smolvla(workdir, inputs, outputs)
    base = workdir / "base"
    policy.save_pretrained(base)
    for pipeline in make_smolvla_pre_post_processors(policy.config):
        pipeline.save_pretrained(base)
    parameters = sum(p.numel() for p in policy.parameters())
    del policy
    # the GEMM rate drifts by tens of percent between minutes on this machine: sampled before and after each run
    rates = [gemm_gflops()]

    def common(skill: str, out: str) -> list[str]:
        return [
            f"--dataset.repo_id=orthoskill/{skill}",
            f"--dataset.root={data[skill]}",
            f"--output_dir={workdir / out}",
            f"--steps={steps}",
            f"--save_freq={steps}",
            f"--batch_size={batch_size}",
            "--num_workers=0",
            "--log_freq=1",
            "--wandb.enable=false",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
        ]

    runs = {}
    runs["orthoskill_stage1"] = run_measured(
        _train(
            "--policy.type=orthoskill",
            f"--policy.base_path={base}",
            f"--policy.skill={FIRST}",
            f"--policy.lora_rank={rank}",
            f"--policy.grad_max_batches={grad_batches}",
            f"--policy.grad_batch_size={batch_size}",
            *common(FIRST, "orthoskill_1"),
        ),
        workdir / "orthoskill_1.log",
    )
    rates.append(gemm_gflops())
    stage1 = workdir / "orthoskill_1" / "checkpoints" / "last" / "pretrained_model"
    state1 = json.loads((stage1 / "orthoskill_state.json").read_text())
    layers = state1["fingerprint"]["layers"]
    regex = "^(" + "|".join(re.escape(name) for name, *_ in layers) + ")$"
    runs["peft_lora"] = run_measured(
        _train(
            f"--policy.path={base}",
            "--peft.method_type=LORA",
            f"--peft.target_modules={regex}",
            "--peft.full_training_modules=[]",
            f"--peft.r={rank}",
            f"--peft.lora_alpha={rank}",
            *common(FIRST, "peft_lora"),
        ),
        workdir / "peft_lora.log",
    )
    rates.append(gemm_gflops())
    runs["orthoskill_stage2"] = run_measured(
        _train(f"--policy.path={stage1}", f"--policy.skill={SECOND}", *common(SECOND, "orthoskill_2")),
        workdir / "orthoskill_2.log",
    )
    rates.append(gemm_gflops())
    stage2 = workdir / "orthoskill_2" / "checkpoints" / "last" / "pretrained_model"
    state2 = json.loads((stage2 / "orthoskill_state.json").read_text())
    peft_ckpt = workdir / "peft_lora" / "checkpoints" / "last" / "pretrained_model"

    by_role: dict[str, int] = {}
    for _, role, *_ in layers:
        by_role[role] = by_role.get(role, 0) + 1
    base_bytes = (base / "model.safetensors").stat().st_size
    stage1_timing = state2["skills"][0]["metadata"]["timing_s"]
    stage2_timing = state2["stage"]["record"]["metadata"]["timing_s"]  # its start, and its save's consolidation
    limits = svd_flop_limits(layers, rank, max(rates))  # the fastest sample: the strictest limit
    limits["gemm_gflops_before_and_after_each_run"] = [round(rate, 1) for rate in rates]
    limits["measured_over_limit"] = {
        "stage1_pre_svd": round(stage1_timing["pre_svd"] / limits["a_limit_s"], 2),
        "stage1_post_svd": round(stage1_timing["post_svd"] / limits["growth_limit_s"], 2),
        "stage2_pre_svd": round(stage2_timing["pre_svd"] / limits["a_limit_s"], 2),
        "stage2_post_svd": round(stage2_timing["post_svd"] / limits["growth_limit_s"], 2),
    }
    repeated = svd_repeats(base, data, stage1, limits, svd_repeat_count)
    limits["repeated_over_limit_median"] = {name: record["median_over_limit"] for name, record in repeated.items()}
    return {
        "base": "SmolVLA at lerobot/smolvla_base's shapes (SmolVLM2-500M config, 16 VLM layers), random init",
        "parameters": parameters,
        "settings": {
            "steps": steps,
            "batch_size": batch_size,
            "grad_max_batches": grad_batches,
            "grad_batch_size": batch_size,
            "lora_rank": rank,
            "datasets": dict.fromkeys(data, "bundled MuJoCo demos, 2 episodes, 64 px"),
        },
        "adapted_layers": {"total": len(layers), "by_role": by_role},
        "runs": runs,
        "peak_rss_ratio_stage1_vs_peft_lora": round(
            runs["orthoskill_stage1"]["peak_rss_gib"] / runs["peft_lora"]["peak_rss_gib"], 3
        ),
        "stage1_timing_s": stage1_timing,
        "stage2_timing_s": stage2_timing,
        "svd_flop_limit": limits,
        "svd_repeats_in_process": repeated,
        "added_dims_by_role": state2["skills"][0]["added_dims_by_role"],
        "checkpoint_bytes": {
            "base_model_safetensors": base_bytes,
            "orthoskill_stage1": _bytes(stage1),
            "orthoskill_stage2": _bytes(stage2),
            "peft_lora": _bytes(peft_ckpt),
            "orthoskill_stage2_vs_base": round(_bytes(stage2) / base_bytes, 4),
        },
    }


def svd_repeats(base: Path, data: dict[str, Path], stage1: Path, limits: dict, repeats: int) -> dict:
    """The runs' SVDs again, on their own gradients, ``repeats`` times each, with the GEMM rate sampled right before
    each repeat and that repeat's limit taken at it: a run's record is one sample at whatever rate the machine had
    then, and the rate swings by 2x between minutes here.

    In this process, the stages start as ``lerobot-train`` starts them (:func:`orthoskill_bench.common.start_stage`
    with the runs' settings: stage 1 from the base, stage 2 from stage 1's checkpoint); their gradient passes'
    ``G′`` and ``G_k`` are caught on the way into the adapter, then ``lora_inits`` (A) and ``consolidate`` (the
    growth and the routing basis) run on them again. Each stage's ``G_k`` is taken at its start (``B = 0``, where
    the run took it after its few steps): the same shapes and nearly the same spectrum."""
    import gc
    import statistics
    from functools import partial

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_orthoskill.adapter import OrthoSkillAdapter
    from orthoskill_bench.common import start_stage

    caught: dict[str, tuple] = {}

    def catching(method: str):
        original = getattr(OrthoSkillAdapter, method)

        def wrapper(adapter, gradients, *args, **kwargs):
            caught[method] = (adapter, gradients)
            return original(adapter, gradients, *args, **kwargs)

        return original, wrapper

    def timed(work, gflop: float) -> dict:
        samples = []
        for _ in range(repeats):
            rate = gemm_gflops()
            started = time.perf_counter()
            work()
            seconds = time.perf_counter() - started
            samples.append({"gemm_gflops": round(rate, 1), "seconds": round(seconds, 3), "over_limit": 0.0})
            samples[-1]["over_limit"] = round(seconds / (gflop / rate), 2)
        return {
            "samples": samples,
            "median_seconds": round(statistics.median(s["seconds"] for s in samples), 3),
            "median_over_limit": statistics.median(s["over_limit"] for s in samples),
            "self_cpu_share_by_op": op_shares(work),
        }

    originals = {method: catching(method) for method in ("lora_inits", "consolidate")}
    for method, (_, wrapper) in originals.items():
        setattr(OrthoSkillAdapter, method, wrapper)
    try:
        meta = {skill: LeRobotDatasetMetadata(f"orthoskill/{skill}", root=root) for skill, root in data.items()}
        settings = json.loads((stage1 / "config.json").read_text())
        policy = start_stage(
            FIRST,
            meta[FIRST],
            base=base,
            device="cpu",
            lora_rank=settings["lora_rank"],
            grad_max_batches=settings["grad_max_batches"],
            grad_batch_size=settings["grad_batch_size"],
        )
        adapter, pre = caught["lora_inits"]
        result = {"stage1_pre_svd": timed(partial(adapter.lora_inits, pre), limits["a_gflop"])}
        policy.consolidation()
        adapter, post = caught["consolidate"]
        result["stage1_post_svd"] = timed(partial(adapter.consolidate, post), limits["growth_gflop"])
        del policy, adapter, pre, post
        caught.clear()
        gc.collect()  # one real-size model and its gradients in memory at a time
        policy = start_stage(SECOND, meta[SECOND], previous=stage1)
        adapter, pre = caught["lora_inits"]
        result["stage2_pre_svd"] = timed(partial(adapter.lora_inits, pre), limits["a_gflop"])
        policy.consolidation()  # the growth against stage 1's bases: the projection every later skill pays
        adapter, post = caught["consolidate"]
        result["stage2_post_svd"] = timed(partial(adapter.consolidate, post), limits["growth_gflop"])
    finally:
        for method, (original, _) in originals.items():
            setattr(OrthoSkillAdapter, method, original)
    return result


def op_shares(work, top: int = 8) -> dict[str, float]:
    """One more run of ``work`` under torch.profiler: the ``top`` ops' shares of its self CPU time (where the time
    goes beyond the products the flop limit counts)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as profiled:
        work()
    events = profiled.key_averages()
    total = sum(event.self_cpu_time_total for event in events) or 1.0
    ranked = sorted(events, key=lambda event: event.self_cpu_time_total, reverse=True)[:top]
    return {event.key: round(event.self_cpu_time_total / total, 3) for event in ranked}


def _cpu_model() -> str:
    """The CPU's name: the GEMM rate, and with it the flop limit, differ by host (AVX-512 or not)."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or "unknown"
    return next((line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")), "unknown")


def gemm_gflops(size: int = 2048, repeats: int = 5) -> float:
    """What this machine's float32 GEMM sustains (GFLOP/s, torch's threads): the rate the SVDs' flop limit uses."""
    import torch

    a, b = torch.randn(size, size), torch.randn(size, size)
    torch.mm(a, b)
    started = time.perf_counter()
    for _ in range(repeats):
        torch.mm(a, b)
    return 2 * size**3 * repeats / (time.perf_counter() - started) / 1e9


def svd_flop_limits(layers: list, rank: int, gflops: float) -> dict:
    """The SVDs' flop limit: the matrix products of the randomized SVD (lerobot_orthoskill.subspace.randomized_svd,
    ``2·(2p + 2)·d_in·d_out·q`` flops a layer: the sketch, p power iterations of two products, the projection) at the
    measured GEMM rate; for A the sketch is ``q = 2·rank + 8``, for the growth its first sketch
    (``GROWTH_FIRST_SKETCH`` columns, which settles Eq. 2 on most layers). Their QRs, the small eigenproblems, a
    second skill's projection off the bases and the growth's larger sketches or full spectra where the first does
    not settle are left out, so the limit is a floor."""
    from lerobot_orthoskill.subspace import GROWTH_FIRST_SKETCH, RANDOMIZED_POWER_ITERATIONS

    passes = 2 * RANDOMIZED_POWER_ITERATIONS + 2
    a_flops = sum(2 * passes * d_in * d_out * min(2 * rank + 8, d_in, d_out) for _, _, d_in, d_out in layers)
    growth_flops = sum(
        2 * passes * d_in * d_out * min(GROWTH_FIRST_SKETCH, d_in, d_out) for _, _, d_in, d_out in layers
    )
    return {
        "gemm_gflops": round(gflops, 1),
        "formula": "2·(2p+2)·d_in·d_out·q flops per layer at the measured float32 GEMM rate",
        "power_iterations": RANDOMIZED_POWER_ITERATIONS,
        "a_sketch": 2 * rank + 8,
        "growth_sketch": GROWTH_FIRST_SKETCH,
        "a_gflop": round(a_flops / 1e9, 1),
        "growth_gflop": round(growth_flops / 1e9, 1),
        "a_limit_s": round(a_flops / 1e9 / gflops, 2),
        "growth_limit_s": round(growth_flops / 1e9 / gflops, 2),
    }


def meta_counts(n_basis: int | None = None) -> dict:
    """Adapted layers per role, LoRA and per-skill inference floats of the real-size bases, built on ``meta``."""
    import torch

    from lerobot_orthoskill.decoder import linear_dims
    from lerobot_orthoskill.roles import discover_layers
    from lerobot_policy_orthoskill.role_maps import resolve_roles
    from orthoskill_bench.fixtures.bases import env_features
    from orthoskill_bench.fixtures.other_bases import build_pi0, build_pi05

    inputs, outputs = env_features(224)

    def xvla_09b():
        from lerobot.policies.xvla.configuration_xvla import XVLAConfig
        from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

        with torch.device("meta"):
            config = XVLAConfig(
                device="cpu", florence_config=FLORENCE_LARGE, input_features=inputs, output_features=outputs
            )
            return XVLAPolicy(config)

    builders = {
        "pi0": lambda: build_pi0("meta", input_features=inputs, output_features=outputs),
        "pi05": lambda: build_pi05("meta", input_features=inputs, output_features=outputs),
        "xvla": xvla_09b,
    }
    result = {}
    for kind, build in builders.items():
        policy = build()
        role_map, min_dims = resolve_roles(kind, policy)
        layers = discover_layers(policy, role_map, min_dim=min_dims)
        d_h, d_a = linear_dims(policy.get_submodule(role_map.decoder))
        basis = n_basis or d_a
        by_role: dict[str, int] = {}
        for layer in layers:
            by_role[layer.role.value] = by_role.get(layer.role.value, 0) + 1
        result[kind] = {
            "parameters": sum(p.numel() for p in policy.parameters()),
            "adapted_layers": {"total": len(layers), "by_role": by_role},
            "adapted_weight_floats": sum(layer.in_features * layer.out_features for layer in layers),
            "lora_floats_rank_64": sum(64 * (layer.in_features + layer.out_features) for layer in layers),
            "decoder": {"name": role_map.decoder, "d_in": d_h, "d_out": d_a},
            # one expert d_h x d_a and the paper router's d_h x n_basis basis per skill (affine router's stats apart)
            "floats_per_skill_expert_and_basis": d_h * (d_a + basis),
        }
        del policy
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/real_size.json"))
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--grad-batches", type=int, default=2)
    parser.add_argument("--rank", type=int, default=64)
    parser.add_argument("--svd-repeats", type=int, default=3, help="in-process repeats of each stage's SVDs")
    parser.add_argument("--workdir", type=Path, default=None, help="keep the runs here (default: a temp dir)")
    parser.add_argument("--meta-only", action="store_true", help="only the meta-device counts (seconds, no training)")
    args = parser.parse_args(argv)
    import torch

    result = {
        "machine": {
            "cpu": _cpu_model(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "python": platform.python_version(),
        },
        "command": "python -m orthoskill_bench.perf.real_size " + " ".join(argv if argv is not None else sys.argv[1:]),
        "meta": meta_counts(),
    }
    if not args.meta_only:
        with tempfile.TemporaryDirectory(prefix="real_size_") as tmp:
            workdir = args.workdir or Path(tmp)
            workdir.mkdir(parents=True, exist_ok=True)
            result["smolvla_cpu"] = smolvla_runs(
                workdir, args.steps, args.batch_size, args.grad_batches, args.rank, args.svd_repeats
            )
    write_json(args.out, result)
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
