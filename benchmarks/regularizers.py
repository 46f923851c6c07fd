"""EWC and O-LoRA, the paper's regularization baselines, on top of LeRobot's own PEFT LoRA training.

Both run each stage through ``lerobot-train`` (LeRobot's main, via :func:`main` here) with one addition: the
training loss gains the method's penalty, read from the previous stage's regularizer state
(``regularizer.safetensors``, written by the benchmark after each stage):

* **EWC** (Kirkpatrick et al.) on SeqLoRA's single adapter: ``λ/2 Σ F (θ − θ*)²`` over the trained parameters (the
  LoRA parameters and the velocity decoder trained in full, peft's ``modules_to_save``), ``F``
  the diagonal empirical Fisher (squared gradients of the flow-matching loss, averaged over the stage's
  batches) summed over the past skills, ``θ*`` the parameters after the last skill (online EWC). Paper Table 5:
  λ = 30 000, Fisher over the stage's data (here the same batches as orthoskill's gradient passes).
* **O-LoRA** (Wang et al.) on IncLoRA's fresh adapter per skill: ``λ Σ_layers ‖A_past A_kᵀ‖²`` between the
  current ``A`` and the ``A`` of every past skill (kept in the state after their adapters are merged). Paper
  Table 5: λ = 100.

Parameter keys are the trained parameters' names relative to the policy, without PEFT's wrapper prefix and adapter
name (``model.vlm….q_proj.lora_A.weight``, ``model.transformer.action_decoder.fc.weight``), so the files match
however the model was loaded.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import torch
from safetensors.torch import load_file, save

from .common import atomic_write_bytes
from .methods import Regularizer, parse_regularizer

STATE_FILE = "regularizer.safetensors"
ENV_KIND, ENV_STATE, ENV_LAMBDA = (
    "ORTHOSKILL_BENCH_REGULARIZER",
    "ORTHOSKILL_BENCH_REGULARIZER_STATE",
    "ORTHOSKILL_BENCH_REGULARIZER_LAMBDA",
)


def lora_key(name: str) -> str:
    """``base_model.model.x.lora_A.default.weight`` → ``x.lora_A.weight``;
    ``base_model.model.d.modules_to_save.default.fc.weight`` → ``d.fc.weight``."""
    name = name.removeprefix("base_model.model.")
    name = re.sub(r"\.modules_to_save\.[^.]+\.", ".", name)
    return re.sub(r"\.(lora_[AB])\.[^.]+\.weight$", r".\1.weight", name)


def lora_parameters(model: torch.nn.Module, trainable_only: bool = True) -> dict[str, torch.nn.Parameter]:
    """The adapter's parameters: LoRA's and those of the modules peft trains in full (``modules_to_save``)."""
    return {
        lora_key(n): p
        for n, p in model.named_parameters()
        if (".lora_" in n or ".modules_to_save." in n) and (p.requires_grad or not trainable_only)
    }


def penalty(kind: str, params: dict[str, torch.Tensor], state: dict[str, torch.Tensor], lam: float) -> torch.Tensor:
    """The method's penalty on the adapter's current parameters (0 when there is no past skill)."""
    kind = parse_regularizer(kind)
    total = next(iter(params.values())).new_zeros(())
    if kind is Regularizer.EWC:
        for key, value in params.items():
            if f"fisher/{key}" in state:
                anchor = state[f"anchor/{key}"].to(value)
                total = total + (state[f"fisher/{key}"].to(value) * (value - anchor).square()).sum()
        return 0.5 * lam * total
    for key, value in params.items():  # O-LoRA
        if key.endswith("lora_A.weight") and f"past_A/{key}" in state:
            total = total + (state[f"past_A/{key}"].to(value) @ value.T).square().sum()
    return lam * total


def read_state(path: str | Path | None) -> dict[str, torch.Tensor]:
    return load_file(str(path)) if path and Path(path).exists() else {}


def write_state(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    atomic_write_bytes(path, save({k: v.detach().to("cpu", torch.float32).contiguous() for k, v in tensors.items()}))


def olora_state(previous: dict[str, torch.Tensor], checkpoint: Path) -> dict[str, torch.Tensor]:
    """O-LoRA after a stage: append the stage's ``A`` (from its saved adapter) to the past skills' ``A``."""
    adapter = {lora_key(k): v for k, v in load_file(str(checkpoint / "adapter_model.safetensors")).items()}
    state = dict(previous)
    for key, a in adapter.items():
        if key.endswith("lora_A.weight"):
            past = previous.get(f"past_A/{key}")
            state[f"past_A/{key}"] = a if past is None else torch.cat([past, a])
    return state


def ewc_state(
    previous: dict[str, torch.Tensor], policy: torch.nn.Module, batches, seed: int = 0
) -> dict[str, torch.Tensor]:
    """EWC after a stage: add this skill's diagonal empirical Fisher (squared loss gradients of the adapter's
    parameters, averaged over ``batches``, already preprocessed) and move the anchor to the current values."""
    from lerobot_orthoskill.gradients import accumulate_gradients

    params = lora_parameters(policy)
    seen = iter(range(len(batches)))

    def loss(batch) -> torch.Tensor:
        torch.manual_seed(seed + next(seen))  # the flow-matching noise of each batch
        return policy.forward(batch)[0]

    with torch.random.fork_rng():
        # train mode, as the stage's own training steps ran
        fisher = accumulate_gradients(
            policy,
            params,
            batches,
            loss,
            eval_mode=False,
            squared=True,
            desc="EWC Fisher",
            progress=False,
            reduce=False,
        )
    state = {}
    for key, p in params.items():
        past = previous.get(f"fisher/{key}")
        current = fisher[key]
        state[f"fisher/{key}"] = current if past is None else past + current
        state[f"anchor/{key}"] = p.detach().float()
    return state


def install_penalty() -> None:
    """Add the configured penalty to every training forward of a PEFT-wrapped policy in this process."""
    if not os.environ.get(ENV_KIND):
        return
    kind = parse_regularizer(os.environ[ENV_KIND])  # checked before the run, not at its first step
    from peft import PeftModel

    state = read_state(os.environ.get(ENV_STATE))
    lam = float(os.environ[ENV_LAMBDA])
    original = PeftModel.forward

    def forward(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        if not (self.training and state and isinstance(out, tuple)):
            return out
        loss, info = out
        extra = penalty(kind, lora_parameters(self), state, lam)
        info = dict(info or {})
        info[f"{kind}_penalty"] = float(extra.detach())
        return loss + extra, info

    PeftModel.forward = forward


def main() -> None:
    """The bench's lerobot-train launcher (:mod:`.lerobot_train_compat`) with the configured penalty."""
    from .lerobot_train_compat import main as lerobot_train_main

    install_penalty()
    lerobot_train_main()


if __name__ == "__main__":
    main()
