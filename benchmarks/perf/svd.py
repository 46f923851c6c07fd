"""SVD cost of the between-skill bookkeeping on a 0.9 B-parameter X-VLA's adapted layers: LoRA A's top-r (exact vs
the randomized SVD, ``lerobot_orthoskill.subspace.randomized_svd``, that ``lora_init_svd="auto"`` takes on big
layers) and the subspace growth (Eq. 2: the randomized bracket, else the float64 Gram spectrum) against LAPACK's full
SVD, per layer shape, totalled over the layers a real base of that size adapts.

    python -m orthoskill_bench.perf.svd --out benchmarks/results/svd.json

The base is LeRobot's X-VLA built on the meta device (no weights, no download) with Florence-2-large's published
shapes (DaViT widths 256/512/1024/2048, depths 1/1/9/1; BART-large text side, d_model 1024, 12 layers, FFN 4096) and
X-VLA's 1024-wide, 24-block action transformer: its adapted layers (both dims ≥ the role's hidden size) are found by
the plugin's own role map. Each distinct shape is timed on a synthetic accumulated gradient (a decaying low-rank part
plus a noise floor) with an existing basis M holding a quarter of the input space, as after a few skills.
"""

from __future__ import annotations

import argparse
import collections
import functools
import os
import platform
import time
from pathlib import Path

import torch

from orthoskill_bench.common import write_json

FLORENCE_LARGE = {
    "vision_config": {
        "embed_dim": [256, 512, 1024, 2048],
        "depths": [1, 1, 9, 1],
        "num_heads": [8, 16, 32, 64],
        "num_groups": [8, 16, 32, 64],
        "projection_dim": 1024,
        "max_position_embeddings": 50,
        "max_temporal_embeddings": 100,
    },
    "text_config": {
        "d_model": 1024,
        "encoder_layers": 12,
        "decoder_layers": 12,
        "encoder_attention_heads": 16,
        "decoder_attention_heads": 16,
        "encoder_ffn_dim": 4096,
        "decoder_ffn_dim": 4096,
        "vocab_size": 51289,
    },
}


def xvla_09b_config():
    """LeRobot's ``XVLAConfig`` at X-VLA-0.9B's sizes: Florence-2-large and a 1024-wide, 24-block action transformer."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.xvla.configuration_xvla import XVLAConfig

    config = XVLAConfig(florence_config=FLORENCE_LARGE, hidden_size=1024, depth=24, num_heads=16, device="cpu")
    config.input_features = {
        "observation.images.image": PolicyFeature(FeatureType.VISUAL, (3, 224, 224)),
        "observation.state": PolicyFeature(FeatureType.STATE, (8,)),
    }
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    return config


def adapted_layer_shapes() -> tuple[collections.Counter, int]:
    from lerobot.policies.xvla.modeling_xvla import XVLAPolicy

    from lerobot_orthoskill.roles import discover_layers
    from lerobot_policy_orthoskill.role_maps import resolve_roles

    with torch.device("meta"):
        policy = XVLAPolicy(xvla_09b_config())
    parameters = sum(p.numel() for p in policy.parameters())
    role_map, min_dims = resolve_roles("xvla", policy)
    layers = discover_layers(policy, role_map, min_dim=min_dims)
    return collections.Counter((layer.in_features, layer.out_features) for layer in layers), parameters


def gradient(d_in: int, d_out: int, generator: torch.Generator) -> torch.Tensor:
    k = 32
    strong = (
        torch.randn(d_in, k, generator=generator)
        @ torch.diag(torch.logspace(2, 0, k))
        @ torch.randn(k, d_out, generator=generator)
    )
    return strong + 0.01 * torch.randn(d_in, d_out, generator=generator)


def best_of(fn, repeats: int, device: str = "cpu") -> float:
    seconds = []
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        started = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        seconds.append(time.perf_counter() - started)
    return min(seconds)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rank", type=int, default=32, help="LoRA rank (X-VLA fine-tunes use 16-64)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--quick", action="store_true", help="the smallest layer shape once (a smoke run)")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/svd.json"))
    args = parser.parse_args(argv)
    from lerobot_orthoskill.lora import orthogonal_lora_init
    from lerobot_orthoskill.subspace import SkillSubspace

    shapes, parameters = adapted_layer_shapes()
    print(
        f"X-VLA shaped like the 0.9 B base: {parameters / 1e9:.2f} B parameters, {sum(shapes.values())} adapted layers"
    )
    generator = torch.Generator().manual_seed(0)
    rows, totals = [], collections.Counter()
    if args.quick:
        shapes, args.repeats = collections.Counter(dict([min(shapes.items())])), 1
    for (d_in, d_out), count in sorted(shapes.items()):
        grad = gradient(d_in, d_out, generator).to(args.device)
        basis = torch.linalg.qr(torch.randn(d_in, d_in // 4, generator=generator)).Q.to(args.device)
        exact_a = orthogonal_lora_init(grad, basis, args.rank, svd="exact")
        auto_a = orthogonal_lora_init(grad, basis, args.rank, svd="auto")
        agreement = torch.linalg.svdvals(exact_a.T @ auto_a).min().item()
        subspace = SkillSubspace(d_in, basis.clone(), [basis.shape[1]])
        row = {
            "d_in": d_in,
            "d_out": d_out,
            "layers": count,
            "a_exact_s": best_of(
                functools.partial(orthogonal_lora_init, grad, basis, args.rank, svd="exact"), args.repeats, args.device
            ),
            "a_auto_s": best_of(
                functools.partial(orthogonal_lora_init, grad, basis, args.rank, svd="auto"), args.repeats, args.device
            ),
            "growth_s": best_of(
                lambda subspace=subspace, grad=grad: subspace.copy().grow(grad, 0.99), args.repeats, args.device
            ),
            # what the growth took before: LAPACK's full SVD of the projected gradient
            "growth_lapack_s": best_of(
                lambda grad=grad, basis=basis: torch.linalg.svd(grad - basis @ (basis.T @ grad), full_matrices=False),
                args.repeats,
                args.device,
            ),
            "a_subspace_agreement": agreement,
        }
        rows.append(row)
        for key in ("a_exact_s", "a_auto_s", "growth_s", "growth_lapack_s"):
            totals[key] += count * row[key]
        print(
            f"{d_in:>5} × {d_out:<5} ×{count:>3} layers: A exact {row['a_exact_s'] * 1e3:7.1f} ms, auto "
            f"{row['a_auto_s'] * 1e3:7.1f} ms (subspace agreement {agreement:.4f}); "
            f"growth {row['growth_s'] * 1e3:7.1f} ms (LAPACK {row['growth_lapack_s'] * 1e3:7.1f} ms)"
        )
    print(
        f"total over the adapted layers: A exact {totals['a_exact_s']:.1f} s, auto {totals['a_auto_s']:.1f} s "
        f"({totals['a_exact_s'] / totals['a_auto_s']:.1f}× faster); subspace growth {totals['growth_s']:.1f} s "
        f"(LAPACK {totals['growth_lapack_s']:.1f} s) "
        f"({args.device}, {torch.get_num_threads()} CPU threads)"
    )
    payload = {
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "threads": torch.get_num_threads(),
        "device": args.device,
        "gpu": torch.cuda.get_device_name() if args.device.startswith("cuda") else None,
        "base_parameters": parameters,
        "rank": args.rank,
        "rows": rows,
        "totals_s": dict(totals),
    }
    write_json(args.out, payload)


if __name__ == "__main__":
    main()
