"""What each learned skill adds to a checkpoint: parameters and bytes, against the method's formula
``d_h·(d_a + n_basis) + d_r·(1 + r) + Σ r_s·(d_in + d_out)`` (one decoder expert ``d_a × d_h``, the paper router's
basis ``d_h × n_basis``, the affine router's mean ``d_r`` and ``r = routing_rank`` principal directions ``d_r × r`` of
its routing features, ``d_r`` wide: the probe layer's input, as wide as the VLM's hidden size on X-VLA; and the
default recipe's routed ActionHead adapters, ``A`` and ``B`` of rank ``r_s`` on each ActionHead layer), with the
subspace bases ``M`` reported apart (training-time state), on a tiny and a mid-size LeRobot X-VLA; and, from the
shapes alone, at real size (SmolVLA 450 M, X-VLA 0.9 B).

    python -m orthoskill_bench.perf.footprint --out benchmarks/results/footprint.json

Skills are learned in this process through the policy's real lifecycle (pre-skill pass, adapters, save with the
post-skill consolidation, reload for the next skill), on small synthetic LeRobotDatasets, with no training steps:
what a skill adds does not depend on how long it trained. After each skill the checkpoint is exported closed
(``orthoskill export``: LoRA merged, nothing open) and its files are counted against the bare base's.
"""

from __future__ import annotations

import argparse
import math
import platform
import tempfile
from pathlib import Path

from orthoskill_bench.common import SIZES, build_xvla, start_stage, write_json

SKILLS = ("flip", "pick", "push")


def tensor_floats(path: Path, prefix: str = "") -> int:
    from lerobot_policy_orthoskill.checkpoint import weight_shapes

    return sum(math.prod(shape) for key, shape in weight_shapes(path).items() if key.startswith(prefix))


def routed_floats(layers, rank: int) -> int:
    """Floats one skill's routed adapters take: ``A`` (r × d_in) and ``B`` (d_out × r) on each routed layer."""
    return sum(rank * (layer.in_features + layer.out_features) for layer in layers)


def real_size(workdir: Path, ranks: tuple[int, ...] = (8, 16), routing_rank: int = 16, n_basis: int = 3) -> list[dict]:
    """What one skill adds at real size, from the shapes alone (models built on the meta device: no weights): the
    default recipe's routed ActionHead adapters at each rank, the decoder expert, the routing basis and statistics,
    on SmolVLA at smolvla_base's shapes (450 M) and X-VLA at 0.9 B's."""
    import torch
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    from lerobot_orthoskill import Role, discover_layers
    from lerobot_policy_orthoskill.role_maps import resolve_roles
    from orthoskill_bench.fixtures.other_bases import build_real_size_smolvla
    from orthoskill_bench.fixtures.tiny_bases import write_word_tokenizer
    from orthoskill_bench.perf.svd import xvla_09b_config

    rows = []
    with torch.device("meta"):
        config = xvla_09b_config()
        config.tokenizer_name = str(write_word_tokenizer(workdir / "tokenizer"))
        bases = {"xvla_0.9b": XVLAPolicy(config), "smolvla_450m": build_real_size_smolvla(workdir / "smolvla")}
    for name, policy in bases.items():
        role_map, min_dims = resolve_roles(policy.config.type, policy)
        layers = discover_layers(policy, role_map, min_dim=min_dims)
        head = [layer for layer in layers if layer.role is Role.ACTION_HEAD]
        decoder = policy.get_submodule(role_map.decoder)
        d_h, d_a = layers[0].in_features, None
        for attr in (("in_features", "out_features"), ("input_size", "output_size")):
            if hasattr(decoder, attr[0]):
                d_h, d_a = getattr(decoder, attr[0]), getattr(decoder, attr[1])
        d_r = policy.get_submodule(role_map.routing_probe or layers[0].name).in_features  # what the router reads
        base = sum(p.numel() for p in policy.parameters())
        fixed = d_h * (d_a + n_basis) + d_r * (1 + routing_rank)
        for rank in ranks:
            adapters = routed_floats(head, rank)
            rows.append(
                {
                    "base": name,
                    "base_parameters": base,
                    "skill_adapter_rank": rank,
                    "routed_layers": len(head),
                    "skill_adapter_floats": adapters,
                    "expert_and_routing_floats": fixed,
                    "floats_per_skill": adapters + fixed,
                    "share_of_base": (adapters + fixed) / base,
                }
            )
    return rows


def measure(size: str, workdir: Path, n_basis: int) -> dict:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    from lerobot_policy_orthoskill.cli import export_checkpoint
    from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset, write_xvla_base

    base = write_xvla_base(build_xvla(size, workdir), workdir / "base")
    base_floats = tensor_floats(base / "model.safetensors")
    base_bytes = (base / "model.safetensors").stat().st_size
    previous, rows = None, []
    for k, skill in enumerate(SKILLS, start=1):
        write_skill_dataset(workdir / skill, skill, episodes=2, frames=12)
        meta = LeRobotDatasetMetadata(f"orthoskill/{skill}", root=workdir / skill)
        policy = start_stage(
            skill, meta, base, previous, lora_rank=4, n_basis=n_basis, grad_max_batches=2, device="cpu"
        )
        decoder = policy.adapter.decoder
        d_h, d_a, rank, d_r = decoder.in_features, decoder.out_features, decoder.routing_rank, decoder.routing_dim
        routed = routed_floats(policy.adapter.routed_layers, policy.adapter.routed_rank)
        trained = workdir / f"stage{k}"
        policy.save_pretrained(trained)
        for file in base.iterdir():
            if file.name.startswith(("policy_preprocessor", "policy_postprocessor")):
                (trained / file.name).write_bytes(file.read_bytes())
        closed = export_checkpoint(trained, workdir / f"closed{k}")
        model = closed / "model.safetensors"
        rows.append(
            {
                "skills": k,
                "d_h": d_h,
                "d_a": d_a,
                "n_basis": n_basis,
                "routing_rank": rank,
                "d_route": d_r,
                "skill_adapter_floats": routed,
                "formula_floats_per_skill": d_h * (d_a + n_basis) + d_r * (1 + rank) + routed,
                "added_floats": tensor_floats(model) - base_floats,
                "added_bytes": model.stat().st_size - base_bytes,
                "expert_floats": sum(
                    tensor_floats(model, p) for p in ("base.model.transformer.action_decoder.experts.",)
                ),
                "subspace_basis_floats": tensor_floats(closed / "orthoskill_state.safetensors", "subspace/"),
                "state_file_bytes": (closed / "orthoskill_state.safetensors").stat().st_size,
            }
        )
        previous = trained
    for before, after in zip([None, *rows[:-1]], rows, strict=True):
        after["added_floats_this_skill"] = after["added_floats"] - (before["added_floats"] if before else 0)
        after["added_bytes_this_skill"] = after["added_bytes"] - (before["added_bytes"] if before else 0)
        after["basis_floats_this_skill"] = after["subspace_basis_floats"] - (
            before["subspace_basis_floats"] if before else 0
        )
    return {"size": size, "base_floats": base_floats, "base_bytes": base_bytes, "rows": rows}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="*", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--n-basis", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/footprint.json"))
    args = parser.parse_args(argv)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            results.append(measure(size, Path(tmp) / size, args.n_basis))
        at_real_size = real_size(Path(tmp) / "real", n_basis=args.n_basis)
    for row in at_real_size:
        print(
            f"{row['base']}: +{row['floats_per_skill']:,} floats per skill at skill adapter rank "
            f"{row['skill_adapter_rank']} ({row['routed_layers']} routed ActionHead layers), "
            f"{row['share_of_base']:.3%} of {row['base_parameters']:,}"
        )
    for result in results:
        for row in result["rows"]:
            extra = row["added_floats_this_skill"] - row["formula_floats_per_skill"]
            print(
                f"{result['size']:>5} skill {row['skills']}: +{row['added_floats_this_skill']:,} floats "
                f"(formula d_h·(d_a + n_basis) + d_r·(1 + r) + routed adapters = {row['d_h']}·({row['d_a']} + "
                f"{row['n_basis']}) + {row['d_route']}·(1 + {row['routing_rank']}) + {row['skill_adapter_floats']:,} = "
                f"{row['formula_floats_per_skill']:,}; +{extra}: the two routing flags, bools), "
                f"+{row['added_bytes_this_skill']:,} bytes; "
                f"total {row['added_floats'] / result['base_floats']:.3%} of the base; subspace bases "
                f"+{row['basis_floats_this_skill']:,} floats (training-time state)"
            )
    write_json(args.out, {"machine": platform.machine(), "results": results, "real_size": at_real_size})


if __name__ == "__main__":
    main()
