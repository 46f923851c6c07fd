"""Run under ``torchrun --nproc_per_node 2`` (gloo, CPU): the stage start and a save, as under ``accelerate launch``.

argv: base_dir dataset_root out_dir. Each rank writes ``rank<r>.safetensors`` with its LoRA ``A``
matrices and its (all-reduced) pre-skill gradients; rank 0 also saves a checkpoint while rank 1 waits.
"""

import sys
from pathlib import Path

import torch
import torch.distributed as dist
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
from safetensors.torch import save_file

from lerobot_orthoskill.bank import RoutedLoraLinear
from lerobot_orthoskill.lora import OrthogonalLoraLinear
from lerobot_policy_orthoskill.configuration_orthoskill import OrthoSkillConfig
from lerobot_policy_orthoskill.modeling_orthoskill import OrthoSkillPolicy
from lerobot_policy_orthoskill.stage import GradientPassData


def main() -> None:
    base, data, out = (Path(a) for a in sys.argv[1:4])
    dist.init_process_group("gloo")
    rank = dist.get_rank()
    meta = LeRobotDatasetMetadata("orthoskill/flip", root=data)

    def config():
        return OrthoSkillConfig(
            base_path=str(base), skill="flip", lora_rank=4, n_basis=4, grad_max_batches=6, device="cpu"
        )

    torch.manual_seed(100 + rank)  # ranks differ in RNG, as they may in a real launch; results must not
    plain = OrthoSkillPolicy(config())
    gradients = plain._gradient_pass("pre", GradientPassData(plain.config, meta), shard=True)
    policy = OrthoSkillPolicy(config(), dataset_meta=meta)
    tensors = {f"grad/{k}": v.contiguous() for k, v in gradients.items()}
    for name, module in policy.named_modules():
        if isinstance(module, OrthogonalLoraLinear):
            tensors[f"A/{name}"] = module.down_projection.detach().contiguous()
        elif isinstance(module, RoutedLoraLinear):  # the skill's routed adapter: A from the same all-reduced G′
            tensors[f"A/{name}"] = module.lora_A[0].detach().T.contiguous()
    save_file(tensors, str(out / f"rank{rank}.safetensors"))
    if rank == 0:  # lerobot-train saves on the main process only: the save-time pass must not wait for peers
        policy.save_pretrained(out / "checkpoint")
    dist.barrier()
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
