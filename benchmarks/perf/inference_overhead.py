"""Inference overhead of the orthoskill wrapper: ``predict_action_chunk`` of the wrapped policy vs the bare base,
same weights and inputs, at K = 0, 1, 4, 16 skills, on a tiny and a mid-size LeRobot X-VLA.

    python -m orthoskill_bench.perf.inference_overhead --out benchmarks/results/inference_overhead.json

The wrapped model is the base with its decoder replaced by the MoE decoder holding K experts and K routing
bases (random orthonormal, as after K skills). Merged adapters change weight values only, so the rest of the
model is the base's computation. Calls alternate between the two models (this machine is noisy), and the ratio
is the median of per-pair ratios. The decoder alone is also timed per call, which isolates the router and expert.
Memory: the parameter + buffer bytes each model holds, and, on CUDA, the peak allocated during a call.
"""

from __future__ import annotations

import argparse
import copy
import platform
import statistics
import tempfile
import time
from pathlib import Path

import torch

from orthoskill_bench.common import SIZES, build_xvla, interleaved_timings, paired_ratio, write_json


def build(size: str, workdir: Path):
    return build_xvla(size, workdir)


def wrap(base, skills: int, n_basis: int = 3):
    from lerobot_orthoskill import OrthoSkillAdapter
    from lerobot_policy_orthoskill.role_maps import resolve_roles

    wrapped = copy.deepcopy(base)
    role_map, min_dims = resolve_roles("xvla", wrapped)
    adapter = OrthoSkillAdapter.from_role_map(wrapped, role_map, min_dims, rank=4, n_basis=n_basis)
    generator = torch.Generator().manual_seed(skills)
    for _ in range(skills):
        index = adapter.decoder.add_expert()
        with torch.no_grad():
            adapter.decoder.experts[index].normal_(0, 1e-3, generator=generator)
        basis, _ = torch.linalg.qr(torch.randn(adapter.decoder.in_features, n_basis, generator=generator))
        adapter.decoder.set_routing_basis(index, basis)
    return wrapped.eval()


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
    cuda = torch.cuda.is_available()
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


def decoder_call_overhead_us(base, wrapped, batch, reps: int = 2000) -> dict:
    """The velocity decoder alone, on the features it sees in one ``predict_action_chunk``: median µs per call of
    the base decoder and of the wrapped one (router + expert), and how many calls a chunk makes."""
    base_decoder = base.model.transformer.action_decoder
    wrapped_decoder = wrapped.model.transformer.action_decoder
    seen = []
    handle = base_decoder.register_forward_hook(lambda module, args, out: seen.append(args))
    try:
        timed_call(base, batch)
    finally:
        handle.remove()
    args = seen[0]
    result = {"calls": len(seen)}
    with torch.no_grad():
        for name, module in (("base", base_decoder), ("wrapped", wrapped_decoder)):
            for _ in range(100):
                module(*args)
            samples = []
            for _ in range(reps):
                start = time.perf_counter()
                module(*args)
                samples.append(time.perf_counter() - start)
            result[name] = 1e6 * statistics.median(samples)
    return result


def measure(size: str, skills: list[int], reps: int, batch_size: int, workdir: Path) -> list[dict]:
    device = "cuda" if torch.cuda.is_available() else "cpu"
    base = build(size, workdir).to(device)
    batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in inputs(base, batch_size).items()}
    rows = []
    for k in skills:
        wrapped = wrap(base.cpu(), k).to(device)
        base.to(device)
        peaks = {"base": 0, "wrapped": 0}

        def call(name: str, model, peaks: dict[str, int]):
            def timed() -> float:
                seconds, peak = timed_call(model, batch)
                peaks[name] = max(peaks[name], peak or 0)
                return seconds

            return timed

        calls = {"base": call("base", base, peaks), "wrapped": call("wrapped", wrapped, peaks)}
        times = interleaved_timings(calls, reps=reps, warmup=3, progress=f"{size} K={k}")
        base_ms, wrapped_ms = (1e3 * statistics.median(times[n]) for n in ("base", "wrapped"))
        decoder_us = decoder_call_overhead_us(base, wrapped, batch)
        rows.append(
            {
                "size": size,
                "skills": k,
                "batch_size": batch_size,
                "reps": reps,
                "device": device,
                "base_ms": base_ms,
                "wrapped_ms": wrapped_ms,
                "latency_ratio": paired_ratio(times["wrapped"], times["base"]),
                "latency_ratio_of_minimums": min(times["wrapped"]) / min(times["base"]),
                "decoder_calls_per_chunk": decoder_us["calls"],
                "decoder_base_us": decoder_us["base"],
                "decoder_wrapped_us": decoder_us["wrapped"],
                "base_bytes": held_bytes(base),
                "wrapped_bytes": held_bytes(wrapped),
                "bytes_ratio": held_bytes(wrapped) / held_bytes(base),
                "base_parameters": sum(p.numel() for p in base.parameters()),
                "cuda_peak_ratio": peaks["wrapped"] / peaks["base"] if peaks["base"] else None,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="*", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--skills", nargs="*", type=int, default=[0, 1, 4, 16])
    parser.add_argument("--reps", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/inference_overhead.json"))
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    rows = []
    with tempfile.TemporaryDirectory() as workdir:
        for size in args.sizes:
            rows += measure(size, args.skills, args.reps, args.batch_size, Path(workdir) / size)
    for row in rows:
        print(
            f"{row['size']:>5} K={row['skills']:>2}: base {row['base_ms']:7.2f} ms,"
            f" wrapped {row['wrapped_ms']:7.2f} ms,"
            f" ratio {row['latency_ratio']:.3f}; decoder {row['decoder_base_us']:.0f} → {row['decoder_wrapped_us']:.0f}"
            f" µs × {row['decoder_calls_per_chunk']}; bytes ratio {row['bytes_ratio']:.4f}"
            f" ({row['base_parameters']:,} base params)"
        )
    write_json(args.out, {"machine": platform.processor() or platform.machine(), "rows": rows})


if __name__ == "__main__":
    main()
