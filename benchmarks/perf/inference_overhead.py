"""Inference overhead of the orthoskill wrapper: ``predict_action_chunk`` of the wrapped policy vs the bare base,
same weights and inputs, at K = 0, 1, 4, 16 skills, on a tiny and a mid-size LeRobot X-VLA, at batch 1 and 8; and
at real size (``--sizes smolvla_real xvla_0.9b``: SmolVLA at ``lerobot/smolvla_base``'s shapes, 450 M, and X-VLA at
X-VLA-0.9B's, random init, built offline).

    python -m orthoskill_bench.perf.inference_overhead --out benchmarks/results/inference_overhead.json
    python -m orthoskill_bench.perf.inference_overhead --sizes smolvla_real xvla_0.9b --batch-sizes 1 \
        --skills 0 4 16 --reps 12 --warmup 1 --out benchmarks/results/inference_overhead_real_size.json

The wrapped model is the base with the plugin's default decoder (``--policy.routing=affine`` on frozen features,
``routing_rank=16``) holding K experts, K routing bases and K feature statistics (random, as after K skills), and the
default recipe's routed ActionHead adapters (``--policy.skill_adapters=action_head``, rank 16): K adapters per
ActionHead layer, the chosen skill's folded in once per decision (``--skill-adapters none``: the paper's recipe, the
decoder bank alone). The VLM's merged adapters change weight values only, so the rest of the model is the base's
computation.

How it is timed. One model object is measured in both states: *bare* (the base decoder put back in place of the
MoE decoder, the router's probe hook removed) and *wrapped*; the switch happens between calls, outside the timed
region. Every other weight is the same tensor in the same memory in both states: comparing two copies of a model
instead was measured to differ by up to 1.5 % with nothing different but where their tensors live. Calls alternate
(this machine is noisy), in three blocks, and the ratio is the median of per-pair ratios over all of them (each
block's ratio is kept too, as a measure of the machine's drift). The decoder alone is also timed per call
(later calls of a chunk, served by the chunk's plan) and the router's decisions per chunk are counted. Memory: the
parameter + buffer bytes in each state, and, on CUDA, the peak allocated during a call.

``in_chunk_ratio``: the places where the states compute differently (the module at the decoder's name, the routing
probe's pre-hooks, each routed ActionHead layer against the plain linear layer) are timed inside real chunks by
hooks of their own, and their extra milliseconds are put over the base's chunk. A routed layer's time is split into
its matmul (``torch.nn.functional.linear``, timed by a stand-in while the layer runs: the same op on a weight of the
same shape in both states) and the rest (the wrapper's dispatch, routing and any fold); the sum leaves the matmuls
out, whose chunk-to-chunk noise at real size is several per cent (the JSON keeps their medians). At real size a chunk
takes seconds and two chunks of the same state differ by several per cent on this machine, far more than the
wrapper's cost, so the end-to-end ratio cannot resolve 1 %; this one can. ``fold_ms_per_skill_change``: what a chunk
whose decision changes skill pays once more, every routed layer's and the decoder's fold (``skill_change_ratio``
puts it over the base's chunk). On CUDA the hooks time the launches, not the kernels: there the end-to-end ratio is
the measure.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import platform
import statistics
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
from orthoskill_bench.common import SIZES, build_xvla, interleaved_timings, paired_ratio, write_json

#: The plugin's defaults, read from its config: principal directions per skill of the affine rule
#: (``--policy.routing_rank``) and the rank of each skill's routed ActionHead adapters
#: (``--policy.skill_adapter_rank``).
_DEFAULTS = {field.name: field.default for field in dataclasses.fields(OrthoSkillConfig)}
ROUTING_RANK = _DEFAULTS["routing_rank"]
SKILL_ADAPTER_RANK = _DEFAULTS["skill_adapter_rank"]
#: Each row's calls are timed in this many interleaved blocks (the ratio pools every pair).
BLOCKS = 3


#: Real-size bases, random init, built offline (:func:`build`): SmolVLA at smolvla_base's shapes, X-VLA at 0.9 B's.
REAL_SIZES = ("smolvla_real", "xvla_0.9b")


def build(size: str, workdir: Path, dtype: str = "float32"):
    """The base of ``size`` (an X-VLA of :data:`SIZES`, or one of :data:`REAL_SIZES`) in eval mode; X-VLA in
    LeRobot's ``dtype`` (its config's option: ``float32`` or ``bfloat16``)."""
    if size == "smolvla_real":
        from orthoskill_bench.fixtures.other_bases import build_real_size_smolvla

        if dtype != "float32":
            raise ValueError(f"--dtype={dtype}: SmolVLA has no dtype option; measure it with --dtype=float32")
        torch.manual_seed(0)
        return build_real_size_smolvla(workdir).eval()
    if size == "xvla_0.9b":
        from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

        from orthoskill_bench.fixtures.tiny_bases import write_word_tokenizer
        from orthoskill_bench.perf.svd import xvla_09b_config

        config = xvla_09b_config()
        config.tokenizer_name = str(write_word_tokenizer(Path(workdir) / "tokenizer"))
        config.dtype = dtype
        torch.manual_seed(0)
        return XVLAPolicy(config).eval()
    return build_xvla(size, workdir, dtype=dtype)


def wrap(
    base,
    skills: int,
    n_basis: int = 3,
    rule: str = "affine",
    routing_rank: int = ROUTING_RANK,
    skill_adapters: str = "action_head",
):
    """A copy of ``base`` with the plugin's default decoder (``--policy.routing=affine``, ``routing_features=probe``)
    holding ``skills`` experts with routing bases and statistics, and (``skill_adapters``) each skill's routed
    adapters on those roles' layers, as after that many skills → ``(model, adapter)``."""
    from lerobot_orthoskill import OrthoSkillAdapter
    from lerobot_policy_orthoskill.modeling_orthoskill import ROUTED_ROLES
    from lerobot_policy_orthoskill.role_maps import resolve_roles

    wrapped = copy.deepcopy(base)
    role_map, min_dims = resolve_roles(base.config.type, wrapped)
    adapter = OrthoSkillAdapter.from_role_map(
        wrapped,
        role_map,
        min_dims,
        rank=4,
        n_basis=n_basis,
        routing_rule=rule,
        routing_rank=routing_rank,
        routing_features="probe",
        routed_roles=ROUTED_ROLES[skill_adapters],
        routed_rank=SKILL_ADAPTER_RANK,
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
        for spec in adapter.routed_layers:
            layer = wrapped.get_submodule(spec.name)
            down, _ = torch.linalg.qr(torch.randn(spec.in_features, SKILL_ADAPTER_RANK, generator=generator))
            slot = layer.add_slot(down)
            with torch.no_grad():
                layer.lora_B[slot].normal_(0, 1e-3, generator=generator)
    return wrapped.eval(), adapter


@contextmanager
def bare(model, adapter):
    """``model`` as the plain base for the block: its own decoder back in place, the router's probe hook off."""
    from lerobot_orthoskill.surgery import replace_submodule

    decoder = adapter.decoder
    routed = {spec.name: model.get_submodule(spec.name) for spec in adapter.routed_layers}
    replace_submodule(model, adapter.decoder_name, decoder.base)
    for name, layer in routed.items():
        replace_submodule(model, name, layer.base_layer)
    if adapter._probe_handle is not None:
        adapter._probe_handle.remove()
        adapter._probe_handle = None
    try:
        yield model
    finally:
        replace_submodule(model, adapter.decoder_name, decoder)
        for name, layer in routed.items():
            replace_submodule(model, name, layer)
        adapter._attach_probe()


def inputs(policy, batch_size: int):
    """A preprocessed batch of random images and state, through the base's own LeRobot processors."""
    from lerobot.policies.factory import make_pre_post_processors

    cfg = policy.config
    pre, _ = make_pre_post_processors(cfg)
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


@contextmanager
def spans_of(module, around_pre_hooks: bool = False):
    """Seconds of each forward call of ``module`` (``around_pre_hooks``: of its forward pre-hooks alone), by a
    first and a last hook of its own; yields the list they fill."""
    spans: list[float] = []
    starts: list[float] = []
    first = module.register_forward_pre_hook(lambda m, a: starts.append(time.perf_counter()), prepend=True)
    if around_pre_hooks:
        last = module.register_forward_pre_hook(lambda m, a: spans.append(time.perf_counter() - starts.pop()))
    else:
        last = module.register_forward_hook(lambda m, a, o: spans.append(time.perf_counter() - starts.pop()))
    try:
        yield spans
    finally:
        first.remove()
        last.remove()


@contextmanager
def linear_seconds_inside(modules) -> Iterator[list[float]]:
    """Seconds spent in ``torch.nn.functional.linear`` while any of ``modules`` runs (their matmuls: a plain
    ``nn.Linear`` and a routed layer both end in one such call), by a timing stand-in for the function; yields the
    list it fills."""
    inside = [0]
    seconds: list[float] = []
    linear = torch.nn.functional.linear

    def timed_linear(*args, **kwargs):
        if not inside[0]:
            return linear(*args, **kwargs)
        start = time.perf_counter()
        out = linear(*args, **kwargs)
        seconds.append(time.perf_counter() - start)
        return out

    def enter(module, args) -> None:
        inside[0] += 1

    def leave(module, args, output) -> None:
        inside[0] -= 1

    handles = [h for m in modules for h in (m.register_forward_pre_hook(enter), m.register_forward_hook(leave))]
    torch.nn.functional.linear = timed_linear
    try:
        yield seconds
    finally:
        torch.nn.functional.linear = linear
        for handle in handles:
            handle.remove()


def chunk_differences_ms(model, adapter, batch, chunks: int) -> dict[str, dict[str, float]]:
    """Milliseconds per chunk, timed inside real chunks, of the places where the wrapped model's computation
    differs from the base's: the module at the decoder's name (the routed decoder vs the base decoder), the routing
    probe's pre-hooks (the router's hook vs none), and the routed ActionHead layers against the plain linear layers,
    split into their matmul (``torch.nn.functional.linear``: the same op on a weight of the same shape in both
    states, the folded one when wrapped) and everything else the layer does (``skill_adapters``: the dispatch, the
    routing, any fold). Every other op is the base's own on the same tensors. Medians over ``chunks`` chunks per
    state, the states alternating."""
    parts = ("decoder", "probe_hook", "skill_adapters", "skill_adapter_matmuls")
    samples: dict[str, dict[str, list[float]]] = {state: {part: [] for part in parts} for state in ("base", "wrapped")}

    def one_chunk(state: str) -> None:
        decoder = model.get_submodule(adapter.decoder_name)
        probe = model.get_submodule(adapter.routing_probe) if adapter.routing_probe else None
        routed = [model.get_submodule(spec.name) for spec in adapter.routed_layers]
        with spans_of(decoder) as decoder_spans, contextlib.ExitStack() as stack:
            probe_spans = stack.enter_context(spans_of(probe, around_pre_hooks=True)) if probe is not None else []
            routed_spans = [stack.enter_context(spans_of(layer)) for layer in routed]
            matmuls = stack.enter_context(linear_seconds_inside(routed))
            adapter.forget_routing_context()  # as the policy does before each pass
            timed_call(model, batch)
        routed_ms = 1e3 * sum(sum(spans) for spans in routed_spans)
        samples[state]["decoder"].append(1e3 * sum(decoder_spans))
        samples[state]["probe_hook"].append(1e3 * sum(probe_spans))
        samples[state]["skill_adapters"].append(routed_ms - 1e3 * sum(matmuls))
        samples[state]["skill_adapter_matmuls"].append(1e3 * sum(matmuls))

    for _ in range(chunks):
        with bare(model, adapter):
            one_chunk("base")
        one_chunk("wrapped")
    return {
        state: {part: statistics.median(values) for part, values in parts.items()} for state, parts in samples.items()
    }


#: The in-chunk parts the wrapper's extra work is summed over: the matmuls are left out, being the same op on
#: same-shaped weights in both states (their medians are kept in the JSON: their noise is what the sum avoids).
WRAPPER_WORK = ("decoder", "probe_hook", "skill_adapters")


def fold_ms(model, adapter) -> float:
    """Milliseconds to fold the chosen skill into every routed layer and the decoder from scratch: what a chunk
    whose decision changes skill pays once, before its calls run on the folded weights (a skill usually keeps the
    robot for many chunks, so a steady chunk pays nothing)."""
    from lerobot_orthoskill.decoder import FOLDS

    decoder = adapter.decoder
    slot = decoder.last_decision.single_expert() if decoder.last_decision is not None else None
    if slot is None:
        return 0.0
    routed = [model.get_submodule(spec.name) for spec in adapter.routed_layers]
    fold = FOLDS.get(decoder._base_key)
    start = time.perf_counter()
    with torch.no_grad():
        for layer in routed:
            layer._folded = None
            layer._folded_weight(slot)
        if fold is not None:
            decoder._folded = None
            decoder._folded_weight(fold, slot)
    return 1e3 * (time.perf_counter() - start)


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


def measure_skills(
    base, k: int, batch: dict, reps: int, device: str, label: str, warmup: int = 3, skill_adapters: str = "action_head"
) -> dict:
    """One row: the base with ``k`` skills' bank (decoder experts, and ``skill_adapters``' routed adapters), bare vs
    wrapped, on ``batch``."""
    model, adapter = wrap(base, k, skill_adapters=skill_adapters)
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
        interleaved_timings(calls, reps=max(1, reps // BLOCKS), warmup=warmup, progress=f"{label} ({i + 1}/{BLOCKS})")
        for i in range(BLOCKS)
    ]
    times = {name: [t for block in blocks for t in block[name]] for name in calls}
    seen, decisions = decoder_calls(model, adapter, batch)
    decoder_us = decoder_call_overhead_us(adapter.decoder, seen[0])
    inside = chunk_differences_ms(model, adapter, batch, chunks=max(3, reps // BLOCKS))
    base_ms = 1e3 * statistics.median(times["base"])
    extra_ms = sum(inside["wrapped"][part] - inside["base"][part] for part in WRAPPER_WORK)
    folding_ms = statistics.median(fold_ms(model, adapter) for _ in range(3))
    with bare(model, adapter):
        base_bytes = held_bytes(model)
        base_parameters = sum(p.numel() for p in model.parameters())
    wrapped_bytes = held_bytes(model)
    # the chosen skill's folded copy of each routed layer, kept while the decision stays (not a parameter)
    folded = [model.get_submodule(spec.name)._folded for spec in adapter.routed_layers]
    folded_bytes = sum(f[1].numel() * f[1].element_size() for f in folded if f is not None)
    routed_layers = len(adapter.routed_layers)
    routing_probe = adapter.routing_probe
    model = adapter = None  # a real-size copy is gigabytes (the timing closures hold these names): free it now
    return {
        "skills": k,
        "reps": reps,
        "device": device,
        "routing_probe": routing_probe,
        "base_ms": base_ms,
        "wrapped_ms": 1e3 * statistics.median(times["wrapped"]),
        "latency_ratio": paired_ratio(times["wrapped"], times["base"]),
        "block_ratios": [paired_ratio(block["wrapped"], block["base"]) for block in blocks],
        "latency_ratio_of_minimums": min(times["wrapped"]) / min(times["base"]),
        # the wrapper's own cost inside the chunk over the base's chunk: free of the chunk-to-chunk noise
        "in_chunk_ms": inside,
        "in_chunk_extra_ms": extra_ms,
        "in_chunk_ratio": 1 + extra_ms / base_ms,
        # once per change of skill (not per chunk): the folds, over the base's chunk
        "fold_ms_per_skill_change": folding_ms,
        "skill_change_ratio": 1 + (extra_ms + folding_ms) / base_ms,
        "decoder_calls_per_chunk": len(seen),
        "routing_decisions_per_chunk": decisions,
        "decoder_base_us": decoder_us["base"],
        "decoder_wrapped_us": decoder_us["wrapped"],
        "base_bytes": base_bytes,
        "wrapped_bytes": wrapped_bytes,
        "bytes_ratio": wrapped_bytes / base_bytes,
        "routed_layers": routed_layers,
        "folded_bytes": folded_bytes,
        "bytes_ratio_with_folds": (wrapped_bytes + folded_bytes) / base_bytes,
        "base_parameters": base_parameters,
        "cuda_peak_ratio": peaks["wrapped"] / peaks["base"] if peaks["base"] else None,
    }


def measure(
    size: str,
    skills: list[int],
    reps: int,
    batch_size: int,
    workdir: Path,
    device: str,
    dtype: str = "float32",
    warmup: int = 3,
    skill_adapters: str = "action_head",
) -> list[dict]:
    base = build(size, workdir, dtype)
    batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in inputs(base, batch_size).items()}
    return [
        {
            "size": size,
            "base": base.config.type,
            "batch_size": batch_size,
            "dtype": dtype,
            "skill_adapters": skill_adapters,
        }
        | measure_skills(base, k, batch, reps, device, f"{size} K={k} batch {batch_size}", warmup, skill_adapters)
        for k in skills
    ]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--sizes", nargs="*", default=list(SIZES), choices=[*SIZES, *REAL_SIZES], help="X-VLA sizes or real-size bases"
    )
    parser.add_argument("--skills", nargs="*", type=int, default=[0, 1, 4, 16])
    parser.add_argument("--batch-sizes", nargs="*", type=int, default=[1, 8])
    parser.add_argument("--reps", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=3, help="untimed rounds before each block")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"], help="X-VLA's dtype option")
    parser.add_argument(
        "--skill-adapters",
        default="action_head",
        choices=["action_head", "none", "all"],
        help="the routed adapters of the wrapped state: the default recipe's (action_head), the paper's (none)",
    )
    parser.add_argument("--quick", action="store_true", help="tiny base, K = 0 and 16, batch 1, 5 reps (a smoke run)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/inference_overhead.json"))
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.skills, args.batch_sizes, args.reps = ["tiny"], [0, 16], [1], 6
    rows = []
    with tempfile.TemporaryDirectory() as workdir:
        for size in args.sizes:
            for batch_size in args.batch_sizes:
                rows += measure(
                    size,
                    args.skills,
                    args.reps,
                    batch_size,
                    Path(workdir) / size,
                    args.device,
                    args.dtype,
                    args.warmup,
                    args.skill_adapters,
                )
    for row in rows:
        print(
            f"{row['size']:>5} batch {row['batch_size']} K={row['skills']:>2}: base {row['base_ms']:7.2f} ms,"
            f" wrapped {row['wrapped_ms']:7.2f} ms, ratio {row['latency_ratio']:.3f}"
            f" (in-chunk {row['in_chunk_ratio']:.4f}: {row['in_chunk_extra_ms']:+.3f} ms;"
            f" a skill change folds in {row['fold_ms_per_skill_change']:.2f} ms);"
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
