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
import threading
import time
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from . import regularizers, warm_base
from .common import dump_json
from .config import BenchConfig, base_key, config_hash, training_key
from .data import BenchData, prepare_data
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
    record = train_stage(folder / "warmup", args, cfg.threads)
    return Path(record["checkpoint"])


# ---------------------------------------------------------------------- evaluation of one checkpoint
def eval_key(cfg: BenchConfig) -> dict[str, Any]:
    return {"v": 3, "rollouts": cfg.eval_rollouts, "seed": cfg.eval_seed, "frames": cfg.heldout_frames}


def evaluate_checkpoint(
    cfg: BenchConfig,
    checkpoint: Path,
    skills: list[str],
    data: BenchData,
    cache: Path,
    oracle_experts: dict[str, int] | None = None,
) -> dict[str, Any]:
    """Sim success and held-out action error of ``checkpoint`` on each of ``skills`` (and, with
    ``oracle_experts``, sim success with the router replaced by the given expert per skill)."""
    from .evaluate import heldout_action_error, sim_success

    key = config_hash(eval_key(cfg))
    result = json.loads(cache.read_text()) if cache.exists() else {}
    if result.get("key") != key:
        result = {"key": key, "sim": {}, "heldout_fvu": {}, "oracle": {}}
    common = {"image_size": cfg.image_size, "obs_type": cfg.obs_type, "device": cfg.device, "spread": cfg.spread}
    for skill in skills:
        if skill not in result["sim"]:
            result["sim"][skill] = sim_success(
                checkpoint, skill, rollouts=cfg.eval_rollouts, start_seed=cfg.eval_seed, **common
            )
            dump_json(cache, result, default=float)
        if skill not in result["heldout_fvu"]:
            repo_id, root = data.heldout(skill)
            result["heldout_fvu"][skill] = heldout_action_error(
                checkpoint, root, repo_id, task=skill, frames=cfg.heldout_frames, **common
            )
            dump_json(cache, result, default=float)
    for skill, expert in (oracle_experts or {}).items():
        if skill not in result["oracle"]:
            result["oracle"][skill] = sim_success(
                checkpoint, skill, rollouts=cfg.eval_rollouts, start_seed=cfg.eval_seed, oracle_expert=expert, **common
            )
            dump_json(cache, result, default=float)
    return result


def _worker_start(threads: int) -> None:
    """A worker of the pool: one fixed torch thread count (results must not depend on the machine), and the
    imports done once, before the first task."""
    import torch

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

    def _tick(self, what: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(what, refresh=False)
            self.bar.update(1)

    def in_worker(self, fn, *args):
        """Run ``fn(*args)`` in the worker pool (or here when there is none) and return its result."""
        if self.workers is None:
            return fn(*args)
        return self.workers.submit(fn, *args).result()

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
                record = train_stage(stage, args, self.cfg.threads, extra_env)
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
            if method.decoder == "moe" and i == len(ordering) - 1:  # router vs oracle, after the last skill
                oracle = {s: k for k, s in enumerate(ordering)}
            if not shared:
                evaluation = self.in_worker(
                    evaluate_checkpoint, cfg, checkpoint, ordering[: i + 1], data, stage / "eval.json", oracle
                )
            stages.append(
                {
                    "skill": skill,
                    "checkpoint": str(checkpoint),
                    "train_seconds": record["seconds"],
                    "eval": evaluation,
                    "orthoskill": _orthoskill_info(checkpoint),
                }
            )
            self._tick(f"{method.name} {skill}")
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
            record = train_stage(folder, args, self.cfg.threads)
            evaluation = self.in_worker(
                evaluate_checkpoint, cfg, Path(record["checkpoint"]), [skill], self.data, folder / "eval.json"
            )
        return record, evaluation

    def single_skill(self, skill: str) -> dict[str, Any]:
        """One skill learned alone from the warm base (LoRA, the stages' recipe), evaluated on that skill."""
        record, evaluation = self.lora_from_base(skill)
        self._tick(f"single {skill}")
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

    def single(self, method: Method) -> dict[str, Any]:
        """The joint upper bound (one run on all skills) or the warm base (no run): one evaluation row."""
        cfg, skills = self.cfg, self.cfg.skills
        folder = self.runs / method.name
        if method.family == "joint":
            # the ceiling: the warm-up's own recipe (every parameter, its lr) continued on all skills' data for
            # joint_step_factor × K × the stage steps; LoRA at the stages' lr for K × the stage steps did not read
            # the press pair's instruction (suite sizing)
            steps = cfg.joint_step_factor * cfg.stage_steps * len(skills)
            args = [
                f"--policy.path={self.base}",
                *common_args(cfg, self.data.joint, folder / "run", steps, cfg.warmup_lr),
            ]
            record = train_stage(folder, args, self.cfg.threads)
            checkpoint, seconds = Path(record["checkpoint"]), record["seconds"]
        else:
            folder.mkdir(parents=True, exist_ok=True)
            checkpoint, seconds = self.base, 0.0
        evaluation = self.in_worker(evaluate_checkpoint, cfg, checkpoint, skills, self.data, folder / "eval.json")
        self._tick(method.name)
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
        started = time.perf_counter()
        self.preload()
        import torch

        # what still runs here (the base's layer names; the report's latency and rollouts), at the stages' thread count
        torch.set_num_threads(cfg.threads)
        warmup = prepare_data(cfg, progress=self.progress, part="warmup")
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
            max(1, cfg.jobs), mp_context=get_context("spawn"), initializer=_worker_start, initargs=(cfg.threads,)
        )
        with (
            workers as self.workers,
            tqdm(
                total=total, desc="orthoskill-bench stages", **({} if self.progress else {"disable": True})
            ) as self.bar,
        ):
            with ThreadPoolExecutor(max_workers=max(1, cfg.jobs)) as pool:
                futures = {pool.submit(self.chain, m, i, o): (m, i) for m, i, o in jobs}
                futures.update({pool.submit(self.single, m): (m, None) for m in singles})
                futures.update({pool.submit(self.single_skill, s): (METHODS["single"], s) for s in per_skill})
                try:
                    for future in as_completed(futures):
                        future.result()  # fail fast: the first error stops the run (finished pieces stay cached)
                except BaseException:
                    for pending in futures:
                        pending.cancel()
                    raise
            single_runs = {}
            for future, (method, index) in futures.items():  # in submission order, for a stable report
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
        results["seconds"] = time.perf_counter() - started
        return results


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
    frames = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(policy_cfg, meta))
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
