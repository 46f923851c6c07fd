"""Gradient-pass throughput with 1 and 2 processes (CPU, gloo): the pre-skill G′ pass sharded across ranks and
all-reduced, the code path ``accelerate launch lerobot-train`` takes on GPUs.

    python -m orthoskill_bench.perf.scaling --out benchmarks/results/scaling.json

Each configuration is launched with ``torch.distributed.run --standalone`` (what ``accelerate launch`` runs for
multi-process jobs) on the same cores: 1 process × 2 threads, 1 process × 1 thread, 2 processes × 1 thread. Every
rank runs a warm-up pass, then the timed passes between barriers (frames read and preprocessed, forward, backward,
the all-reduce); throughput is the frames of all ranks over the slowest rank's time. The result of the 2-process
pass is checked against the 1-process one (same mean gradient, to float tolerance).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from orthoskill_bench.common import SIZES, build_xvla, write_json


def worker(base: Path, data: Path, out: Path, batches: int, repeats: int) -> None:
    import torch
    import torch.distributed as dist
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from safetensors.torch import save_file

    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
    from lerobot_policy_orthoskill.stage import GradientPassData

    dist.init_process_group("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    meta = LeRobotDatasetMetadata("orthoskill/flip", root=data)
    # grad_cache_mb=0: every pass reads its frames, as the pre-skill pass does
    config = OrthoSkillConfig(base_path=str(base), lora_rank=8, grad_max_batches=batches, grad_cache_mb=0, device="cpu")
    policy = OrthoSkillPolicy(config)
    stage = GradientPassData(policy.config, meta)
    policy._gradient_pass("pre", stage, shard=True)  # warm-up: dataset open, first-call allocations
    seconds = []
    for _ in range(repeats):
        dist.barrier()
        started = time.perf_counter()
        gradients = policy._gradient_pass("pre", stage, shard=True)
        dist.barrier()
        seconds.append(time.perf_counter() - started)
    if rank == 0:
        frames = sum(len(b) for b in stage.batch_indices())
        out.write_text(
            json.dumps(
                {
                    "world_size": world,
                    "threads": torch.get_num_threads(),
                    "frames": frames,
                    "seconds": seconds,
                    "frames_per_s": frames / min(seconds),
                }
            )
        )
        save_file({k: v.contiguous() for k, v in gradients.items()}, str(out.with_suffix(".safetensors")))
    dist.destroy_process_group()


def launch(processes: int, threads: int, base: Path, data: Path, out: Path, batches: int, repeats: int) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1"}
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        f"--nproc_per_node={processes}",
        "--standalone",
        __file__,
        "--worker",
        str(base),
        str(data),
        str(out),
        str(batches),
        str(repeats),
    ]
    result = subprocess.run(command, capture_output=True, text=True, env=env, check=False)
    if result.returncode != 0:
        raise RuntimeError(f"{processes}-process run failed:\n{result.stderr[-4000:]}")
    return json.loads(out.read_text())


def main(argv: list[str] | None = None) -> None:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--worker":
        base, data, out, batches, repeats = sys.argv[2:7]
        return worker(Path(base), Path(data), Path(out), int(batches), int(repeats))
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="*", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--batches", type=int, default=16, help="gradient batches of 8 frames per pass (all ranks)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/scaling.json"))
    args = parser.parse_args(argv)
    import torch
    from safetensors.torch import load_file

    from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset, write_xvla_base

    layouts = [(1, 2), (1, 1), (2, 1)]  # (processes, threads per process)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data = root / "flip"
        write_skill_dataset(data, "flip", episodes=4, frames=40)
        for size in args.sizes:
            base = write_xvla_base(build_xvla(size, root / size), root / size / "base")
            rows = []
            for processes, threads in layouts:
                out = root / f"{size}_{processes}x{threads}.json"
                row = launch(processes, threads, base, data, out, args.batches, args.repeats)
                row.update({"size": size, "processes": processes, "threads_per_process": threads})
                rows.append(row)
                print(
                    f"{size:>5}: {processes} process(es) × {threads} thread(s): {row['frames_per_s']:.1f} frames/s "
                    f"(best of {args.repeats}: {min(row['seconds']):.2f} s for {row['frames']} frames)"
                )
            single = load_file(root / f"{size}_1x2.safetensors")
            double = load_file(root / f"{size}_2x1.safetensors")
            error = max(
                ((single[k] - double[k]).abs().max() / single[k].abs().max().clamp_min(1e-12)).item() for k in single
            )
            by = {(r["processes"], r["threads_per_process"]): r["frames_per_s"] for r in rows}
            results.append(
                {
                    "size": size,
                    "rows": rows,
                    "max_relative_gradient_difference_2_vs_1": error,
                    "speedup_2x1_vs_1x2": by[(2, 1)] / by[(1, 2)],
                    "speedup_2x1_vs_1x1": by[(2, 1)] / by[(1, 1)],
                }
            )
            print(
                f"{size:>5}: 2×1 vs 1×2 speed-up {results[-1]['speedup_2x1_vs_1x2']:.2f}, vs 1×1 "
                f"{results[-1]['speedup_2x1_vs_1x1']:.2f}; gradients agree to {error:.1e} (relative)"
            )
    write_json(
        args.out,
        {"machine": platform.machine(), "cpu_count": os.cpu_count(), "torch": torch.__version__, "results": results},
    )


if __name__ == "__main__":
    main()
