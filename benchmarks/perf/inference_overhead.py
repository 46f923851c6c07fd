"""Inference overhead of the orthoskill wrapper: ``predict_action_chunk`` of the wrapped policy vs the bare base,
same weights and inputs, at K = 0, 1, 4, 16 skills, on a tiny and a mid-size LeRobot X-VLA, at batch 1 and 8.

    python -m orthoskill_bench.perf.inference_overhead --out benchmarks/results/inference_overhead.json

The wrapped model is the base with the plugin's default decoder (``--policy.routing=affine`` on frozen features,
``routing_rank=16``) holding K experts, K routing bases and K feature statistics (random, as after K skills). Merged
adapters change weight values only, so the rest of the model is the base's computation.

How it is timed. One model object is measured in both states: *bare* (the base decoder put back in place of the
MoE decoder, the router's probe hook removed) and *wrapped*; the switch happens between calls, outside the timed
region. Every other weight is the same tensor in the same memory in both states: comparing two copies of a model
instead was measured to differ by up to 1.5 % with nothing different but where their tensors live. Calls alternate
(this machine is noisy), in three blocks, and the ratio is the median of per-pair ratios over all of them (each
block's ratio is kept too, as a measure of the machine's drift). The decoder alone is also timed per call
(later calls of a chunk, served by the chunk's plan) and the router's decisions per chunk are counted. Memory: the
parameter + buffer bytes in each state, and, on CUDA, the peak allocated during a call.
"""

from __future__ import annotations

import argparse
import copy
import platform
import statistics
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import torch

from orthoskill_bench.common import SIZES, build_xvla, interleaved_timings, paired_ratio, write_json

#: ``--policy.routing_rank``'s default: principal directions per skill of the affine rule.
ROUTING_RANK = 16
#: Each row's calls are timed in this many interleaved blocks (the ratio pools every pair).
BLOCKS = 3


def build(size: str, workdir: Path, dtype: str = "float32"):
    """The X-VLA of ``size`` in LeRobot's ``dtype`` (its config's option: ``float32`` or ``bfloat16``)."""
    return build_xvla(size, workdir, dtype=dtype)


def wrap(base, skills: int, n_basis: int = 3, rule: str = "affine", routing_rank: int = ROUTING_RANK):
    """A copy of ``base`` with the plugin's default decoder (``--policy.routing=affine``, ``routing_features=probe``)
    holding ``skills`` experts with routing bases and statistics, as after that many skills → ``(model, adapter)``."""
    from lerobot_orthoskill import OrthoSkillAdapter
    from lerobot_policy_orthoskill.role_maps import resolve_roles

    wrapped = copy.deepcopy(base)
    role_map, min_dims = resolve_roles("xvla", wrapped)
    adapter = OrthoSkillAdapter.from_role_map(
        wrapped,
        role_map,
        min_dims,
        rank=4,
        n_basis=n_basis,
        routing_rule=rule,
        routing_rank=routing_rank,
        routing_features="probe",
    )
    decoder = adapter.decoder
    generator = torch.Generator().manual_seed(skills)
    for _ in range(skills):
        index = decoder.add_expert()
        with torch.no_grad():
            decoder.experts[index].normal_(0, 1e-3, generator=generator)
        basis, _ = torch.linalg.qr(torch.randn(decoder.in_features, n_basis, generator=generator))
        decoder.set_routing_basis(index, basis)
        directions, _ = torch.linalg.qr(torch.randn(decoder.routing_dim, decoder.routing_rank, generator=generator))
        decoder.set_routing_stats(index, torch.randn(decoder.routing_dim, generator=generator), directions)
    return wrapped.eval(), adapter


@contextmanager
def bare(model, adapter):
    """``model`` as the plain base for the block: its own decoder back in place, the router's probe hook off."""
    from lerobot_orthoskill.surgery import replace_submodule

    decoder = adapter.decoder
    replace_submodule(model, adapter.decoder_name, decoder.base)
    if adapter._probe_handle is not None:
        adapter._probe_handle.remove()
        adapter._probe_handle = None
    try:
        yield model
    finally:
        replace_submodule(model, adapter.decoder_name, decoder)
        adapter._attach_probe()


def inputs(policy, batch_size: int):
    from lerobot.policies.xvla.processor_xvla import make_xvla_pre_post_processors

    cfg = policy.config
    pre, _ = make_xvla_pre_post_processors(cfg)
    generator = torch.Generator().manual_seed(0)
    raw = {
        key: torch.rand(batch_size, *feature.shape, generator=generator) for key, feature in cfg.image_features.items()
    }
    raw["observation.state"] = torch.randn(batch_size, *cfg.robot_state_feature.shape, generator=generator)
    raw["task"] = ["pick up apple and place it on plate"] * batch_size
    return pre(raw)


def held_bytes(model) -> int:
    return sum(t.numel() * t.element_size() for t in [*model.parameters(), *model.buffers()])


def timed_call(model, batch) -> tuple[float, int | None]:
    cuda = torch.cuda.is_available() and next(model.parameters()).is_cuda
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    torch.manual_seed(0)
    start = time.perf_counter()
    with torch.no_grad():
        model.predict_action_chunk(batch)
    if cuda:
        torch.cuda.synchronize()
    return time.perf_counter() - start, torch.cuda.max_memory_allocated() if cuda else None


def decoder_calls(model, adapter, batch) -> tuple[list[tuple], int]:
    """The decoder's arguments at each call of one chunk, and how many routing decisions the chunk made."""
    decoder = adapter.decoder
    seen, decisions = [], []

    def hook(module, args, output) -> None:
        seen.append(args)
        decisions.append(module.last_decision)

    handle = decoder.register_forward_hook(hook)
    try:
        timed_call(model, batch)
    finally:
        handle.remove()
    return seen, len({id(d) for d in decisions if d is not None})


def decoder_call_overhead_us(decoder, args, reps: int = 2000) -> dict[str, float]:
    """Median µs per call of the base decoder and of the wrapped one on the same arguments, after the chunk's
    first call (the router's decision made, the chunk's plan serving)."""
    result = {}
    with torch.no_grad():
        for name, module in (("base", decoder.base), ("wrapped", decoder)):
            for _ in range(100):
                module(*args)
            samples = []
            for _ in range(reps):
                start = time.perf_counter()
                module(*args)
                samples.append(time.perf_counter() - start)
            result[name] = 1e6 * statistics.median(samples)
    return result


def measure_skills(base, k: int, batch: dict, reps: int, device: str, label: str) -> dict:
    """One row: the base with ``k`` skills' decoder bank, bare vs wrapped, on ``batch``."""
    model, adapter = wrap(base, k)
    model.to(device)
    peaks = {"base": 0, "wrapped": 0}

    def record(name: str, seconds_and_peak: tuple[float, int | None]) -> float:
        seconds, peak = seconds_and_peak
        peaks[name] = max(peaks[name], peak or 0)
        return seconds

    def bare_call() -> float:
        with bare(model, adapter):
            return record("base", timed_call(model, batch))

    calls = {"base": bare_call, "wrapped": lambda: record("wrapped", timed_call(model, batch))}
    # in blocks: the spread of the blocks' ratios shows how much this machine drifted during the row
    blocks = [
        interleaved_timings(calls, reps=max(1, reps // BLOCKS), warmup=3, progress=f"{label} ({i + 1}/{BLOCKS})")
        for i in range(BLOCKS)
    ]
    times = {name: [t for block in blocks for t in block[name]] for name in calls}
    seen, decisions = decoder_calls(model, adapter, batch)
    decoder_us = decoder_call_overhead_us(adapter.decoder, seen[0])
    with bare(model, adapter):
        base_bytes = held_bytes(model)
        base_parameters = sum(p.numel() for p in model.parameters())
    return {
        "skills": k,
        "reps": reps,
        "device": device,
        "routing_probe": adapter.routing_probe,
        "base_ms": 1e3 * statistics.median(times["base"]),
        "wrapped_ms": 1e3 * statistics.median(times["wrapped"]),
        "latency_ratio": paired_ratio(times["wrapped"], times["base"]),
        "block_ratios": [paired_ratio(block["wrapped"], block["base"]) for block in blocks],
        "latency_ratio_of_minimums": min(times["wrapped"]) / min(times["base"]),
        "decoder_calls_per_chunk": len(seen),
        "routing_decisions_per_chunk": decisions,
        "decoder_base_us": decoder_us["base"],
        "decoder_wrapped_us": decoder_us["wrapped"],
        "base_bytes": base_bytes,
        "wrapped_bytes": held_bytes(model),
        "bytes_ratio": held_bytes(model) / base_bytes,
        "base_parameters": base_parameters,
        "cuda_peak_ratio": peaks["wrapped"] / peaks["base"] if peaks["base"] else None,
    }


def measure(
    size: str, skills: list[int], reps: int, batch_size: int, workdir: Path, device: str, dtype: str = "float32"
) -> list[dict]:
    base = build(size, workdir, dtype)
    batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in inputs(base, batch_size).items()}
    return [
        {"size": size, "batch_size": batch_size, "dtype": dtype}
        | measure_skills(base, k, batch, reps, device, f"{size} K={k} batch {batch_size}")
        for k in skills
    ]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="*", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--skills", nargs="*", type=int, default=[0, 1, 4, 16])
    parser.add_argument("--batch-sizes", nargs="*", type=int, default=[1, 8])
    parser.add_argument("--reps", type=int, default=200)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="X-VLA's dtype option")
    parser.add_argument("--quick", action="store_true", help="tiny base, K = 0 and 16, batch 1, 5 reps (a smoke run)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/inference_overhead.json"))
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.skills, args.batch_sizes, args.reps = ["tiny"], [0, 16], [1], 6
    rows = []
    with tempfile.TemporaryDirectory() as workdir:
        for size in args.sizes:
            for batch_size in args.batch_sizes:
                rows += measure(size, args.skills, args.reps, batch_size, Path(workdir) / size, args.device, args.dtype)
    for row in rows:
        print(
            f"{row['size']:>5} batch {row['batch_size']} K={row['skills']:>2}: base {row['base_ms']:7.2f} ms,"
            f" wrapped {row['wrapped_ms']:7.2f} ms, ratio {row['latency_ratio']:.3f};"
            f" decoder {row['decoder_base_us']:.0f} → {row['decoder_wrapped_us']:.0f} µs"
            f" × {row['decoder_calls_per_chunk']}, {row['routing_decisions_per_chunk']} routing decision(s) per chunk;"
            f" bytes ratio {row['bytes_ratio']:.4f}"
        )
    write_json(
        args.out,
        {"machine": platform.processor() or platform.machine(), "threads": torch.get_num_threads(), "rows": rows},
    )


if __name__ == "__main__":
    main()
