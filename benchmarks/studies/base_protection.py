"""How well each base's old skill is protected: orthoskill against sequential peft LoRA on the same layers.

    python -m orthoskill_bench.studies.base_protection --out benchmarks/results/base_protection.json

Per base (tiny, random-init, the bundled env's I/O: :mod:`orthoskill_bench.fixtures.bases`), two synthetic skills
through the real ``lerobot-train`` (stage 1 ``flip`` from the base, stage 2 ``pick`` from stage 1, the settings of
``tests/policies/test_lerobot_train.py``). Then, on the same frames and noise, the relative change of the decoder's
input features (the ActionHead's output) against the stage-1 model:

* ``old``: on the old skill's frames (forgetting), ``new``: on the new skill's frames (what stage 2 learned);
* for orthoskill's stage 2 and for plain sequential LoRA (peft, same layers, rank, lr and steps from the same
  stage-1 model); ``drift_ratio`` = orthoskill old / LoRA old, ``selectivity`` = old / new of each.

``--ablations`` adds pi0.5 with the paper's gradient bases (whole, without its time-only layers, without any VLM
layer: custom role maps), and X-VLA, SmolVLA and pi0 with bases grown from the layers' inputs (``basis_source``).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

from orthoskill_bench.common import write_json

STEPS = 40
ORTHOSKILL = [
    "--policy.lora_rank=4",
    "--policy.n_basis=4",
    "--policy.grad_max_batches=6",
    "--policy.optimizer_lr=1e-3",
    "--policy.scheduler_warmup_steps=0",
]
_PI05_HEAD = ["model.paligemma_with_expert.gemma_expert", "model.action_in_proj"]
_GRADIENT = ("--policy.basis_source=gradient",)
_ACTIVATION = ("--policy.basis_source=activation",)
#: name -> (base, custom role map or None, extra orthoskill arguments)
ABLATIONS: dict[str, tuple[str, dict | None, tuple[str, ...]]] = {
    "pi05_gradient_basis": ("pi05", None, _GRADIENT),
    "pi05_gradient_basis_without_time_layers": (
        "pi05",
        {
            "vlm": ["model.paligemma_with_expert.paligemma"],
            "action_head": _PI05_HEAD,
            "decoder": "model.action_out_proj",
            "exclude": ["*.lm_head", "*.dense"],
        },
        _GRADIENT,
    ),
    "pi05_gradient_basis_without_vlm_layers": (
        "pi05",
        {
            "vlm": ["model.paligemma_with_expert.paligemma"],
            "action_head": [*_PI05_HEAD, "model.time_mlp_in", "model.time_mlp_out"],
            "decoder": "model.action_out_proj",
            "exclude": ["*.lm_head", "model.paligemma_with_expert.paligemma.*"],
        },
        _GRADIENT,
    ),
    "pi05_activation_basis_eps_head_0.9999": ("pi05", None, (*_ACTIVATION, "--policy.eps_head=0.9999")),
    "xvla_activation_basis": ("xvla", None, _ACTIVATION),
    "smolvla_activation_basis": ("smolvla", None, _ACTIVATION),
    "pi0_activation_basis": ("pi0", None, _ACTIVATION),
}


def _train(kind: str, *args: str, log: Path) -> None:
    import subprocess

    from orthoskill_bench.fixtures.bases import lerobot_command

    common = ["--policy.device=cpu", "--policy.push_to_hub=false", "--num_workers=0", "--wandb.enable=false"]
    common += ["--batch_size=4", "--log_freq=100", f"--steps={STEPS}", f"--save_freq={STEPS}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1"}
    with log.open("w") as out:
        done = subprocess.run([*lerobot_command(kind, "train"), *common, *args], stdout=out, stderr=out, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"lerobot-train ({kind}) failed; its log: {log}")


def measure(kind: str, workdir: Path, role_map: dict | None = None, extra_args: tuple[str, ...] = ()) -> dict:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from peft import LoraConfig, inject_adapter_in_model

    from lerobot_orthoskill_envs import spec
    from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
    from lerobot_policy_orthoskill.stage import GradientPassData, keep_checkpoint_statistics
    from orthoskill_bench.fixtures.bases import building, write_tiny_base
    from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset

    base = write_tiny_base(kind, workdir)
    data = workdir / "data"
    for skill in ("flip", "pick"):
        write_skill_dataset(
            data / skill,
            skill,
            episodes=4,
            frames=16,
            state_dim=spec.STATE_DIM,
            action_dim=spec.ACTION_DIM,
            cameras=spec.CAMERAS,
        )

    def dataset(skill):
        return [f"--dataset.repo_id=orthoskill/{skill}", f"--dataset.root={data / skill}"]

    def checkpoint(skill):
        return workdir / skill / "checkpoints" / "last" / "pretrained_model"

    extra = [f"--policy.role_map={json.dumps(role_map)}"] if role_map else []
    extra += list(extra_args)
    first = ["--policy.type=orthoskill", f"--policy.base_path={base}", "--policy.skill=flip", *ORTHOSKILL, *extra]
    _train(kind, *first, *dataset("flip"), f"--output_dir={workdir / 'flip'}", log=workdir / "flip.log")
    second = [f"--policy.path={checkpoint('flip')}", "--policy.skill=pick"]
    _train(kind, *second, *dataset("pick"), f"--output_dir={workdir / 'pick'}", log=workdir / "pick.log")

    with building(kind):
        after_flip = OrthoSkillPolicy.from_pretrained(checkpoint("flip"))
        after_pick = OrthoSkillPolicy.from_pretrained(checkpoint("pick"))

    def batches(policy, skill, n=4, as_trained=False):
        meta = LeRobotDatasetMetadata(f"orthoskill/{skill}", root=data / skill)
        if as_trained:  # normalized as a stage started from policy's checkpoint reads it (normalization_stats)
            keep_checkpoint_statistics(policy.config, meta)
        return list(GradientPassData(policy.config, meta).batches(shard=False))[:n]

    def features(policy, frames):
        seen = []
        hook = policy.adapter.decoder.register_forward_pre_hook(lambda _m, a: seen.append(a[0].detach().clone()))
        with torch.no_grad():
            for i, batch in enumerate(frames):
                torch.manual_seed(i)
                policy.base.forward(batch)
        hook.remove()
        return torch.cat([x.flatten(0, -2) for x in seen])

    def change(x, reference):
        return ((x - reference).norm() / reference.norm()).item()

    old_frames, new_frames = batches(after_flip, "flip"), batches(after_flip, "pick", as_trained=True)
    old_ref, new_ref = features(after_flip, old_frames), features(after_flip, new_frames)
    ortho = {"old": change(features(after_pick, old_frames), old_ref)}
    ortho["new"] = change(features(after_pick, new_frames), new_ref)

    sequential = copy.deepcopy(after_flip)
    targets = [layer.name for layer in sequential.adapter.layers]
    inject_adapter_in_model(LoraConfig(r=4, lora_alpha=4, target_modules=targets, lora_dropout=0.0), sequential.base)
    params = [p for n, p in sequential.base.named_parameters() if "lora_" in n]
    optimizer = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.0)
    train_frames = batches(sequential, "pick", n=32, as_trained=True)  # what orthoskill's stage 2 trained on
    sequential.train()
    torch.manual_seed(0)
    for step in range(STEPS):
        loss, _ = sequential.base.forward(train_frames[step % len(train_frames)])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    sequential.eval()
    lora = {"old": change(features(sequential, old_frames), old_ref)}
    lora["new"] = change(features(sequential, new_frames), new_ref)
    for result in (ortho, lora):
        result["selectivity"] = result["old"] / result["new"]
    first = after_pick.adapter.skills[0]
    return {
        "basis_source": str(after_flip.config.basis_source),
        "adapted_layers": len(after_flip.adapter.layers),
        "first_skill": {"added_dims_by_role": first.added_dims_by_role, "sor_by_role": first.sor_by_role},
        "orthoskill": ortho,
        "sequential_lora": lora,
        "drift_ratio": ortho["old"] / lora["old"],
    }


def main(argv: list[str] | None = None) -> int:
    from orthoskill_bench.fixtures.bases import BASES

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/base_protection.json"))
    parser.add_argument("--bases", nargs="+", default=list(BASES), choices=BASES)
    parser.add_argument("--ablations", action="store_true", help="add the pi0.5 role-map ablations")
    parser.add_argument(
        "--policy-arg",
        action="append",
        default=[],
        help="an extra --policy.<field>=<value> for the orthoskill stages (repeatable), e.g. "
        "--policy.basis_source=activation",
    )
    args = parser.parse_args(argv)
    import torch

    runs = [(kind, kind, None, ()) for kind in args.bases]
    if args.ablations:
        runs += [(name, *spec) for name, spec in ABLATIONS.items()]
    results = {}
    with tempfile.TemporaryDirectory(prefix="base_protection_") as tmp:
        for name, kind, role_map, extra in runs:
            workdir = Path(tmp) / name
            workdir.mkdir()
            results[name] = {"base": kind, **measure(kind, workdir, role_map, (*extra, *args.policy_arg))}
            print(name, json.dumps(results[name]), flush=True)
    write_json(
        args.out,
        {
            "machine": {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads()},
            "python": platform.python_version(),
            "command": "python -m orthoskill_bench.studies.base_protection "
            + " ".join(argv if argv is not None else sys.argv[1:]),
            "settings": {
                "steps": STEPS,
                "orthoskill": ORTHOSKILL + args.policy_arg,
                "lora": "peft r=4, alpha=4, AdamW lr 1e-3",
            },
            "results": results,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
