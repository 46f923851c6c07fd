"""OrthoSkill's plasticity and stability on the default suite (issue 27, item 5): what limits a new skill, what an
old one loses, and which of the method's knobs moves either.

    MUJOCO_GL=egl python -m orthoskill_bench.studies.plasticity                 # every variant (~35 min, 2 cores)
    MUJOCO_GL=egl python -m orthoskill_bench.studies.plasticity --report        # the tables only

OrthoSkill's chain over the first three skills of the ``quick`` preset's ordering (press_red_first, slide_left,
press_blue_first: two conflicting skills in one scene with a skill of the other scene between them), from the
preset's warm base, on its demos, at its steps, batch, schedule and evaluation seeds, in variants that change one
thing each:

* ``paper``: the benchmark's "OrthoSkill (paper recipe)" (gradient bases, ε 0.99 / 0.9999, rank 8, lr 1e-2);
* ``activation``: bases grown from the layers' inputs (``--policy.basis_source=activation``, GPM-style);
* ``activation_head099``: the same at ε_head 0.99 (the plugin's thresholds for activation bases);
* ``passes64``: gradient passes over 64 batches of 8 frames (the plugin's default) where the preset reads 16;
* ``rank16``: LoRA rank 16;
* ``lr3x``: three times the learning rate;
* ``alone``: one stage of press_blue_first from the warm base (no old subspace): the frozen ``A`` and the
  ``B``-only update at k = 1;
* ``routed_head``: each skill's ActionHead adapters routed with its decoder expert (``--policy.skill_adapters=
  action_head``), the VLM's orthogonal and merged with gradient bases;
* ``routed_head_activation``: the same with the VLM's bases grown from its inputs, skill adapters at rank 8;
* ``routed_head_activation_rank16``: the same at skill adapter rank 16 (the plugin's default recipe);
* ``routed_head_activation_eps095``: rank 8 with ε_VLM 0.95 (more of the VLM left to the new skill);
* ``routed_head_frozen_vlm``: routed ActionHead adapters, the VLM not adapted at all;
* ``routed_all``: a routed LoRA bank (``--policy.skill_adapters=all``): every adapted layer routed, nothing shared.

After every stage it evaluates every skill learned so far (20 rollouts each) and reads from the checkpoint where
the stage's pre-skill gradient lay (``pre_skill_gradient`` in the skill's record: the share of its energy inside
the old skills' bases, which the projection takes away, and inside the frozen ``A``) and each role's occupancy. On
every skill's held-out frames it measures what the stage did to them (:func:`leak_report`). Writes
``docs/results/plasticity/plasticity.json``; ``docs/results/plasticity/README.md`` reads it. Every variant changes
the paper's recipe (``--policy.recipe=paper``); the plugin's default recipe was chosen from the routed variants on
this chain (docs/design.md, "The default recipe routes each skill's ActionHead").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from orthoskill_bench.common import write_json
from orthoskill_bench.config import CPU_ORDERING
from orthoskill_bench.studies import machine, quick_stage_setup
from orthoskill_bench.studies.decoder_reach import loss_curve

REPO = Path(__file__).resolve().parents[2]  # the repository (this file is benchmarks/studies/…)
#: The ActionHead only (the VLM frozen): X-VLA's built-in map less its VLM; the router reads the VLM's output, the
#: input of ``vlm_proj`` (what the built-in map reads when no VLM layer is wide enough).
HEAD_ONLY = [
    '--policy.role_map={"vlm": [], "action_head": ["model.transformer"], '
    '"decoder": "model.transformer.action_decoder"}',
    "--policy.routing_probe=model.transformer.vlm_proj",
]
#: Routed ActionHead adapters with the VLM's bases grown from its inputs: what the routed variants share.
ROUTED_ACTIVATION = ["--policy.skill_adapters=action_head", "--policy.basis_source=activation"]
#: Each variant's first-stage arguments (later stages read them from the checkpoint they start from).
VARIANT_ARGS: dict[str, list[str]] = {
    "paper": [],
    "activation": ["--policy.basis_source=activation"],
    "activation_head099": ["--policy.basis_source=activation", "--policy.eps_head=0.99"],
    "passes64": ["--policy.grad_max_batches=64"],
    "rank16": [],
    "lr3x": [],
    "alone": [],
    # router-selected capacity: each skill's own ActionHead adapters, picked with its decoder expert
    "routed_head": ["--policy.skill_adapters=action_head"],
    # the routed recipe with its skill adapters at rank 8 (the plugin's default until the adjacent chain's study)
    "routed_head_activation": [*ROUTED_ACTIVATION, "--policy.skill_adapter_rank=8"],
    # more router-selected capacity (the plugin's default recipe), or a smaller VLM budget for the old skills
    "routed_head_activation_rank16": [*ROUTED_ACTIVATION, "--policy.skill_adapter_rank=16"],
    "routed_head_activation_eps095": [*ROUTED_ACTIVATION, "--policy.skill_adapter_rank=8", "--policy.eps_vlm=0.95"],
    "routed_head_frozen_vlm": ["--policy.skill_adapters=action_head", *HEAD_ONLY],
    # a routed LoRA bank: every adapted layer routed per skill, nothing shared ever written
    "routed_all": ["--policy.skill_adapters=all"],
}
VARIANTS = tuple(VARIANT_ARGS)
ALONE_SKILL = "press_blue_first"
#: The development chains: the default ordering's first three skills (a skill of the other scene between the
#: conflicting pair), and the same three with the conflicting pair adjacent (slide_left learned after both).
CHAINS: dict[str, tuple[str, ...]] = {
    "default": tuple(CPU_ORDERING[:3]),
    "adjacent": ("press_red_first", "press_blue_first", "slide_left"),
}


def run_key(variant: str, chain: str) -> str:
    """A run's key in the study's JSON: the variant, with the chain's name where it is not the default chain."""
    return variant if chain == "default" else f"{variant}@{chain}"


def variant_plan(variant: str, cfg, chain: str = "default") -> tuple[Any, list[str], float, list[str]]:
    """``(config, skills, lr, extra first-stage arguments)`` of one variant on one chain."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r} ({', '.join(VARIANTS)})")
    if chain not in CHAINS:
        raise ValueError(f"unknown chain {chain!r} ({', '.join(CHAINS)})")
    skills = [ALONE_SKILL] if variant == "alone" else list(CHAINS[chain])
    if variant == "rank16":
        cfg = dataclasses.replace(cfg, lora_rank=16)
    lr = 3 * cfg.lr if variant == "lr3x" else cfg.lr
    return cfg, skills, lr, list(VARIANT_ARGS[variant])


def stage_record(checkpoint: Path) -> dict[str, Any]:
    """The just-learned skill's record in a checkpoint: where its gradient lay, what it took, the occupancy."""
    state = json.loads((Path(checkpoint) / "orthoskill_state.json").read_text())
    # a stage's own checkpoint holds its skill open (closed by the next stage): its record is the stage's
    record = state["stage"]["record"] if state.get("stage") else state["skills"][-1]
    return {
        "pre_skill_gradient": record["metadata"].get("pre_skill_gradient"),
        "added_dims_by_role": record["added_dims_by_role"],
        "sor_by_role": record["sor_by_role"],
    }


def variant_args(
    variant: str, cfg, data, base: Path, skill: str, previous: Path | None, out: Path, chain: str = "default"
) -> list[str]:
    """``lerobot-train`` arguments of one stage of a variant: the benchmark's OrthoSkill stage, with what the variant
    changes (on the first stage; later stages read it from the checkpoint they start from)."""
    from orthoskill_bench.methods import METHODS
    from orthoskill_bench.train import common_args, stage_args

    cfg, _, lr, extra = variant_plan(variant, cfg, chain)
    args = [
        *common_args(cfg, data.train(skill), out, cfg.stage_steps, lr=lr),
        *stage_args(cfg, METHODS["orthoskill_paper"], skill, previous, base, ""),
    ]
    if previous is None:
        changed = {a.split("=", 1)[0] for a in extra}
        args = [a for a in args if a.split("=", 1)[0] not in changed] + extra
    return args


def run_variant(
    variant: str, cfg, data, base: Path, workdir: Path, threads: int, chain: str = "default"
) -> dict[str, Any]:
    from orthoskill_bench.evaluate import sim_success
    from orthoskill_bench.train import train_stage

    _, skills, _, _ = variant_plan(variant, cfg, chain)
    previous: Path | None = None
    stages = []
    for k, skill in enumerate(skills, start=1):
        folder = workdir / "plasticity" / run_key(variant, chain) / f"{k}_{skill}"
        args = variant_args(variant, cfg, data, base, skill, previous, folder / "run", chain)
        record = train_stage(folder, args, threads)
        before, previous = previous, Path(record["checkpoint"])
        measured = folder / "measured.json"  # the stage's evaluation, kept beside it (a rerun reuses both)
        if measured.exists():
            stages.append(json.loads(measured.read_text()))
            continue
        success = {}
        for old in skills[:k]:
            sim = sim_success(
                previous,
                old,
                image_size=cfg.image_size,
                obs_type=str(cfg.obs_type),
                rollouts=cfg.eval_rollouts,
                start_seed=cfg.eval_seed,
                spread=cfg.spread,
            )
            success[old] = {"successes": sum(sim["successes"]), "rollouts": len(sim["successes"])}
        stages.append(
            {
                "skill": skill,
                "args": args,
                "loss": loss_curve(folder / "train.log"),
                "success": success,
                "train_seconds": record["seconds"],
                **stage_record(previous),
                "leak": {} if before is None else leak_report(before, previous, skills[:k], cfg, data),
            }
        )
        write_json(measured, stages[-1])
    return {"variant": variant, "chain": chain, "skills": skills, "stages": stages}


def layer_inputs(policy, batch: dict[str, Any], seed: int = 0) -> dict[str, Any]:
    """Every adapted layer's inputs (rows) while the policy predicts the batch's action chunks (all denoising
    steps), seeded."""
    import torch

    from lerobot_orthoskill.surgery import get_submodule

    adapter, inputs, handles = policy.adapter, {}, []
    for layer in adapter.layers:

        def keep(module, args, name=layer.name):
            inputs.setdefault(name, []).append(args[0].detach().reshape(-1, args[0].shape[-1]).float())

        handles.append(get_submodule(adapter.model, layer.name).register_forward_pre_hook(keep))
    try:
        with torch.no_grad(), torch.random.fork_rng():
            torch.manual_seed(seed)
            policy.predict_action_chunk(batch)
    finally:
        for handle in handles:
            handle.remove()
    return {name: torch.cat(rows) for name, rows in inputs.items()}


def leak_report(before: Path, after: Path, skills: list[str], cfg, data) -> dict[str, Any]:
    """What one stage's update does to each skill's inputs, per role (means over the adapted layers):

    * ``protected``: the share of the skill's input energy inside the bases ``M`` the stage started from;
    * ``output_change``: ``‖X ΔWᵀ‖ / ‖X Wᵀ‖``, the stage's weight update ``ΔW`` against the layer's output, on the
      skill's inputs ``X`` (read from the model before the stage).

    For an old skill ``output_change`` is the leak the projection is meant to keep near 0; for the stage's own skill
    it is how far the update moved the layers where it was meant to."""
    from lerobot_orthoskill.roles import layers_by_role
    from lerobot_orthoskill.subspace import energy_share
    from lerobot_orthoskill.surgery import get_submodule
    from orthoskill_bench.evaluate import env_config, heldout_batch, load_policy

    env_cfg = env_config(skills[0], cfg.image_size, str(cfg.obs_type), cfg.spread)
    old, pre, _ = load_policy(before, env_cfg)
    new, _, _ = load_policy(after, env_cfg)
    report = {}
    for skill in skills:
        repo_id, root = data.heldout(skill)
        batch = heldout_batch(old.config, root, repo_id, cfg.heldout_frames)
        inputs = layer_inputs(old, pre({k: v for k, v in batch.items() if not k.startswith("action")}))
        by_role = {}
        for role, specs in layers_by_role(old.adapter.layers).items():
            protected, change = [], []
            for spec in specs:
                x = inputs[spec.name]
                weight = get_submodule(old.adapter.model, spec.name).weight.float()
                delta = get_submodule(new.adapter.model, spec.name).weight.float() - weight
                protected.append(energy_share(x.T, old.adapter.subspaces[spec.name].basis))
                change.append(float((x @ delta.T).norm() / (x @ weight.T).norm().clamp_min(1e-12)))
            if specs:
                by_role[role.value] = {
                    "protected": sum(protected) / len(protected),
                    "output_change": sum(change) / len(change),
                }
        report[skill] = by_role
    return report


def _pct(wins: int, n: int) -> str:
    return f"{100 * wins / n:.0f}"


def table(payload: dict[str, Any]) -> str:
    """One row per (variant, stage): success on each skill so far, final loss, where the gradient lay, occupancy."""
    skills = payload.get("skills") or []
    head = " | ".join(skills)
    lines = [
        f"| variant | after | {head} | final loss | G′ in old bases (VLM / head) | G′ in A (VLM / head) "
        "| SOR after (VLM / head) |",
        "|---|---|" + "---|" * len(skills) + "---|---|---|---|",
    ]
    for key, run in payload["runs"].items():
        for stage in run["stages"]:
            cells = [
                _pct(stage["success"][s]["successes"], stage["success"][s]["rollouts"]) if s in stage["success"] else ""
                for s in skills
            ]
            final = stage["loss"][max(stage["loss"], key=int)] if stage["loss"] else float("nan")
            grad = stage["pre_skill_gradient"] or {}

            def pair(key: str, grad=grad) -> str:
                return " / ".join(f"{grad.get(role, {}).get(key, 0.0):.2f}" for role in ("vlm", "action_head"))

            sor = " / ".join(f"{stage['sor_by_role'].get(role, 0.0):.2f}" for role in ("vlm", "action_head"))
            lines.append(
                f"| {key} | {stage['skill']} | {' | '.join(cells)} | {final:.3f} "
                f"| {pair('in_old_subspaces')} | {pair('in_lora')} | {sor} |"
            )
    lines += [
        "",
        "| variant | after | skill | inputs in the bases (VLM / head) | output change ‖XΔW‖/‖XW‖ (VLM / head) |",
        "|---|---|---|---|---|",
    ]
    for key, run in payload["runs"].items():
        for stage in run["stages"]:
            for skill, by_role in stage.get("leak", {}).items():
                own = " (its own)" if skill == stage["skill"] else ""

                def pair(key: str, by_role=by_role) -> str:
                    return " / ".join(
                        f"{by_role[role][key]:.2f}" if role in by_role else "—" for role in ("vlm", "action_head")
                    )

                lines.append(
                    f"| {key} | {stage['skill']} | {skill}{own} | {pair('protected')} | {pair('output_change')} |"
                )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS))
    parser.add_argument("--chain", choices=list(CHAINS), default="default", help="the development chain (CHAINS)")
    parser.add_argument("--workdir", type=Path, default=REPO / "outputs" / "suite_sizing")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "plasticity" / "plasticity.json")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--report", action="store_true", help="print the table of what --out holds")
    args = parser.parse_args()
    payload = json.loads(args.out.read_text()) if args.out.exists() else {"runs": {}}
    if not args.report:
        cfg, data, base = quick_stage_setup(args.workdir, args.threads)
        for variant in args.variants:
            payload["runs"][run_key(variant, args.chain)] = run_variant(
                variant, cfg, data, base, args.workdir.resolve(), args.threads, args.chain
            )
            payload.update(
                skills=list(CHAINS["default"]),
                stage_steps=cfg.stage_steps,
                machine=machine(),
                threads=args.threads,
                command="python -m orthoskill_bench.studies.plasticity",
            )
            write_json(args.out, payload)
    print(table(payload))


if __name__ == "__main__":
    main()
