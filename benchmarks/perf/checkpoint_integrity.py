"""What verifying a checkpoint costs on load, at X-VLA-0.9B scale: the model file's digest (xxh3-128, the one a load
checks; crc32 and sha256 beside it for comparison) and the subspace bases' orthonormality check, against loading the
same weights with the plugin's own ``checkpoint.load_weights``.

    python -m orthoskill_bench.perf.checkpoint_integrity --out benchmarks/results/checkpoint_integrity.json

The weights: LeRobot's X-VLA with Florence-2-large's shapes (:mod:`~orthoskill_bench.perf.svd`), built on the meta
device, materialized with random float32 values and written with safetensors as a save writes them. The bases: one per
layer the role map adapts, spanning a quarter of its input space (as ``perf.svd`` assumes after a few skills). Every
timing is the best of ``--repeats``, warm (the file in the page cache: the worst case for the ratio, since the load
then costs least) and cold (the file dropped from the page cache with ``posix_fadvise(DONTNEED)`` before each run,
where the OS allows it: the digest's read then is the read the load would have done, so its pages are reused).
"""

from __future__ import annotations

import argparse
import hashlib
import mmap
import os
import platform
import tempfile
import time
import zlib
from collections.abc import Callable
from pathlib import Path

import torch
import xxhash

from orthoskill_bench.common import write_json

GB = 1e9


def mapped_digest(path: Path, digest: Callable[[memoryview], object]) -> None:
    with open(path, "rb") as handle, mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as view:
        digest(view)


DIGESTS = {
    "xxh3_128": lambda view: xxhash.xxh3_128_hexdigest(view),
    "crc32": lambda view: zlib.crc32(view),
    "sha256": lambda view: hashlib.sha256(view).hexdigest(),
}


def drop_from_page_cache(path: Path) -> bool:
    if not hasattr(os, "posix_fadvise"):
        return False
    with open(path, "rb") as handle:
        os.fsync(handle.fileno())
        os.posix_fadvise(handle.fileno(), 0, 0, os.POSIX_FADV_DONTNEED)
    return True


def best_of(fn: Callable[[], object], repeats: int, before: Callable[[], object] | None = None) -> float:
    best = float("inf")
    for _ in range(repeats):
        if before is not None:
            before()
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def xvla_09b() -> tuple[torch.nn.Module, float]:
    """The 0.9 B X-VLA of ``perf.svd`` built on the CPU as any ``from_pretrained`` builds it before loading the
    weights (LeRobot's own included), and the seconds that took."""
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    from orthoskill_bench.perf.svd import xvla_09b_config

    config = xvla_09b_config()
    torch.manual_seed(0)
    start = time.perf_counter()
    policy = XVLAPolicy(config)
    return policy, time.perf_counter() - start


def state_check_seconds(state_file: Path, repeats: int) -> dict[str, float]:
    """An ``orthoskill_state.safetensors`` with one basis per adapted layer (a quarter of its input space) at
    ``state_file``: reading it as a load does (bytes, then tensors), its digest, and the orthonormality check of
    every basis, with the probes a load uses and with the exact MᵀM they replace."""
    from safetensors.torch import load as load_safetensors
    from safetensors.torch import save as save_safetensors

    from lerobot_orthoskill.files import bytes_digest
    from lerobot_orthoskill.subspace import orthonormality_defect, orthonormality_error
    from orthoskill_bench.perf.svd import adapted_layer_shapes

    shapes, _ = adapted_layer_shapes()
    generator = torch.Generator().manual_seed(0)
    bases_by_width: dict[int, torch.Tensor] = {}
    tensors = {}
    for index, ((d_in, _), count) in enumerate(sorted(shapes.items())):
        if d_in not in bases_by_width:
            bases_by_width[d_in] = torch.linalg.qr(torch.randn(d_in, d_in // 4, generator=generator))[0].contiguous()
        for copy in range(count):
            tensors[f"subspace/layer{index}.{copy}"] = bases_by_width[d_in].clone()
    state_file.write_bytes(save_safetensors(tensors))

    def read() -> dict[str, torch.Tensor]:
        return load_safetensors(state_file.read_bytes())

    def check(rule) -> None:
        for basis in tensors.values():
            rule(basis)

    read()
    return {
        "layers": len(tensors),
        "state_file_gb": state_file.stat().st_size / GB,
        "read_s": best_of(read, repeats),
        "digest_s": best_of(lambda: bytes_digest(state_file.read_bytes()), repeats)
        - best_of(state_file.read_bytes, repeats),
        "probe_check_s": best_of(lambda: check(orthonormality_defect), repeats),
        "exact_gram_check_s": best_of(lambda: check(orthonormality_error), 1),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workdir", type=Path, default=None, help="where the 3.6 GB model file is written (a temp)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/checkpoint_integrity.json"))
    args = parser.parse_args(argv)

    import safetensors.torch

    from lerobot_orthoskill.files import file_digest
    from lerobot_policy_orthoskill import checkpoint

    print("building the 0.9 B X-VLA ...", flush=True)
    policy, build_s = xvla_09b()
    parameters = sum(p.numel() for p in policy.parameters())
    with tempfile.TemporaryDirectory(dir=args.workdir) as workdir:
        print("timing the state file ...", flush=True)
        state = state_check_seconds(Path(workdir) / "orthoskill_state.safetensors", args.repeats)
        model_file = Path(workdir) / checkpoint.MODEL_FILE
        start = time.perf_counter()
        safetensors.torch.save_model(policy, str(model_file))
        save_s = time.perf_counter() - start
        size = model_file.stat().st_size
        save_digest_s = best_of(lambda: file_digest(model_file), args.repeats)

        def load() -> None:
            checkpoint.load_weights(policy, str(model_file))

        def verified_load() -> None:
            file_digest(model_file)
            checkpoint.load_weights(policy, str(model_file))

        print("timing warm ...", flush=True)
        load(), verified_load()  # warm the page cache and the allocator
        warm = {"load_s": best_of(load, args.repeats), "verified_load_s": best_of(verified_load, args.repeats)}
        digests = {name: best_of(lambda d=d: mapped_digest(model_file, d), args.repeats) for name, d in DIGESTS.items()}
        cold = None
        if drop_from_page_cache(model_file):
            print("timing cold ...", flush=True)

            def evict() -> None:
                drop_from_page_cache(model_file)

            cold = {
                "load_s": best_of(load, args.repeats, before=evict),
                "verified_load_s": best_of(verified_load, args.repeats, before=evict),
            }
    for timings in filter(None, (warm, cold)):
        timings["verify_share_of_load"] = (timings["verified_load_s"] - timings["load_s"]) / timings["load_s"]
    # what a load of such a checkpoint costs without verification (build the base, read the state, load the
    # weights warm) and what verification adds (the two digests and the bases' check)
    unverified = build_s + state["read_s"] + warm["load_s"]
    added = (warm["verified_load_s"] - warm["load_s"]) + state["digest_s"] + state["probe_check_s"]
    payload = {
        "command": "python -m orthoskill_bench.perf.checkpoint_integrity",
        "machine": {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads()},
        "parameters": parameters,
        "model_file_gb": size / GB,
        "build_s": build_s,
        "from_pretrained_without_verification_s": unverified,
        "verification_s": added,
        "verification_share_of_from_pretrained": added / unverified,
        "save_s": save_s,
        "digest_at_save_s": save_digest_s,
        "warm": warm,
        "cold": cold,
        "digest_ms_per_gb": {name: 1000 * seconds / (size / GB) for name, seconds in digests.items()},
        "state": {
            **state,
            "probe_ms_per_gb": 1000 * state["probe_check_s"] / state["state_file_gb"],
            "exact_ms_per_gb": 1000 * state["exact_gram_check_s"] / state["state_file_gb"],
        },
    }
    for name, value in payload["digest_ms_per_gb"].items():
        print(f"{name:>9}: {value:7.1f} ms/GB")
    for label, timings in (("warm", warm), ("cold", cold)):
        if timings:
            print(
                f"{label}: load_weights {timings['load_s']:.2f} s, with the digest {timings['verified_load_s']:.2f} s "
                f"(+{timings['verify_share_of_load']:.1%})"
            )
    print(
        f"state: {state['layers']} bases, {state['state_file_gb']:.2f} GB: read {state['read_s'] * 1000:.0f} ms, "
        f"digest {state['digest_s'] * 1000:.0f} ms, probes {state['probe_check_s'] * 1000:.0f} ms "
        f"(exact MᵀM {state['exact_gram_check_s'] * 1000:.0f} ms)"
    )
    print(
        f"from_pretrained: build {build_s:.1f} s + state + weights = {unverified:.1f} s; verification adds "
        f"{added:.2f} s ({added / unverified:.1%})"
    )
    write_json(args.out, payload)


if __name__ == "__main__":
    main()
