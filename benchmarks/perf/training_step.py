"""What orthoskill costs per training step: ``lerobot-train --policy.type=orthoskill`` against LeRobot's plain
``--peft.method_type=LORA`` on the same layers, rank, data and batch, on the tiny and a mid-size X-VLA.

    MUJOCO_GL=egl python -m orthoskill_bench.perf.training_step --out benchmarks/results/training_step.json

The stage is orthoskill-bench's default stage (quick preset: its first skill's demos, its warm tiny base; the mid base
is a random-init X-VLA with the same robot I/O), run through the real ``lerobot-train``, the two methods interleaved
``--repeats`` times. The per-step numbers are LeRobot's own: every ``--log_freq`` steps its log line reports the
window's mean ``updt_s`` (forward, backward, clip, optimizer step) and ``data_s`` (waiting for the dataloader); the
first window is warm-up and dropped. The ratio is orthoskill over LoRA per pair, then the median. The gradient passes
and SVDs are bookkeeping, outside the training loop (``perf.bookkeeping``). Then, in this process, a
``torch.profiler`` trace of ``--profile-steps`` training steps of each says where the step's time goes.

``--levers`` instead measures what the benchmark's cheaper-stage levers give one default stage (orthoskill's first
stage of the quick preset, gradient passes and save included), each configuration run alone on the machine:
LeRobot's plain ``lerobot-train`` against the bench's launcher (the column-select frame reads, each column's
selection made once; ``select_each_read``: the one-line fix alone, a selection per read), one dataloader worker
against none, one stage against two side by side (the bench's ``--jobs=2``). For each it records samples per
second of wall time and of CPU time (the process tree's user + system seconds, ``getrusage`` of the children), the
stage's fixed cost (its wall time less the training loop's), and the load average; the result is merged into
``--out`` under ``levers``::

    MUJOCO_GL=egl python -m orthoskill_bench.perf.training_step --levers --out benchmarks/results/training_step.json
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import sys
import tempfile
from pathlib import Path

import torch

from orthoskill_bench.common import write_json

_LOG = re.compile(r"updt_s:(?P<updt>[0-9.]+) data_s:(?P<data>[0-9.]+)")
METHODS = ("orthoskill", "seqlora")  # seqlora: LeRobot's own --peft.method_type=LORA stage


def mid_base(cfg, workdir: Path) -> Path:
    """A random-init mid-size X-VLA (hidden 512, depth 4) with the bench base's robot I/O and processors."""
    from orthoskill_bench.fixtures.tiny_bases import write_xvla_base
    from orthoskill_bench.run import build_bench_xvla

    policy = build_bench_xvla(cfg, workdir, cfg.seed, size="mid")
    return write_xvla_base(policy, workdir / "mid_base", embodiment_normalization=True)


def stage_commands(
    size: str, workdir: Path, out: Path, steps: int, log_freq: int, preset: str = "quick", device: str = "cpu"
) -> tuple[dict, dict]:
    from orthoskill_bench.config import BenchConfig
    from orthoskill_bench.data import prepare_data
    from orthoskill_bench.methods import METHODS as ALL
    from orthoskill_bench.run import prepare_base
    from orthoskill_bench.train import adapted_layer_regex, common_args, stage_args

    cfg = BenchConfig(preset=preset, workdir=workdir, device=device)
    data = prepare_data(cfg)
    base = prepare_base(cfg, data) if size == "tiny" else mid_base(cfg, out)
    skill = cfg.skills[0]
    targets = adapted_layer_regex(base)
    commands = {}
    for name in METHODS:
        args = [
            *common_args(cfg, data.train(skill), out / name, steps),
            *stage_args(cfg, ALL[name], skill, None, base, targets),
        ]
        commands[name] = [a for a in args if not a.startswith("--log_freq=")] + [f"--log_freq={log_freq}"]
    stage = {
        "skill": skill,
        "steps": steps,
        "batch_size": cfg.batch_size,
        "lora_rank": cfg.lora_rank,
        "base": str(base),
        "device": device,
    }
    return commands, {**stage, "dataset": str(data.train(skill)[1])}


def step_times(log: str) -> dict:
    windows = [(float(m["updt"]), float(m["data"])) for m in _LOG.finditer(log)][1:]  # the first is warm-up
    if not windows:
        raise RuntimeError("no 'updt_s … data_s' line in the lerobot-train log: raise --steps or lower --log-freq")
    update = statistics.median(u for u, _ in windows)
    data = statistics.median(d for _, d in windows)
    return {"update_s": update, "data_s": data, "steps_per_s": 1.0 / (update + data), "windows": len(windows)}


def profile_steps(stage: dict, steps: int, top: int) -> dict:
    """torch.profiler over ``steps`` training steps of each method, in this process, on the same batches."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy
    from peft import LoraConfig, inject_adapter_in_model
    from torch.profiler import ProfilerActivity, profile

    from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
    from lerobot_policy_orthoskill.stage import GradientPassData

    meta = LeRobotDatasetMetadata(f"orthoskill/{stage['skill']}_train", root=stage["dataset"])
    rank = stage["lora_rank"]
    config = OrthoSkillConfig(
        base_path=stage["base"],
        skill=stage["skill"],
        lora_rank=rank,
        grad_batch_size=stage["batch_size"],
        grad_max_batches=steps + 2,  # the profiled steps' batches (the pass itself is perf.bookkeeping's)
        device=stage["device"],
    )
    ortho = OrthoSkillPolicy(config, dataset_meta=meta)
    device = stage["device"]
    batches = [
        {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
        for batch in GradientPassData(config, meta).batches(shard=False)
    ]
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.startswith("cuda") else [])
    lora = XVLAPolicy.from_pretrained(stage["base"]).to(device)
    targets = [layer.name for layer in ortho.adapter.layers]
    inject_adapter_in_model(LoraConfig(r=rank, lora_alpha=rank, target_modules=targets, lora_dropout=0.0), lora)
    lora.requires_grad_(False)
    for name, param in lora.named_parameters():
        param.requires_grad_("lora_" in name)
    models = {
        "orthoskill": (ortho, [p for p in ortho.parameters() if p.requires_grad]),
        "seqlora": (lora, [p for p in lora.parameters() if p.requires_grad]),
    }
    result = {}
    for name, (policy, params) in models.items():
        optimizer = torch.optim.AdamW(params, lr=1e-4)
        policy.train()

        def step(i, policy=policy, optimizer=optimizer):
            loss, _ = policy.forward(batches[i % len(batches)])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()

        for i in range(2):  # warm-up
            step(i)
        with profile(activities=activities) as prof:
            for i in range(steps):
                step(i)
        events = [e for e in prof.key_averages() if not e.key.startswith("ProfilerStep")]
        total = sum(e.self_cpu_time_total for e in events)
        ops = sorted(events, key=lambda e: -e.self_cpu_time_total)[:top]
        result[name] = {
            "cpu_s_per_step": total / 1e6 / steps,
            "top_ops_by_self_cpu": [
                {"op": e.key, "share": round(e.self_cpu_time_total / total, 4), "calls_per_step": e.count / steps}
                for e in ops
            ],
        }
    return result


#: (name, entry module, dataloader workers, stages side by side)
LEVERS = (
    ("lerobot_train_workers1", "lerobot.scripts.lerobot_train", 1, 1),
    ("launcher_workers1", "orthoskill_bench.lerobot_train_compat", 1, 1),
    ("select_each_read_workers0", "orthoskill_bench.perf.launcher_select_each_read", 0, 1),
    ("launcher_workers0", "orthoskill_bench.lerobot_train_compat", 0, 1),
    ("lerobot_train_workers1_x2", "lerobot.scripts.lerobot_train", 1, 2),
    ("launcher_workers1_x2", "orthoskill_bench.lerobot_train_compat", 1, 2),
    ("select_each_read_workers0_x2", "orthoskill_bench.perf.launcher_select_each_read", 0, 2),
    ("launcher_workers0_x2", "orthoskill_bench.lerobot_train_compat", 0, 2),
)


def _timed_stages(entry: str, commands: list[list[str]], logs: list[Path]) -> dict:
    """Run the stages side by side (one torch thread each); wall and CPU seconds of the whole group."""
    import resource
    import subprocess
    import time

    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1", "WANDB_MODE": "disabled"}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.perf_counter()
    handles = [log.open("w") for log in logs]
    procs = [
        subprocess.Popen([sys.executable, "-m", entry, *c], stdout=h, stderr=subprocess.STDOUT, env=env)
        for c, h in zip(commands, handles, strict=True)
    ]
    load = []
    while any(p.poll() is None for p in procs):
        load.append(os.getloadavg()[0])
        time.sleep(1)
    wall = time.perf_counter() - started
    for h in handles:
        h.close()
    if any(p.returncode for p in procs):
        raise RuntimeError(f"a stage failed: see {logs}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    # (wall_s is read to within the 1 s poll)
    return {"wall_s": wall, "cpu_s": cpu, "load_avg_1min_median": statistics.median(load) if load else None}


def measure_levers(workdir: Path, steps: int, log_freq: int, preset: str = "quick") -> dict:
    """What each lever gives one default stage (see the module docstring)."""
    from orthoskill_bench.config import BenchConfig
    from orthoskill_bench.data import prepare_data
    from orthoskill_bench.methods import METHODS as ALL
    from orthoskill_bench.run import prepare_base
    from orthoskill_bench.train import adapted_layer_regex, common_args, stage_args

    cfg = BenchConfig(preset=preset, workdir=workdir)
    data = prepare_data(cfg)
    base = prepare_base(cfg, data)
    skill = cfg.skills[0]
    targets = adapted_layer_regex(base)
    results = {}
    with tempfile.TemporaryDirectory(prefix="levers_") as tmp:
        for name, entry, workers, side_by_side in LEVERS:
            commands, logs = [], []
            for k in range(side_by_side):
                run = Path(tmp) / f"{name}_{k}"
                args = [
                    *common_args(cfg, data.train(skill), run, steps),
                    *stage_args(cfg, ALL["orthoskill"], skill, None, base, targets),
                ]
                args = [a for a in args if not a.startswith(("--log_freq=", "--num_workers="))]
                commands.append([*args, f"--log_freq={log_freq}", f"--num_workers={workers}"])
                logs.append(Path(tmp) / f"{name}_{k}.log")
            timing = _timed_stages(entry, commands, logs)
            loops = [step_times(log.read_text()) for log in logs]
            samples = steps * cfg.batch_size * side_by_side
            loop_s = statistics.mean(steps / loop["steps_per_s"] for loop in loops)
            results[name] = {
                "entry": entry,
                "num_workers": workers,
                "stages_side_by_side": side_by_side,
                **timing,
                "samples": samples,
                "samples_per_wall_s": samples / timing["wall_s"],
                "samples_per_cpu_s": samples / timing["cpu_s"],
                "training_loop_s": loop_s,
                "fixed_s_per_stage": timing["wall_s"] - loop_s,
                "loop": loops,
            }
            print(name, {k: round(v, 2) for k, v in results[name].items() if isinstance(v, float)}, flush=True)
    base_name = LEVERS[0][0]
    for name in results:
        results[name]["cpu_speedup_vs_lerobot_train"] = (
            results[name]["samples_per_cpu_s"] / results[base_name]["samples_per_cpu_s"]
        )
        results[name]["wall_speedup_vs_lerobot_train"] = (
            results[name]["samples_per_wall_s"] / results[base_name]["samples_per_wall_s"]
        )
    return {
        "stage": {"preset": preset, "skill": skill, "method": "orthoskill", "steps": steps, "batch": cfg.batch_size},
        "configurations": results,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path("outputs/orthoskill-bench"))
    parser.add_argument("--sizes", nargs="+", default=["tiny", "mid"], choices=["tiny", "mid"])
    parser.add_argument("--steps", type=int, default=150, help="the bench's default stage length")
    parser.add_argument("--log-freq", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--profile-steps", type=int, default=10)
    parser.add_argument("--top", type=int, default=8)
    parser.add_argument("--preset", default="quick", help="the orthoskill-bench preset whose stage is timed")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--quick", action="store_true", help="the smoke preset's data, tiny base, 30 steps, once")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/training_step.json"))
    parser.add_argument("--levers", action="store_true", help="measure the cheaper-stage levers instead (see above)")
    args = parser.parse_args(argv)
    if args.levers:
        import json

        os.environ.setdefault("MUJOCO_GL", "egl")
        payload = json.loads(args.out.read_text()) if args.out.exists() else {}
        steps = 30 if args.quick else args.steps
        preset = "smoke" if args.quick else args.preset
        payload["levers"] = {
            "command": "python -m orthoskill_bench.perf.training_step "
            + " ".join(argv if argv is not None else sys.argv[1:]),
            "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__},
            **measure_levers(args.workdir.resolve(), steps, args.log_freq, preset),
        }
        write_json(args.out, payload)
        return
    if args.quick:
        args.preset, args.sizes, args.steps, args.log_freq, args.repeats, args.profile_steps = (
            "smoke",
            ["tiny"],
            30,
            5,
            1,
            2,
        )
    os.environ.setdefault("MUJOCO_GL", "egl")
    from orthoskill_bench.train import run_lerobot_train

    result = {
        "machine": {"cpu_count": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__},
        "command": "python -m orthoskill_bench.perf.training_step "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "sizes": {},
    }
    with tempfile.TemporaryDirectory(prefix="training_step_") as tmp:
        for size in args.sizes:
            out = Path(tmp) / size
            out.mkdir(parents=True)
            commands, stage = stage_commands(
                size, args.workdir.resolve(), out, args.steps, args.log_freq, args.preset, args.device
            )
            pairs = []
            for repeat in range(args.repeats):
                pair = {}
                for name, command in commands.items():
                    run = out / f"{name}_{repeat}"
                    command = [a if not a.startswith("--output_dir=") else f"--output_dir={run}" for a in command]
                    log = out / f"{name}_{repeat}.log"
                    run_lerobot_train(command, log, threads=torch.get_num_threads())
                    pair[name] = step_times(log.read_text())
                pair["update_ratio"] = pair["orthoskill"]["update_s"] / pair["seqlora"]["update_s"]
                pair["step_ratio"] = pair["seqlora"]["steps_per_s"] / pair["orthoskill"]["steps_per_s"]
                pairs.append(pair)
                print(size, repeat, {k: round(pair[k], 3) for k in ("update_ratio", "step_ratio")}, flush=True)
            result["sizes"][size] = {
                "stage": {k: v for k, v in stage.items() if k not in ("base", "dataset")},
                "pairs": pairs,
                "median_update_ratio": statistics.median(p["update_ratio"] for p in pairs),
                "median_step_ratio": statistics.median(p["step_ratio"] for p in pairs),
                "dataloader_share": {
                    name: statistics.median(
                        p[name]["data_s"] / (p[name]["data_s"] + p[name]["update_s"]) for p in pairs
                    )
                    for name in METHODS
                },
                "profile": profile_steps(stage, args.profile_steps, args.top),
            }
    write_json(args.out, result)


if __name__ == "__main__":
    main()
