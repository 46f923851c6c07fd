"""``orthoskill``: inspect and export skill checkpoints.

* ``orthoskill info <checkpoint>`` — the learned skills (dataset, steps, ``m_k`` and SOR per role),
  the open stage, the expert bank and the footprint against the base. Reads the JSON state, the state
  tensors (verified) and the model file's header: no model is built, nothing is executed from the checkpoint.
* ``orthoskill verify <checkpoint>`` — every check a load makes, without building the model: each tensor file
  against the size, digest and save id its save recorded, the subspace bases' orthonormality, and LeRobot's
  processor files. Exit status 0: complete and intact; 1: intact but incomplete (no processor files: the save
  was interrupted after the policy's files, or they were never written); 2: corrupted, or not a checkpoint.
  It changes nothing: temporaries a killed save left are listed (the next load or save removes them).
* ``orthoskill export <checkpoint> <out_dir>`` — a deployment copy with the stage closed: LoRA merged,
  routing basis bound, no training state. It loads in LeRobot like any skill checkpoint.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shutil
import sys
from pathlib import Path

from safetensors.numpy import load_file

from lerobot_orthoskill.files import temporary_name_pattern
from lerobot_orthoskill.state import (
    STATE_JSON,
    STATE_TENSORS,
    AdapterState,
    OrthoSkillStateError,
)

from . import checkpoint as checkpoint_format
from . import dataset_stats
from .checkpoint import MODEL_FILE, STAGING_PREFIX

#: LeRobot's processor pipelines a deployable checkpoint carries (``make_pre_post_processors`` loads them by name).
PROCESSOR_FILES = ("policy_preprocessor.json", "policy_postprocessor.json")


def _base_and_processors(checkpoint: Path) -> tuple[dict, dict[str, list[str] | None]]:
    """The base the checkpoint wraps (``config.json``) and the steps of each LeRobot processor pipeline (None: the
    file is missing, so LeRobot cannot rebuild the checkpoint's normalization and tokenization from it)."""
    config_file = checkpoint / "config.json"
    config = json.loads(config_file.read_text()) if config_file.is_file() else {}
    base = {"type": (config.get("base_config") or {}).get("type"), "path": config.get("base_path")}
    processors: dict[str, list[str] | None] = {}
    for name in PROCESSOR_FILES:
        file = checkpoint / name
        steps = json.loads(file.read_text()).get("steps", []) if file.is_file() else None
        processors[name] = None if steps is None else [s.get("registry_name") or s.get("class") for s in steps]
    return base, processors


def _normalization(checkpoint: Path, records: list[dict]) -> dict:
    """The statistics the checkpoint's preprocessor normalizes with (per feature: mode, size, the ranges of mean and
    std, the dimensions held still) and where they came from (the last skill's record)."""
    record = next((r["metadata"]["normalization"] for r in reversed(records) if "normalization" in r["metadata"]), None)
    features: dict[str, dict] = {}
    file = checkpoint / PROCESSOR_FILES[0]
    steps = json.loads(file.read_text()).get("steps", []) if file.is_file() else []
    step = next((s for s in steps if s.get("registry_name") == "normalizer_processor" and s.get("state_file")), None)
    if step is not None and (checkpoint / step["state_file"]).is_file():
        stats: dict[str, dict] = {}
        for flat, tensor in load_file(checkpoint / step["state_file"]).items():
            key, name = flat.rsplit(".", 1)
            stats.setdefault(key, {})[name] = tensor
        norm_map = step["config"].get("norm_map", {})
        modes = {
            key: norm_map.get(feature["type"], "IDENTITY")
            for key, feature in step["config"].get("features", {}).items()
        }
        normalized = [key for key, mode in modes.items() if mode != "IDENTITY" and key in stats]
        for key, row in dataset_stats.summary(stats, normalized).items():
            features[key] = {"mode": modes[key], **row}
    source = dataset_stats.origin_text(record) if record or features else None
    return {"from": source, "record": record, "features": features}


#: A routed skill adapter's factor in a state dict: ``<layer>.lora_A.<slot>`` / ``<layer>.lora_B.<slot>``.
ROUTED_FACTOR = re.compile(r"\.lora_[AB]\.\d+$")


def checkpoint_summary(checkpoint: str | Path) -> dict:
    """Everything ``orthoskill info`` prints, as a dict."""
    checkpoint = Path(checkpoint)
    if not (checkpoint / MODEL_FILE).is_file():
        raise FileNotFoundError(
            f"{checkpoint} has no {MODEL_FILE}: pass a pretrained_model folder "
            "(e.g. out/flip/checkpoints/last/pretrained_model)"
        )
    saved = AdapterState.read(checkpoint / STATE_JSON, checkpoint / STATE_TENSORS)
    meta = saved.meta
    decoder_name, d_in, d_out, n_basis = meta["fingerprint"]["decoder"]
    shapes = checkpoint_format.weight_shapes(checkpoint / MODEL_FILE)
    counts = {"base": 0, "experts": 0, "routing": 0, "skill_adapters": 0, "lora": 0}
    for key, shape in shapes.items():
        if ".experts." in key:
            counts["experts"] += math.prod(shape)
        elif ROUTED_FACTOR.search(key):  # routed skill adapters (peft's open-stage LoRA ends in ".weight")
            counts["skill_adapters"] += math.prod(shape)
        elif key.endswith(("routing_bases", "routing_means", "routing_affine_bases")):
            counts["routing"] += math.prod(shape)
        elif key.endswith(("has_routing_basis", "has_routing_stats")):
            continue
        elif ".lora_" in key:
            counts["lora"] += math.prod(shape)
        else:
            counts["base"] += math.prod(shape)
    bases = sum(math.prod(t.shape) for k, t in saved.tensors.items() if k.startswith("subspace/"))
    skills = [dict(r, status="learned") for r in meta["skills"]]
    if saved.stage:
        skills.append(
            dict(
                saved.stage["record"],
                status="learned in this checkpoint's run (merged on load; LoRA kept for --resume=true)",
            )
        )
    # the affine router's statistics per skill: a mean and routing_rank directions of its routing features (the
    # probe layer's input, or the decoder's: absent before that rule)
    affine = next((shape for key, shape in shapes.items() if key.endswith("routing_affine_bases")), None)
    routing_rank = int(affine[-1]) if affine else 0
    probe = meta["fingerprint"].get("routing_probe")
    d_route = int(affine[-2]) if affine else d_in
    # a frozen decoder (--policy.decoder=frozen) adds nothing per skill
    per_skill = d_in * (d_out + n_basis) + (d_route * (1 + routing_rank) if affine else 0)
    # routed skill adapters: A (r × d_in) and B (d_out × r) per skill on each routed layer
    routed_rank = meta["fingerprint"].get("routed_rank", 0)
    routed = sum(routed_rank * (d_i + d_o) for _, _, d_i, d_o in meta["fingerprint"].get("routed_layers", []))
    per_skill = per_skill + routed if meta["fingerprint"].get("decoder_experts", True) else 0
    base, processors = _base_and_processors(checkpoint)
    return {
        "checkpoint": str(checkpoint),
        "base": base,
        "processors": processors,
        "normalization": _normalization(checkpoint, skills),
        "skills": skills,
        "open_stage": saved.stage["skill"] if saved.stage else None,
        "expert_bank": {
            "decoder": decoder_name,
            "experts": meta["num_experts"],
            "d_in": d_in,
            "d_out": d_out,
            "n_basis": n_basis,
            "routing_rank": routing_rank,
            "routing_features": "decoder input" if probe is None else f"input of {probe[0]}",
            "d_route": d_route,
            "routed_layers": len(meta["fingerprint"].get("routed_layers", [])),
            "skill_adapter_rank": routed_rank,
            "skill_adapter_floats": routed,
        },
        "integrity": None
        if "integrity" not in meta
        else {"algorithm": meta["integrity"]["algorithm"], "files": sorted(meta["integrity"]["files"])},
        "adapted_layers": len(meta["fingerprint"]["layers"]),
        "parameters": counts,
        "floats_per_skill_at_inference": per_skill,
        "inference_overhead_vs_base": (counts["experts"] + counts["routing"] + counts["skill_adapters"])
        / max(counts["base"], 1),
        "subspace_basis_floats": bases,
    }


def verify_checkpoint(checkpoint: str | Path) -> dict:
    """What ``orthoskill verify`` checks and prints, as a dict (raises :class:`OrthoSkillStateError` when a file is
    corrupted or from another save)."""
    checkpoint = Path(checkpoint)
    if not (checkpoint / MODEL_FILE).is_file():
        raise FileNotFoundError(f"{checkpoint} has no {MODEL_FILE}: pass a pretrained_model folder")
    saved = checkpoint_format.read(checkpoint_format.locate(checkpoint, remove_leftovers=False))  # changes nothing
    integrity = saved.meta.get("integrity")
    defects = saved.base_defects
    _, processors = _base_and_processors(checkpoint)
    return {
        "checkpoint": str(checkpoint),
        "format_version": saved.meta["format_version"],
        "save_id": saved.meta.get("save_id"),
        "verified_files": None if integrity is None else {k: v["bytes"] for k, v in integrity["files"].items()},
        "digest": None if integrity is None else integrity["algorithm"],
        "bases": len(defects),
        "max_orthonormality_defect": max(defects.values(), default=0.0),
        "missing_processor_files": [name for name, steps in processors.items() if steps is None],
        "stale_temporaries": sorted(
            path.name
            for pattern in [*map(temporary_name_pattern, checkpoint_format.SAVED_FILES), f"{STAGING_PREFIX}*"]
            for path in checkpoint.glob(pattern)
        ),
    }


def _print_verify(report: dict) -> None:
    print(f"checkpoint: {report['checkpoint']} (format {report['format_version']}, save {report['save_id']})")
    if report["verified_files"] is None:
        print("digests: none (written before format 2): only the save ids and the bases are checked")
    for name, size in (report["verified_files"] or {}).items():
        print(f"ok {name}: {size:,} bytes, {report['digest']} digest and save id match")
    print(f"ok {report['bases']} subspace bases orthonormal (max defect {report['max_orthonormality_defect']:.2g})")
    if report["stale_temporaries"]:
        print(
            f"note: {len(report['stale_temporaries'])} temporaries of an interrupted save are here "
            f"({', '.join(report['stale_temporaries'])}); the next load or save removes them"
        )
    for name in report["missing_processor_files"]:
        print(
            f"INCOMPLETE: {name} is missing: LeRobot cannot rebuild this checkpoint's processors (the save was "
            "interrupted after the policy's files, or they were never written); use lerobot-train's previous "
            "checkpoint, or copy them from the checkpoint this one continues"
        )


def _print_info(summary: dict) -> None:
    bank = summary["expert_bank"]
    params = summary["parameters"]
    print(f"checkpoint: {summary['checkpoint']}")
    print(f"base: {summary['base']['type']} from {summary['base']['path']}")
    for name, steps in summary["processors"].items():
        print(
            f"{name}: "
            + ("MISSING: LeRobot cannot rebuild this checkpoint's processors" if steps is None else ", ".join(steps))
        )
    normalization = summary["normalization"]
    if normalization["features"]:
        print(f"normalization statistics: from {normalization['from']}")
        for key, row in normalization["features"].items():
            still = f"; held still (std ~0): dims {row['held_still']}" if row["held_still"] else ""
            print(
                f"  {key} ({row['dims']} dims, {row['mode']}): mean {row['mean'][0]:.4g} … {row['mean'][1]:.4g}, "
                f"std {row['std'][0]:.4g} … {row['std'][1]:.4g}{still}"
            )
    else:
        print("normalization statistics: none (the base normalizes no state or action with dataset statistics)")
    print(f"skills ({len(summary['skills'])}):")
    for record in summary["skills"]:
        data = record.get("metadata", {}).get("dataset") or {}
        dims = ", ".join(f"{role} {m}" for role, m in record["added_dims_by_role"].items())
        sor = ", ".join(f"{role} {v:.3f}" for role, v in record["sor_by_role"].items())
        print(f"  [{record['index']}] {record['name']:<16} {record['status']}")
        print(
            f"      dataset {data.get('repo_id')} (revision {data.get('revision')}), "
            f"steps {record.get('metadata', {}).get('steps')}"
        )
        print(f"      m_k: {dims}   SOR after: {sor}   paper-basis rank {record['routing_rank']}")
        timing = record.get("metadata", {}).get("timing_s")
        if timing:
            spent = sum(v for k, v in timing.items() if k != "training_loop")
            share = f" ({spent / timing['training_loop']:.1%} of it)" if timing.get("training_loop") else ""
            print(
                f"      bookkeeping {spent:.1f} s (gradient passes {timing.get('pre_gradient_pass', 0):.1f} + "
                f"{timing.get('post_gradient_pass', 0):.1f} s, SVDs {timing.get('pre_svd', 0):.2f} + "
                f"{timing.get('post_svd', 0):.2f} s, adapters and headroom "
                f"{timing.get('adapter_install', 0) + timing.get('gradient_headroom', 0):.2f} s) "
                f"vs training loop {timing.get('training_loop', 0):.1f} s{share}"
            )
        if record.get("saturated_layers"):
            print(f"      saturated layers: {len(record['saturated_layers'])}")
    print(
        f"expert bank: {bank['experts']} experts on {bank['decoder']} ({bank['d_in']} → {bank['d_out']}), "
        f"n_basis {bank['n_basis']}, "
        f"affine routing rank {bank['routing_rank']} on the {bank['routing_features']} (width {bank['d_route']})"
    )
    integrity = summary["integrity"]
    print(
        "integrity: no digests (written before format 2)"
        if integrity is None
        else f"integrity: {integrity['algorithm']} digests of {', '.join(integrity['files'])}, checked on every load "
        "(orthoskill verify checks them without loading)"
    )
    print(f"adapted layers: {summary['adapted_layers']}")
    print(
        f"parameters: base {params['base']:,}; experts {params['experts']:,}; routing bases {params['routing']:,}"
        + (f"; open-stage LoRA {params['lora']:,}" if params["lora"] else "")
    )
    print(
        f"inference footprint: +{summary['floats_per_skill_at_inference']:,} floats per skill "
        f"(d_h·(d_a + n_basis) + d_route·(1 + routing rank) + r·(d_in + d_out) per routed layer); "
        f"total {summary['inference_overhead_vs_base']:.4%} of the base"
    )
    print(
        f"subspace bases (training-time state, not needed for inference): {summary['subspace_basis_floats']:,} floats"
    )


def export_checkpoint(checkpoint: str | Path, out_dir: str | Path) -> Path:
    """Write a closed (merged) copy of ``checkpoint`` with its processor files to ``out_dir``."""
    from .modeling_orthoskill import OrthoSkillPolicy

    checkpoint, out_dir = Path(checkpoint), Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()):
        raise FileExistsError(f"{out_dir} is not empty; choose a new folder for the export")
    policy = OrthoSkillPolicy.from_pretrained(checkpoint)  # closes the open stage
    policy.save_pretrained(out_dir)
    for file in checkpoint.iterdir():
        if file.name.startswith(("policy_preprocessor", "policy_postprocessor")):
            shutil.copy2(file, out_dir / file.name)
    return out_dir


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="orthoskill", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    info = sub.add_parser("info", help="print a skill checkpoint's skills, m_k, SOR and footprint")
    info.add_argument("checkpoint")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    verify = sub.add_parser("verify", help="check a checkpoint's files against their digests, and its processors")
    verify.add_argument("checkpoint")
    verify.add_argument("--json", action="store_true", help="print the report as JSON")
    export = sub.add_parser("export", help="write a closed, merged copy of a checkpoint for deployment")
    export.add_argument("checkpoint")
    export.add_argument("out_dir")
    args = parser.parse_args(argv)
    try:
        if args.command == "info":
            summary = checkpoint_summary(args.checkpoint)
            print(json.dumps(summary, indent=2)) if args.json else _print_info(summary)
        elif args.command == "verify":
            report = verify_checkpoint(args.checkpoint)
            print(json.dumps(report, indent=2)) if args.json else _print_verify(report)
            return 1 if report["missing_processor_files"] else 0
        else:
            print(f"exported to {export_checkpoint(args.checkpoint, args.out_dir)}")
    except (OrthoSkillStateError, FileNotFoundError, FileExistsError) as err:
        print(f"orthoskill: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
