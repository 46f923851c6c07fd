"""``orthoskill-bench`` configuration: draccus dataclasses like LeRobot's, one per preset (quick, smoke and full).

:class:`BenchConfig` holds the quick preset (the default); :class:`SmokeConfig` and :class:`FullConfig` override
its defaults. ``--preset`` picks the class, the other options change its fields, so
``orthoskill-bench --preset=full --stage_steps=5000`` changes one thing of a preset.
"""

from __future__ import annotations

import hashlib
import inspect
import json
from dataclasses import asdict, dataclass, field, fields
from enum import StrEnum
from pathlib import Path
from types import MappingProxyType
from typing import Any

from draccus.wrappers.docstring import get_attribute_docstring, get_preferred_help_text

from lerobot_orthoskill_envs.spec import ObsType
from lerobot_orthoskill_envs.tasks import (
    CPU_SKILLS,
    CPU_WARMUP_TASKS,
    PAPER_SKILLS,
    PAPER_WARMUP_TASKS,
    SKILLS,
    WARMUP_TASKS,
)

from .methods import METHODS, resolve

#: Three orderings of the paper's four real-world skills for ``full`` (the paper's real-world order first; the others
#: put a different skill first and last, as the paper's three simulated orderings do for its three skills).
ORDERINGS = (PAPER_SKILLS, ("press", "push", "pick", "flip"), ("pick", "flip", "press", "push"))
#: The CPU suite's ordering (the quick default): each skill's conflicting partner two stages after it.
CPU_ORDERING = CPU_SKILLS

#: The observation types a run can use (``--obs_type``), each with the one its demos are recorded with: the
#: recorder always stores ``observation.environment_state`` (the policy reads ``observation.state`` only), so a
#: ``pixels_agent_pos`` run records ``pixels_agent_pos_env_state``, whose ``observation.state`` is the same.
RECORDED_OBS_TYPE: dict[ObsType, ObsType] = {
    ObsType.PIXELS_AGENT_POS_OBJECTS: ObsType.PIXELS_AGENT_POS_OBJECTS,
    ObsType.PIXELS_AGENT_POS: ObsType.PIXELS_AGENT_POS_ENV_STATE,
}

#: The quick preset's methods: OrthoSkill's default and paper recipes, the routed LoRA bank, and every baseline of the
#: paper's main table (smoke runs the same).
QUICK_METHODS = (
    "orthoskill",
    "orthoskill_paper",
    "routed_lora_bank",
    "keeplora",
    "seqlora",
    "inclora",
    "ewc",
    "olora",
    "peft_osf",
    "joint",
    "single",
    "base",
)


# The quick preset, the CPU default: the CPU suite (four short primitives in two conflicting pairs), sized by
# measurement (studies/suite_sizing.py, docs/results/learnability/) for one cold run on 2 CPU cores, recording
# included: every baseline of the paper's main table, one ordering, 20 rollouts per cell.
@dataclass
class BenchConfig:
    """The quick preset (the default): the CPU suite, every baseline, one ordering, 20 rollouts per cell."""

    preset: str = "quick"  # quick (the default), smoke or full: the settings the other options change
    # Everything the run writes (datasets, checkpoints, evaluations) goes under here, keyed by config hashes,
    # so a killed run continues where it stopped and a changed setting reruns only what it affects.
    workdir: Path = Path("outputs/orthoskill-bench")
    # Where report.md and the plots go (None: <workdir>/report).
    report_dir: Path | None = None
    methods: list[str] = field(default_factory=lambda: list(QUICK_METHODS))  # the methods compared (methods.py)
    # skill orderings, each learnt as one continual chain per method; the metrics are averaged over them
    orderings: list[list[str]] = field(default_factory=lambda: [list(CPU_ORDERING)])
    # "pixels_agent_pos_objects": both cameras + proprio with the object poses appended (X-VLA reads only
    # observation.state); "pixels_agent_pos": both cameras + proprio only.
    obs_type: ObsType = field(
        default=ObsType.PIXELS_AGENT_POS_OBJECTS,
        metadata={"custom_args": {"choices": [o.value for o in RECORDED_OBS_TYPE]}},
    )
    image_size: int = 32  # side of both camera images (pixels)
    # share of each skill's initial-state ranges used, about their centres (the envs' --env.spread); warm-up
    # tasks always use their full ranges
    spread: float = 0.5
    episodes: int = 50  # training demos per skill
    # DART: the skills' demos are recorded executing the expert's action plus this Gaussian tcp-position noise (m),
    # labelled with the clean action (orthoskill-record --action-noise); the warm-up demos are plain
    action_noise: float = 0.01
    heldout_episodes: int = 3  # held-out demos per skill (offline retention matrix)
    warmup_tasks: list[str] = field(default_factory=lambda: list(CPU_WARMUP_TASKS))  # what the base is warmed up on
    warmup_episodes: int = 50  # demos per warm-up task
    warmup_steps: int = 3000  # lerobot-train steps of the base's warm-up
    warmup_lr: float = 1e-3  # peak learning rate of the warm-up (the stages use --lr)
    stage_steps: int = 800  # lerobot-train steps per skill
    joint_step_factor: int = 2  # the joint ceiling trains joint_step_factor × K × stage_steps
    batch_size: int = 16  # frames per lerobot-train batch (warm-up and stages)
    lr: float = 1e-2  # peak learning rate of each stage
    chunk_size: int = 10  # the base's action chunk (steps predicted per call)
    n_action_steps: int = 5  # steps of each chunk executed before the next call
    lora_rank: int = 8  # rank of the methods' LoRA adapters
    n_basis: int = 3  # orthoskill's routing basis size per skill (--policy.n_basis)
    eval_rollouts: int = 20  # sim episodes per (stage, skill)
    heldout_frames: int = 48  # held-out frames per skill of the offline retention error (FVU)
    grad_max_batches: int = 16  # orthoskill's gradient passes
    # frames per batch of orthoskill's gradient passes and of EWC's Fisher: both read the same frames
    # (lerobot_orthoskill.gradients.gradient_batches with this size, the seed and grad_max_batches)
    grad_batch_size: int = 8
    seed: int = 0  # seed of the demos, the bases, the stages and the gradient batches
    eval_seed: int = 100_000  # first sim seed of the evaluation (disjoint from the demo seeds)
    device: str = "cpu"  # torch device of the training and the evaluations
    rerun: bool = True  # also write a rerun recording of sample rollouts
    # lerobot-train dataloader workers per stage (0: the stage reads its frames itself, without a spawned worker)
    num_workers: int = 0
    jobs: int = 2  # method chains trained at the same time (each stage is its own lerobot-train process)
    # torch threads of each lerobot-train stage and of the evaluations: part of the settings (not taken from the
    # machine) so that a result depends on the settings alone; jobs × threads ≈ the machine's cores
    threads: int = 1
    # install the committed copy of this run's warm base (benchmarks/warm_bases/<hash of base_key>, see
    # orthoskill_bench.warm_base) instead of warming it up with lerobot-train; false: train it here
    use_committed_base: bool = True

    def __new__(cls, *args: Any, **kwargs: Any) -> BenchConfig:
        # BenchConfig(preset="smoke", ...) is a SmokeConfig: the preset's values for the fields not given
        name = kwargs.get("preset", args[0] if args else None)
        target = PRESETS.get(name, cls) if isinstance(name, str) else cls
        return super().__new__(target if issubclass(target, cls) else cls)

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"--preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        own = type(self).__dataclass_fields__["preset"].default  # (a SmokeConfig(preset="full") would mislabel)
        if self.preset != own:
            raise ValueError(f"{type(self).__name__} holds the {own!r} preset, got --preset={self.preset!r}")
        resolve(self.methods)
        unknown = [t for t in self.warmup_tasks if t not in WARMUP_TASKS]
        if unknown or not self.warmup_tasks:
            raise ValueError(
                f"--warmup_tasks must list warm-up tasks from {list(WARMUP_TASKS)}, got {self.warmup_tasks}"
            )
        if not self.orderings:
            raise ValueError("--orderings needs at least one skill ordering")
        for ordering in self.orderings:
            unknown = [s for s in ordering if s not in SKILLS]
            if unknown or len(set(ordering)) != len(ordering) or not ordering:
                raise ValueError(f"ordering {ordering} must list distinct skills from {list(SKILLS)}")
        if len({frozenset(o) for o in self.orderings}) != 1:
            raise ValueError("every ordering must contain the same skills (they are averaged over)")
        if not 0.0 <= self.action_noise < 0.05:
            raise ValueError(f"--action_noise is a tcp position noise in metres, in [0, 0.05); got {self.action_noise}")
        if not 0.0 < self.spread <= 1.0:
            raise ValueError(
                f"--spread must be in (0, 1] (share of each skill's initial-state ranges), got {self.spread}"
            )
        if self.n_action_steps > self.chunk_size:
            raise ValueError(f"--n_action_steps ({self.n_action_steps}) cannot exceed --chunk_size ({self.chunk_size})")
        if self.obs_type not in tuple(RECORDED_OBS_TYPE):  # (an ObsType from the command line, a str from Python)
            got = self.obs_type.value if isinstance(self.obs_type, ObsType) else self.obs_type
            raise ValueError(f"--obs_type must be pixels_agent_pos_objects or pixels_agent_pos, got {got!r}")
        self.obs_type = ObsType(self.obs_type)
        positive = (
            "threads",
            "jobs",
            "image_size",
            "episodes",
            "heldout_episodes",
            "warmup_episodes",
            "warmup_steps",
            "stage_steps",
            "joint_step_factor",
            "batch_size",
            "chunk_size",
            "n_action_steps",
            "lora_rank",
            "n_basis",
            "eval_rollouts",
            "heldout_frames",
            "grad_max_batches",
            "grad_batch_size",
        )
        bad = [k for k in positive if getattr(self, k) <= 0]
        if bad:
            raise ValueError(f"these settings must be positive: {bad}")
        # absolute: the saved base config and every stage's arguments hold paths under it
        self.workdir = Path(self.workdir).resolve()
        if self.report_dir is None:
            self.report_dir = self.workdir / "report"

    @property
    def skills(self) -> list[str]:
        return list(self.orderings[0])

    @property
    def recorded_obs_type(self) -> ObsType:
        """What the demos of this run are recorded with (:data:`RECORDED_OBS_TYPE`)."""
        return RECORDED_OBS_TYPE[self.obs_type]

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        return {k: str(v) if isinstance(v, Path | StrEnum) else v for k, v in data.items()}


#: The presets by name (``--preset``): each a BenchConfig class whose field defaults are its settings.
PRESETS: dict[str, type[BenchConfig]] = {"quick": BenchConfig}


def _preset(name: str):
    """Register a preset class; its overridden fields keep BenchConfig's ``--help`` text (draccus reads a field's
    help from the comments of the class that declares it)."""

    def register(cls: type[BenchConfig]) -> type[BenchConfig]:
        for f in fields(cls):
            if f.name in inspect.get_annotations(cls):
                text = get_preferred_help_text(get_attribute_docstring(BenchConfig, f.name))
                custom = dict(f.metadata.get("custom_args", {}))
                if text and "help" not in custom:
                    f.metadata = MappingProxyType({**f.metadata, "custom_args": {**custom, "help": text}})
        PRESETS[name] = cls
        return cls

    return register


# CI's run of the main job: every code path of the default (all its methods, two skills) in a few minutes on 2 CPU
# cores; its numbers mean nothing (a handful of demos, steps and rollouts). The rest: the default's.
@_preset("smoke")
@dataclass
class SmokeConfig(BenchConfig):
    """The smoke preset (CI): every code path of the default in minutes on 2 CPU cores; its numbers mean nothing."""

    preset: str = "smoke"
    orderings: list[list[str]] = field(default_factory=lambda: [list(CPU_ORDERING[:2])])
    episodes: int = 3
    heldout_episodes: int = 1
    warmup_episodes: int = 2
    warmup_steps: int = 20
    stage_steps: int = 10
    joint_step_factor: int = 1
    batch_size: int = 4
    lr: float = 1e-3
    lora_rank: int = 4
    eval_rollouts: int = 2
    heldout_frames: int = 8
    grad_max_batches: int = 2


# The paper's four real-world skills (compound tasks), every method, the three orderings, 3000-step stages: hours
# on CPU, a GPU recommended (benchmarks/gpu.sh --full). The rest: the default's.
@_preset("full")
@dataclass
class FullConfig(BenchConfig):
    """The full preset: the paper's four skills, every method, three orderings; hours on CPU (benchmarks/gpu.sh)."""

    preset: str = "full"
    methods: list[str] = field(default_factory=lambda: sorted(METHODS))
    orderings: list[list[str]] = field(default_factory=lambda: [list(o) for o in ORDERINGS])
    warmup_tasks: list[str] = field(default_factory=lambda: list(PAPER_WARMUP_TASKS))
    spread: float = 1.0
    image_size: int = 64
    heldout_episodes: int = 10
    warmup_steps: int = 5000
    stage_steps: int = 3000
    joint_step_factor: int = 1
    lr: float = 3e-3
    lora_rank: int = 16
    heldout_frames: int = 256
    grad_max_batches: int = 64


def preset_class(argv: list[str]) -> type[BenchConfig]:
    """The preset class ``argv`` names (``--preset=NAME`` or ``--preset NAME``; the last wins, as in argparse), for
    ``draccus.parse(preset_class(argv), args=argv)``: its ``--help`` shows that preset's values. An unknown name
    gives BenchConfig, whose check names the presets."""
    name = "quick"
    for i, arg in enumerate(argv):
        if arg.startswith("--preset="):
            name = arg.split("=", 1)[1]
        elif arg == "--preset" and i + 1 < len(argv):
            name = argv[i + 1]
    return PRESETS.get(name, BenchConfig)


def config_hash(payload: Any) -> str:
    """A short stable hash of a JSON-able payload (cache keys)."""
    return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:12]


def data_key(cfg: BenchConfig, with_spread: bool = True) -> dict[str, Any]:
    """What the skills' demos depend on (``with_spread=False``: their layout only, what the base's key needs)."""
    spread = {"spread": cfg.spread} if with_spread and cfg.spread != 1.0 else {}  # (full ranges: the older key)
    if with_spread and cfg.action_noise:  # (no noise: the older key)
        spread["action_noise"] = cfg.action_noise
    return {
        "v": 1,
        **spread,
        "obs_type": cfg.obs_type,
        "image_size": cfg.image_size,
        "episodes": cfg.episodes,
        "heldout": cfg.heldout_episodes,
        "seed": cfg.seed,
        "skills": sorted(cfg.skills),
    }


def warmup_data_key(cfg: BenchConfig) -> dict[str, Any]:
    """What the warm-up demos depend on."""
    return {
        "v": 2,
        "tasks": list(cfg.warmup_tasks),
        "obs_type": cfg.obs_type,
        "image_size": cfg.image_size,
        "episodes": cfg.warmup_episodes,
        "seed": cfg.seed,
    }


def base_key(cfg: BenchConfig) -> dict[str, Any]:
    # the warm base never sees the skills' demos (their spread does not change it); the rest of their key stays
    # in it because the base's input features follow their layout
    from orthoskill_bench.fixtures.tiny_bases import TOKENIZER_WORDS

    return {
        "v": 3,
        "vocabulary": config_hash(TOKENIZER_WORDS),
        "data": data_key(cfg, with_spread=False),
        "warmup_data": warmup_data_key(cfg),
        "chunk": cfg.chunk_size,
        "n_action_steps": cfg.n_action_steps,
        "steps": cfg.warmup_steps,
        "batch": cfg.batch_size,
        "lr": cfg.warmup_lr,
        "seed": cfg.seed,
        "threads": cfg.threads,
    }


def training_key(cfg: BenchConfig) -> dict[str, Any]:
    """What every stage of every method shares: it names the runs' folder. Each stage and evaluation is keyed
    in full on its own (:mod:`.keys`), so a setting left out here reruns what it changes all the same."""
    return {
        "base": base_key(cfg),
        "data": data_key(cfg),
        "steps": cfg.stage_steps,
        "batch": cfg.batch_size,
        "lr": cfg.lr,
        "rank": cfg.lora_rank,
        "n_basis": cfg.n_basis,
        "grad_max_batches": cfg.grad_max_batches,
        "grad_batch_size": cfg.grad_batch_size,
        "seed": cfg.seed,
        "threads": cfg.threads,
        # the peft stages' recipe: since the decoder-reach study they train the velocity decoder too, so stages
        # cached under the older recipe (same settings, frozen decoder) must not be reused
        "peft_decoder": "trained",
        "joint": f"full_finetune x{cfg.joint_step_factor}",  # (LoRA for K × the stage steps before the suite sizing)
    }
