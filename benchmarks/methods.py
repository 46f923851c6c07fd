"""The compared methods, each a recipe of ``lerobot-train`` arguments per stage.

Every continual method runs the same stages through the same CLI the user runs: stage 1 starts from the warm
base, stage k from stage k−1's last checkpoint, each on that skill's dataset only (no replay), with the same
steps, batch, learning-rate schedule, optimizer (the base's own preset: X-VLA's AdamW with its VLM at lr × 0.1),
LoRA rank and adapted layers. Every peft method (and the single-skill row)
also trains the velocity decoder in full (peft's ``modules_to_save``), the module orthoskill's MoE gives each
skill an expert of: peft cannot put LoRA on X-VLA's ``DomainAwareLinear`` decoder, and a frozen one leaves some
skills unlearnable (``orthoskill_bench.studies.decoder_reach``). Only the plugin's Frozen variants keep it frozen.
Only the recipe differs:

============================  =================================================================================
``orthoskill``                ``--policy.type=orthoskill`` with no method flags: the plugin's default recipe (the VLM's
                              orthogonal adapters merged, bases from its inputs at ε_VLM 0.99; each skill's ActionHead
                              adapters and decoder expert routed)
``orthoskill_paper``          the paper's recipe: every adapter orthogonal and merged, gradient bases, ε_VLM 0.99 /
                              ε_Head 0.9999, MoE decoder (``--policy.recipe=paper``)
``routed_lora_bank``          the field's strongest design without replay or a task id (CLARE's, CORAL's): one LoRA
                              adapter per skill on every adapted layer, trained from the warm base on that skill alone,
                              never merged, picked with its decoder expert by the same router
                              (``--policy.skill_adapters=all``)
``keeplora``                  the paper's recipe, unified ε = 0.999 (paper Table 5), frozen decoder (Unified-Frozen)
``separated_frozen``          ε 0.99 / 0.9999, frozen decoder (ablation)
``unified_moe``               ε 0.999 / 0.999, MoE decoder (ablation)
``seqlora``                   LeRobot's ``--peft.method_type=LORA``: one adapter, trained on skill after skill
``inclora``                   LeRobot's ``--peft.method_type=LORA``: a fresh adapter per skill, merged after it
``peft_osf``                  LeRobot's ``--peft.method_type=OSF`` (peft's Orthogonal Subspace Fine-tuning)
``ewc``                       SeqLoRA + EWC penalty (λ 30 000, Fisher over the stage's data; :mod:`.regularizers`)
``olora``                     IncLoRA + O-LoRA orthogonality loss on the ``A`` matrices (λ 100)
``joint``                     not continual: every parameter on all skills' data at once, ``joint_step_factor`` × K
                              × the stage steps, at the warm-up's lr (the ceiling: more capacity than a stage)
``single``                    not continual: LoRA on each skill alone from the warm base (the per-skill ceiling)
``base``                      the warm base alone, no skill training (the floor)
============================  =================================================================================

λ values follow the paper's Table 5; KeepLoRA's ε = 0.999 too.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from lerobot_orthoskill.options import choice


class Regularizer(StrEnum):
    """The penalty a regularized baseline adds to the training loss (see :mod:`.regularizers`)."""

    EWC = "ewc"
    OLORA = "olora"


def parse_regularizer(kind: str) -> Regularizer:
    """``kind`` as a :class:`Regularizer`, else a ValueError that lists them."""
    return choice(Regularizer, kind, "the regularizer")


@dataclass(frozen=True)
class Method:
    name: str
    label: str
    family: str  # "orthoskill" | "peft" | "joint" | "single" | "base"
    eps_vlm: float | None = None
    eps_head: float | None = None
    decoder: str | None = None  # orthoskill: "moe" | "frozen"
    peft_type: str | None = None  # peft: "LORA" | "OSF"
    fresh_adapter_per_skill: bool = False  # IncLoRA: merge after each skill, start a new adapter
    regularizer: Regularizer | None = None
    reg_lambda: float | None = None
    # orthoskill: the plugin's defaults, with no method flag (eps_* and decoder then say what they resolve to)
    default_recipe: bool = False
    args: tuple[str, ...] = ()  # orthoskill: further first-stage flags of the recipe

    @property
    def continual(self) -> bool:
        return self.family in ("orthoskill", "peft")


#: The paper's recipe (its bases, thresholds and merged adapters), under which its ablation cells differ.
PAPER = ("--policy.recipe=paper",)

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("orthoskill", "OrthoSkill", "orthoskill", 0.99, None, "moe", default_recipe=True),
        Method(
            "orthoskill_paper",
            "OrthoSkill (paper recipe)",
            "orthoskill",
            0.99,
            0.9999,
            "moe",
            args=("--policy.recipe=paper",),
        ),
        Method(
            "routed_lora_bank",
            "Routed LoRA bank (one adapter per skill)",
            "orthoskill",
            decoder="moe",
            args=("--policy.skill_adapters=all",),
        ),
        Method("keeplora", "KeepLoRA (Unified-Frozen)", "orthoskill", 0.999, 0.999, "frozen", args=PAPER),
        Method("separated_frozen", "Separated-Frozen", "orthoskill", 0.99, 0.9999, "frozen", args=PAPER),
        Method("unified_moe", "Unified-MoE", "orthoskill", 0.999, 0.999, "moe", args=PAPER),
        Method("seqlora", "SeqLoRA (peft LORA)", "peft", peft_type="LORA"),
        Method("inclora", "IncLoRA (fresh LoRA per skill)", "peft", peft_type="LORA", fresh_adapter_per_skill=True),
        Method("peft_osf", "peft OSF", "peft", peft_type="OSF"),
        Method("ewc", "EWC (on SeqLoRA)", "peft", peft_type="LORA", regularizer=Regularizer.EWC, reg_lambda=30_000.0),
        Method(
            "olora",
            "O-LoRA (on IncLoRA)",
            "peft",
            peft_type="LORA",
            fresh_adapter_per_skill=True,
            regularizer=Regularizer.OLORA,
            reg_lambda=100.0,
        ),
        Method("joint", "Joint multi-task (upper bound)", "joint"),
        Method("single", "Single skill (each alone from the warm base)", "single", peft_type="LORA"),
        Method("base", "Warm base (floor)", "base"),
    )
}

#: The paper's ablation table: (threshold, decoder) -> method.
ABLATION_CELLS = {
    ("Unified", "Frozen"): "keeplora",
    ("Separated", "Frozen"): "separated_frozen",
    ("Unified", "MoE"): "unified_moe",
    ("Separated", "MoE"): "orthoskill_paper",
}


def resolve(names: list[str]) -> list[Method]:
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; available: {sorted(METHODS)}")
    return [METHODS[n] for n in names]
