"""The benchmark pipeline: demos → warm base → every method's stages → evaluations → metrics → report.

Each step is cached under ``--workdir`` by a hash of the settings it depends on (see :mod:`.config`), and each
finished piece (dataset, stage, one skill's evaluation) is committed atomically, so a killed run picks up at
the first unfinished piece. Method chains run ``--jobs`` at a time: each stage is its own ``lerobot-train``
process, and the torch work between stages (evaluations, IncLoRA's merge, EWC's Fisher) runs in a pool of
``--jobs`` worker processes, so a chain that evaluates never waits for another chain's evaluation and at most
``--jobs`` heavy processes run at once.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from . import keys, regularizers, warm_base
from .common import dump_json
from .config import BenchConfig, base_key, config_hash, training_key
from .data import IMAGE_DATASET_BACKEND, BenchData, prepare_data
from .methods import METHODS, Method, Regularizer, parse_regularizer, resolve
from .train import adapted_layer_regex, common_args, merge_peft_checkpoint, stage_args, train_stage

logger = logging.getLogger(__name__)


def base_features(cfg: BenchConfig):
    from lerobot.configs import FeatureType, PolicyFeature

    from lerobot_orthoskill_envs.env import state_dim

    image = PolicyFeature(FeatureType.VISUAL, (3, cfg.image_size, cfg.image_size))
    return {
        "observation.images.wrist": image,
        "observation.images.third_person": image,
        "observation.state": PolicyFeature(FeatureType.STATE, (state_dim(cfg.obs_type),)),
    }


def build_bench_xvla(cfg: BenchConfig, workdir: Path, seed: int, size: str = "tiny"):
    """A random-init X-VLA of ``size`` with the bench's robot I/O (its cameras and state, the 15-d action, its
    chunking); its tokenizer is written under ``workdir``."""
    from orthoskill_bench.common import size_overrides
    from orthoskill_bench.fixtures.tiny_bases import build_tiny_xvla

    return build_tiny_xvla(
        workdir,
        seed=seed,
        input_features=base_features(cfg),
        action_dim=15,
        chunk_size=cfg.chunk_size,
        n_action_steps=cfg.n_action_steps,
        max_state_dim=64,
        **size_overrides(size),
    )


def prepare_base(cfg: BenchConfig, data: BenchData) -> Path:
    """A small LeRobot X-VLA (random init, local tokenizer), warmed up with plain ``lerobot-train`` on the
    warm-up tasks — the stand-in for a pretrained base; every method starts from this checkpoint. A committed copy
    of this very base (:mod:`.warm_base`, keyed by the same hash) is installed instead of training it, unless
    ``--use_committed_base=false``."""
    from orthoskill_bench.fixtures.tiny_bases import write_xvla_base

    folder = cfg.workdir / "base" / config_hash(base_key(cfg))
    if cfg.use_committed_base:
        warm_base.install(cfg, folder, data)  # (nothing where the base is already here, or no valid copy exists)
    else:
        warm_base.discard(folder)  # a base installed here earlier is trained over; one trained here stays
    init = folder / "init"
    if not (init / "config.json").exists():
        policy = build_bench_xvla(cfg, folder, cfg.seed)
        partial = init.with_name(".init.partial")
        # X-VLA's LeRobot defaults normalize nothing (IDENTITY): the bundled robot's fixed normalization is
        # added to the pipelines instead of per-dataset statistics, which lerobot-train would swap at every stage
        write_xvla_base(policy, partial, embodiment_normalization=True)
        partial.rename(init)
    args = [
        f"--policy.path={init}",
        *common_args(cfg, data.warmup, folder / "warmup" / "run", cfg.warmup_steps, cfg.warmup_lr),
    ]
    # plain lerobot-train of X-VLA: none of this project's packages run in it (the envs reach it through the demos)
    record = train_stage(folder / "warmup", args, cfg.threads, key=lambda: keys.stage_key(args, cfg.threads, None, ()))
    return Path(record["checkpoint"])


# ---------------------------------------------------------------------- evaluation of one checkpoint
def eval_key(cfg: BenchConfig, checkpoint: Path | None = None, data: BenchData | None = None) -> dict[str, Any]:
    """What an evaluation's cells depend on: its settings, the evaluated weights (``checkpoint``), the held-out
    demos (``data``) and the sources it runs (the envs; the core and plugin for an orthoskill checkpoint)."""
    key: dict[str, Any] = {
        "v": 4,
        "rollouts": cfg.eval_rollouts,
        "seed": cfg.eval_seed,
        "frames": cfg.heldout_frames,
        "spread": cfg.spread,
        "image_size": cfg.image_size,
        "obs_type": str(cfg.obs_type),
        "device": cfg.device,
        "threads": cfg.threads,
    }
    if checkpoint is not None:
        orthoskill = (Path(checkpoint) / "orthoskill_state.json").exists()
        key["checkpoint"] = keys.checkpoint_digest(checkpoint)
        key["sources"] = keys.sources("envs", *(("core", "plugin") if orthoskill else ()))
    if data is not None:
        key["heldout"] = {s: keys.dataset_digest(data.heldout(s)[1]) for s in sorted(cfg.skills)}
    return key


def evaluate_checkpoint(
    cfg: BenchConfig,
    checkpoint: Path,
    skills: list[str],
    data: BenchData,
    cache: Path,
    oracle_experts: dict[str, int] | None = None,
    key: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Sim success and held-out action error of ``checkpoint`` on each of ``skills`` (and, with
    ``oracle_experts``, sim success with the router replaced by the given expert per skill)."""
    from .evaluate import heldout_action_error, sim_success

    key = eval_key(cfg, checkpoint, data) if key is None else key
    result = json.loads(cache.read_text()) if cache.exists() else {}
    if result and result.get("key") != key:
        logger.warning(
            "orthoskill-bench: the evaluation %s runs again: its inputs changed (%s)",
            cache,
            ", ".join(keys.changed_fields(result.get("key"), key)[:8]),
        )
    if result.get("key") != key:
        result = {"key": key, "sim": {}, "heldout_fvu": {}, "oracle": {}}
    computed = 0
    common = {"image_size": cfg.image_size, "obs_type": cfg.obs_type, "device": cfg.device, "spread": cfg.spread}
    for skill in skills:
        if skill not in result["sim"]:
            result["sim"][skill] = sim_success(
                checkpoint, skill, rollouts=cfg.eval_rollouts, start_seed=cfg.eval_seed, **common
            )
            computed += 1
            dump_json(cache, result, default=float)
        if skill not in result["heldout_fvu"]:
            repo_id, root = data.heldout(skill)
            result["heldout_fvu"][skill] = heldout_action_error(
                checkpoint, root, repo_id, task=skill, frames=cfg.heldout_frames, **common
            )
            computed += 1
            dump_json(cache, result, default=float)
    for skill, expert in (oracle_experts or {}).items():
        if skill not in result["oracle"]:
            result["oracle"][skill] = sim_success(
                checkpoint, skill, rollouts=cfg.eval_rollouts, start_seed=cfg.eval_seed, oracle_expert=expert, **common
            )
            computed += 1
            dump_json(cache, result, default=float)
    cells = len(result["sim"]) + len(result["heldout_fvu"]) + len(result["oracle"])
    return {**result, "cells": {"computed": computed, "reused": cells - computed}}


def _worker_start(threads: int, log_dir: Path) -> None:
    """A worker of the pool: one fixed torch thread count (results must not depend on the machine), its output to
    a log under the workdir, and the imports done once, before the first task."""
    import torch

    from .common import output_to_log

    output_to_log(log_dir, "worker")
    torch.set_num_threads(threads)
    Pipeline.preload()


def update_regularizer(
    cfg: BenchConfig, data: BenchData, kind: str, past: Path | None, checkpoint: Path, skill: str, out: Path
) -> None:
    """Write the EWC / O-LoRA state after a stage (the next stage's penalty reads it)."""
    kind = parse_regularizer(kind)
    previous = regularizers.read_state(past)
    if kind is Regularizer.OLORA:
        regularizers.write_state(out, regularizers.olora_state(previous, checkpoint))
        return
    from .evaluate import env_config, load_policy

    policy, pre, _ = load_policy(checkpoint, env_config(skill, cfg.image_size, cfg.obs_type, cfg.spread), cfg.device)
    batches = stage_batches(cfg, checkpoint, data.train(skill), pre)
    regularizers.write_state(out, regularizers.ewc_state(previous, policy, batches, seed=cfg.seed))


# ---------------------------------------------------------------------- one method on one ordering
class Pipeline:
    def __init__(self, cfg: BenchConfig, progress: bool = True) -> None:
        self.cfg = cfg
        self.progress = progress
        self.workers: ProcessPoolExecutor | None = None  # evaluations and other in-between torch work (see run)
        self.shared_lock = threading.Lock()
        self.shared_locks: dict[Path, threading.Lock] = {}
        self.runs = cfg.workdir / "runs" / config_hash(training_key(cfg))
        self.data: BenchData | None = None
        self.base: Path | None = None
        self.targets: str | None = None
        self.bar: tqdm | None = None
        self.started = time.perf_counter()
        #: what this run trained or reused: stage folder -> "trained" | "reused"; evaluation file -> cell counts
        self.ledger: dict[str, dict[str, Any]] = {"stages": {}, "cells": {}}

    def _tick(self, what: str, record: dict[str, Any] | None = None) -> None:
        """One row's stage is done: the bar moves, and one line says which, how, and how long the run has left
        (a log that is not a terminal shows the lines, not the bar)."""
        if self.bar is None:
            return
        with self.shared_lock:
            self.bar.set_postfix_str(what, refresh=False)
            self.bar.update(1)
            done, total = self.bar.n, self.bar.total
            elapsed = time.perf_counter() - self.started
            how = (
                ""
                if record is None
                else (" (reused)" if record["reused"] else f" (trained {record['seconds'] / 60:.1f} min)")
            )
            eta = elapsed / done * (total - done) / 60 if done else float("nan")
            self.bar.write(
                f"orthoskill-bench: stage {done}/{total} done: {what}{how}; "
                f"{elapsed / 60:.1f} min so far, about {eta:.0f} min left"
            )

    def in_worker(self, fn, *args):
        """Run ``fn(*args)`` in the worker pool (or here when there is none) and return its result."""
        if self.workers is None:
            return fn(*args)
        return self.workers.submit(fn, *args).result()

    def train(
        self, folder: Path, args: list[str], extra_env: dict[str, str] | None = None, orthoskill: bool = False
    ) -> dict[str, Any]:
        """One stage through :func:`~.train.train_stage`, keyed by :func:`.keys.stage_key` (an orthoskill stage also
        by the core's and the plugin's sources), and noted as trained or reused in :attr:`ledger`."""
        packages = ("core", "plugin") if orthoskill else ()
        key = keys.stage_key(args, self.cfg.threads, extra_env, packages)
        record = train_stage(folder, args, self.cfg.threads, extra_env, key=key)
        with self.shared_lock:
            self.ledger["stages"].setdefault(str(folder), "reused" if record["reused"] else "trained")
        return record

    def evaluate(self, checkpoint: Path, skills: list[str], cache: Path, oracle: dict[str, int] | None = None):
        """:func:`evaluate_checkpoint` in the worker pool, its computed and reused cells noted in :attr:`ledger`."""
        key = eval_key(self.cfg, checkpoint, self.data)  # (here, not in the worker: one source of the digests)
        evaluation = self.in_worker(evaluate_checkpoint, self.cfg, checkpoint, skills, self.data, cache, oracle, key)
        with self.shared_lock:
            self.ledger["cells"].setdefault(str(cache), evaluation["cells"])
        return evaluation

    def chain(self, method: Method, order_index: int, ordering: list[str]) -> dict[str, Any]:
        cfg, data = self.cfg, self.data
        folder = self.runs / method.name / f"order{order_index}"
        stages, previous = [], None
        for i, skill in enumerate(ordering):
            stage = folder / f"{i + 1}_{skill}"
            args = common_args(cfg, data.train(skill), stage / "run", cfg.stage_steps)
            args += stage_args(cfg, method, skill, previous, self.base, self.targets)
            extra_env = None
            if method.regularizer:
                past = folder / f"{i}_{ordering[i - 1]}" / regularizers.STATE_FILE if i else None
                extra_env = {
                    regularizers.ENV_KIND: method.regularizer,
                    regularizers.ENV_STATE: str(past or ""),
                    regularizers.ENV_LAMBDA: str(method.reg_lambda),
                }
            shared = i == 0 and method.family == "peft" and method.peft_type == "LORA"
            if shared:
                record, evaluation = self.lora_from_base(skill)
                stage.mkdir(parents=True, exist_ok=True)  # this method's own files after the stage (regularizer, merge)
            else:
                record = self.train(stage, args, extra_env, orthoskill=method.family == "orthoskill")
            checkpoint = Path(record["checkpoint"])
            if method.regularizer and not (stage / regularizers.STATE_FILE).exists():
                self.in_worker(
                    update_regularizer,
                    cfg,
                    data,
                    method.regularizer,
                    past,
                    checkpoint,
                    skill,
                    stage / regularizers.STATE_FILE,
                )
            oracle = None
            # router vs oracle after the last skill, for the default (the other routed rows share its router)
            if method.name == "orthoskill" and i == len(ordering) - 1:
                oracle = {s: k for k, s in enumerate(ordering)}
            if not shared:
                evaluation = self.evaluate(checkpoint, ordering[: i + 1], stage / "eval.json", oracle)
            stages.append(
                {
                    "skill": skill,
                    "checkpoint": str(checkpoint),
                    "train_seconds": record["seconds"],
                    "eval": evaluation,
                    "orthoskill": _orthoskill_info(checkpoint),
                }
            )
            self._tick(f"{method.name} {skill}", record)
            previous = checkpoint
            if method.fresh_adapter_per_skill:
                previous = self.in_worker(merge_peft_checkpoint, checkpoint, stage / "merged")
        return {"method": method.name, "ordering": ordering, "stages": stages}

    def lora_from_base(self, skill: str) -> tuple[dict[str, Any], dict[str, Any]]:
        """LoRA on one skill from the warm base, trained and evaluated once: stage 1 of SeqLoRA, IncLoRA, EWC and
        O-LoRA and the single-skill row are exactly this recipe (with no past skill EWC and O-LoRA add no
        penalty), so they share the run instead of repeating it. Returns (stage record, evaluation)."""
        cfg = self.cfg
        folder = self.runs / "shared" / f"lora_{skill}"
        with self.shared_lock:
            lock = self.shared_locks.setdefault(folder, threading.Lock())
        with lock:  # a second chain waits for the first one's run instead of racing it
            args = common_args(cfg, self.data.train(skill), folder / "run", cfg.stage_steps)
            args += stage_args(cfg, METHODS["seqlora"], skill, None, self.base, self.targets)
            record = self.train(folder, args)
            evaluation = self.evaluate(Path(record["checkpoint"]), [skill], folder / "eval.json")
        return record, evaluation

    def single_skill(self, skill: str) -> dict[str, Any]:
        """One skill learned alone from the warm base (LoRA, the stages' recipe), evaluated on that skill."""
        record, evaluation = self.lora_from_base(skill)
        self._tick(f"single {skill}", record)
        return {"checkpoint": record["checkpoint"], "train_seconds": record["seconds"], "eval": evaluation}

    @staticmethod
    def merge_single_skills(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
        """The single-skill runs as one evaluation row (each skill's cell from its own checkpoint)."""
        return {
            "method": "single",
            "checkpoint": {s: r["checkpoint"] for s, r in runs.items()},
            "train_seconds": sum(r["train_seconds"] for r in runs.values()),
            "eval": {kind: {s: r["eval"][kind][s] for s, r in runs.items()} for kind in ("sim", "heldout_fvu")},
        }

    def single_steps(self, method: Method) -> int:
        """The training steps of a non-continual row (the joint ceiling's one run; the warm base trains none)."""
        if method.family == "joint":
            return self.cfg.joint_step_factor * self.cfg.stage_steps * len(self.cfg.skills)
        return 0

    def single(self, method: Method) -> dict[str, Any]:
        """The joint upper bound (one run on all skills) or the warm base (no run): one evaluation row."""
        cfg, skills = self.cfg, self.cfg.skills
        folder = self.runs / method.name
        if method.family == "joint":
            # the ceiling: the warm-up's own recipe (every parameter, its lr) continued on all skills' data for
            # joint_step_factor × K × the stage steps; LoRA at the stages' lr for K × the stage steps did not read
            # the press pair's instruction (suite sizing)
            steps = self.single_steps(method)
            args = [
                f"--policy.path={self.base}",
                *common_args(cfg, self.data.joint, folder / "run", steps, cfg.warmup_lr),
            ]
            record = self.train(folder, args)
            checkpoint, seconds = Path(record["checkpoint"]), record["seconds"]
        else:
            folder.mkdir(parents=True, exist_ok=True)
            record, checkpoint, seconds = None, self.base, 0.0
        evaluation = self.evaluate(checkpoint, skills, folder / "eval.json")
        self._tick(method.name, record)
        return {"method": method.name, "checkpoint": str(checkpoint), "train_seconds": seconds, "eval": evaluation}

    @staticmethod
    def preload() -> None:
        """Import what the worker threads use before they start: a module's first import racing in two
        threads is a classic source of half-initialized-module errors."""
        import lerobot.envs.factory
        import lerobot.policies.factory
        import lerobot.scripts.lerobot_eval  # noqa: F401
        import peft  # noqa: F401

        import lerobot_policy_orthoskill.cli
        import lerobot_policy_orthoskill.modeling_orthoskill  # noqa: F401

        from . import evaluate  # noqa: F401

    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        started = self.started = time.perf_counter()
        self.preload()
        import torch

        # what still runs here (the base's layer names; the report's latency and rollouts), at the stages' thread count
        torch.set_num_threads(cfg.threads)
        warmup = prepare_data(cfg, progress=self.progress, part="warmup")
        marker = warm_base.base_folder(cfg) / "warmup" / "stage.json"
        base_was_here = marker.exists()
        if cfg.use_committed_base:
            warm_base.install(cfg, data=warmup)
        if (warm_base.base_folder(cfg) / "warmup" / "stage.json").exists():  # installed, or trained earlier
            self.base = prepare_base(cfg, warmup)
            self.data = prepare_data(cfg, progress=self.progress, part="skills", workers=max(1, cfg.jobs))
        else:  # the warm base trains (one lerobot-train process) while the skills' demos are recorded beside it
            with ThreadPoolExecutor(max_workers=1) as background:
                base = background.submit(prepare_base, cfg, warmup)
                self.data = prepare_data(cfg, progress=self.progress, part="skills", workers=max(1, cfg.jobs - 1))
                self.base = base.result()
        self.targets = adapted_layer_regex(self.base)
        methods = resolve(cfg.methods)
        jobs = [(m, i, o) for m in methods if m.continual for i, o in enumerate(cfg.orderings)]
        singles = [m for m in methods if not m.continual and m.family != "single"]
        per_skill = cfg.skills if any(m.family == "single" for m in methods) else []
        total = sum(len(o) for _, _, o in jobs) + len(singles) + len(per_skill)
        results: dict[str, Any] = {"continual": {}, "single": {}}
        # LeRobot's config loading flips a process-wide draccus setting (not thread-safe), so model loading and
        # evaluation never run in two threads of one process: they go to spawned workers, one task at a time each
        workers = ProcessPoolExecutor(
            max(1, cfg.jobs),
            mp_context=get_context("spawn"),
            initializer=_worker_start,
            initargs=(cfg.threads, cfg.workdir / "logs"),
        )
        with (
            workers as self.workers,
            tqdm(total=total, desc="orthoskill-bench stages", disable=not self.progress) as self.bar,
        ):
            tasks = [((self.chain, m, i, o), (m, i), len(o) * cfg.stage_steps) for m, i, o in jobs]
            tasks += [((self.single, m), (m, None), self.single_steps(m)) for m in singles]
            tasks += [((self.single_skill, s), (METHODS["single"], s), cfg.stage_steps) for s in per_skill]
            with ThreadPoolExecutor(max_workers=max(1, cfg.jobs)) as pool:
                # longest first (by training steps; stable): the joint row's long stage starts while the chains run
                # beside it, instead of running last and alone while the other core idles
                submitted = {id(t): pool.submit(*t[0]) for t in longest_first(tasks)}
                futures = {submitted[id(t)]: t[1] for t in tasks}  # in the methods' order, for a stable report
                try:
                    for future in as_completed(futures):
                        future.result()  # fail fast: the first error stops the run (finished pieces stay cached)
                except BaseException:
                    for pending in futures:
                        pending.cancel()
                    raise
            single_runs = {}
            for future, (method, index) in futures.items():
                if method.family == "single":
                    single_runs[index] = future.result()
                elif index is None:
                    results["single"][method.name] = future.result()
                else:
                    results["continual"].setdefault(method.name, []).append(future.result())
        if single_runs:
            results["single"]["single"] = self.merge_single_skills(single_runs)
        self.bar = None
        self.workers = None
        results["base_checkpoint"] = str(self.base)
        results["warm_base"] = warm_base_provenance(cfg, json.loads(marker.read_text()), base_was_here)
        results["cache"] = ledger_totals(self.ledger)
        results["provenance"] = {
            "git": warm_base.git_state(),
            "versions": warm_base.package_versions(),
            "processor": cpu_name(),
            "cpu_count": os.cpu_count(),
        }
        results["seconds"] = time.perf_counter() - started
        return results


def cpu_name() -> str:
    """The CPU's model name (Linux's /proc/cpuinfo), else what platform knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def longest_first(tasks: list[tuple[Any, Any, int]]) -> list[tuple[Any, Any, int]]:
    """``(call, label, training steps)`` tasks in the order to start them: the most steps first, ties in order."""
    return sorted(tasks, key=lambda task: -task[2])


def warm_base_provenance(cfg: BenchConfig, record: dict[str, Any], earlier: bool) -> dict[str, Any]:
    """Whether the run's warm base was installed from the committed copy or trained, in this run or an earlier one
    in the same workdir (``earlier``)."""
    return {
        "hash": warm_base.recipe_hash(cfg),
        "installed": bool(record.get("committed_base")),
        "this_run": not earlier,
        "train_seconds": record.get("trained_seconds") if record.get("committed_base") else record.get("seconds"),
    }


def ledger_totals(ledger: dict[str, dict[str, Any]]) -> dict[str, int]:
    """How many stages this run trained and reused, and how many evaluation cells it computed and reused."""
    stages = list(ledger["stages"].values())
    cells = list(ledger["cells"].values())
    return {
        "stages_trained": stages.count("trained"),
        "stages_reused": stages.count("reused"),
        "cells_computed": sum(c["computed"] for c in cells),
        "cells_reused": sum(c["reused"] for c in cells),
    }


def stage_batches(cfg: BenchConfig, checkpoint: Path, dataset: tuple[str, Path], preprocessor) -> list[dict]:
    """The preprocessed batches of a stage's dataset that orthoskill's gradient passes read too (the same frames:
    :func:`lerobot_orthoskill.gradients.gradient_batches` with the same size, seed and cap)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from torch.utils.data import default_collate

    repo_id, root = dataset
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    policy_cfg = PreTrainedConfig.from_pretrained(checkpoint)
    frames = LeRobotDataset(
        repo_id,
        root=root,
        delta_timestamps=resolve_delta_timestamps(policy_cfg, meta),
        video_backend=IMAGE_DATASET_BACKEND,
    )
    from lerobot_orthoskill.gradients import gradient_batches

    from .lerobot_train_compat import decode_only_queried_columns

    batches = gradient_batches(len(frames), cfg.grad_batch_size, cfg.seed, max_batches=cfg.grad_max_batches)
    with decode_only_queried_columns():  # (the items are the same, read 2× faster)
        return [preprocessor(default_collate([frames[i] for i in batch])) for batch in batches]


def _orthoskill_info(checkpoint: Path) -> dict[str, Any] | None:
    if not (checkpoint / "orthoskill_state.json").exists():
        return None
    from lerobot_policy_orthoskill.cli import checkpoint_summary

    summary = checkpoint_summary(checkpoint)
    return {
        "skills": [
            {k: r[k] for k in ("name", "index", "added_dims_by_role", "sor_by_role")} for r in summary["skills"]
        ],
        "floats_per_skill_at_inference": summary["floats_per_skill_at_inference"],
        "base_parameters": summary["parameters"]["base"],
        "subspace_basis_floats": summary["subspace_basis_floats"],
    }
