"""benchmarks/gpu.sh, the GPU machine's one command: every benchmark it names runs (on CPU, each script's smoke run)
and writes its JSON; bad arguments are refused before anything runs."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "benchmarks" / "gpu.sh"


def gpu_sh(*args: str, timeout: int = 60) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "2")}
    return subprocess.run(
        ["bash", str(SCRIPT), *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout
    )


def test_bad_arguments_are_refused_with_the_fix():
    done = gpu_sh("--devices=cuda")
    assert done.returncode == 2 and "unknown argument '--devices=cuda'" in done.stderr and "--device=" in done.stderr


@pytest.mark.skipif(
    __import__("torch").cuda.is_available(),
    reason="checks the refusal on a machine without CUDA; on a GPU machine the script would start the real run",
)
def test_cuda_without_a_gpu_says_what_to_do():
    done = gpu_sh()
    assert done.returncode == 2 and "torch sees no CUDA device" in done.stderr and "--device=cpu" in done.stderr


@pytest.mark.slow
def test_every_benchmark_runs_on_cpu_quick_and_writes_its_json(tmp_path):
    out = tmp_path / "results"
    done = gpu_sh("--device=cpu", "--quick", f"--out-dir={out}", f"--workdir={tmp_path / 'bench'}", timeout=1500)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    names = [
        "inference_overhead",
        "inference_overhead_bf16",
        "inference_overhead_real_size",
        "svd",
        "training_step",
        "bookkeeping",
    ]
    assert sorted(p.name for p in out.glob("*.json")) == sorted(f"{n}_cpu_quick.json" for n in names)
    results = {name: json.loads((out / f"{name}_cpu_quick.json").read_text()) for name in names}
    for name in ("inference_overhead", "inference_overhead_bf16", "inference_overhead_real_size"):
        rows = results[name]["rows"]
        assert {row["skills"] for row in rows} == {0, 16} and all(row["device"] == "cpu" for row in rows)
        assert all(row["routing_decisions_per_chunk"] == (1 if row["skills"] else 0) for row in rows)
    assert {row["dtype"] for row in results["inference_overhead_bf16"]["rows"]} == {"bfloat16"}
    assert results["svd"]["device"] == "cpu" and len(results["svd"]["rows"]) == 1
    assert results["training_step"]["sizes"]["tiny"]["median_update_ratio"] > 0
    assert results["bookkeeping"]["stage"]["device"] == "cpu" and "20" in results["bookkeeping"]["by_steps"]
    assert "gpu.sh: done in" in done.stdout
