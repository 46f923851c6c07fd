"""Why a skill is not learned by the LoRA stage (issue 27): the frozen velocity decoder, not the learning rate.

    MUJOCO_GL=egl python -m orthoskill_bench.studies.decoder_reach                  # slide_right and slide_left
    MUJOCO_GL=egl python -m orthoskill_bench.studies.decoder_reach --report         # the table only

One skill's stage from the ``quick`` preset (the default)'s warm base, on its demos, at the preset's steps, batch and
schedule, in four recipes that differ in what is trained:

* ``lora_frozen_decoder``: LoRA on the adapted layers only (the recipe before this study);
* ``lora_frozen_decoder_lr3x``: the same at three times the learning rate;
* ``lora_trained_decoder``: LoRA plus the velocity decoder trained in full (``--peft.full_training_modules``: the
  peft baselines' recipe since this study);
* ``full_finetune``: every parameter, lr 1e-3 (X-VLA's own differential rates below it).

Each is evaluated on 20 rollouts at the benchmark's evaluation seeds. Writes
``docs/results/learnability/decoder_reach.json``. The X-VLA's decoder is a ``DomainAwareLinear``, which peft cannot
put LoRA on: left frozen it maps the last hidden state to actions as the warm base learned it, and a skill whose
actions that map does not reach is not learned however the layers before it move.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path
from typing import Any

from orthoskill_bench.common import write_json
from orthoskill_bench.studies import machine, quick_stage_setup

REPO = Path(__file__).resolve().parents[2]  # the repository (this file is benchmarks/studies/…)
RECIPES = ("lora_frozen_decoder", "lora_frozen_decoder_lr3x", "lora_trained_decoder", "full_finetune")
FULL_FINETUNE_LR = 1e-3


def recipe_args(recipe: str, cfg, data, base: Path, skill: str, out: Path) -> list[str]:
    """``lerobot-train`` arguments of one recipe: the benchmark's own stage, with what the recipe changes."""
    from orthoskill_bench.methods import METHODS
    from orthoskill_bench.train import adapted_layer_regex, common_args, stage_args

    if recipe not in RECIPES:
        raise ValueError(f"unknown recipe {recipe!r} ({', '.join(RECIPES)})")
    lr = {"lora_frozen_decoder_lr3x": 3 * cfg.lr, "full_finetune": FULL_FINETUNE_LR}.get(recipe, cfg.lr)
    args = common_args(cfg, data.train(skill), out, cfg.stage_steps, lr=lr)
    if recipe == "full_finetune":
        return [*args, f"--policy.path={base}"]
    stage = stage_args(cfg, METHODS["seqlora"], skill, None, base, adapted_layer_regex(base))
    if recipe.startswith("lora_frozen_decoder"):
        stage = [a for a in stage if not a.startswith("--peft.full_training_modules=")]
    return [*args, *stage]


def loss_curve(log: Path) -> dict[str, float]:
    """``step → loss`` from a lerobot-train log."""
    return {m[0]: float(m[1]) for m in re.findall(r"step:(\d+) .*? loss:([0-9.]+)", log.read_text())}


def run_recipe(recipe: str, skill: str, cfg, data, base: Path, workdir: Path, threads: int) -> dict[str, Any]:
    from orthoskill_bench.evaluate import sim_success
    from orthoskill_bench.report import wilson_interval
    from orthoskill_bench.train import train_stage

    folder = workdir / "decoder_reach" / f"{skill}_{recipe}"
    args = recipe_args(recipe, cfg, data, base, skill, folder / "run")
    record = train_stage(folder, args, threads)
    sim = sim_success(
        record["checkpoint"],
        skill,
        image_size=cfg.image_size,
        obs_type=str(cfg.obs_type),
        rollouts=cfg.eval_rollouts,
        start_seed=cfg.eval_seed,
        spread=cfg.spread,
    )
    wins, n = sum(sim["successes"]), len(sim["successes"])
    return {
        "skill": skill,
        "recipe": recipe,
        "args": args,
        "loss": loss_curve(folder / "train.log"),
        "successes": wins,
        "rollouts": n,
        "ci95": list(wilson_interval(wins, n)),
        "train_seconds": record["seconds"],
    }


def table(payload: dict[str, Any]) -> str:
    lines = ["| skill | recipe | final loss | success | 95 % interval |", "|---|---|---|---|---|"]
    for run in payload["runs"].values():
        final = run["loss"][max(run["loss"], key=int)] if run["loss"] else float("nan")
        low, high = run["ci95"]
        lines.append(
            f"| {run['skill']} | {run['recipe']} | {final:.3f} | {run['successes']}/{run['rollouts']} "
            f"| [{100 * low:.0f}, {100 * high:.0f}] % |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--skills", nargs="*", default=["slide_right", "slide_left"])
    parser.add_argument("--recipes", nargs="*", default=list(RECIPES))
    parser.add_argument("--workdir", type=Path, default=REPO / "outputs" / "suite_sizing")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "learnability" / "decoder_reach.json")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--report", action="store_true", help="print the table of what --out holds")
    args = parser.parse_args()
    payload = json.loads(args.out.read_text()) if args.out.exists() else {"runs": {}}
    if not args.report:
        cfg, data, base = quick_stage_setup(args.workdir, args.threads)
        for skill in args.skills:
            for recipe in args.recipes:
                payload["runs"][f"{skill}/{recipe}"] = run_recipe(
                    recipe, skill, cfg, data, base, args.workdir.resolve(), args.threads
                )
                payload.update(
                    stage_steps=cfg.stage_steps,
                    machine=machine(),
                    threads=args.threads,
                    command="python -m orthoskill_bench.studies.decoder_reach",
                )
                write_json(args.out, payload)
    print(table(payload))


if __name__ == "__main__":
    main()
