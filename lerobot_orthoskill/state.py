"""Saving and loading the OrthoSkill state of an :class:`~lerobot_orthoskill.OrthoSkillAdapter`.

Two files beside the model weights, neither of which can execute code when loaded:

* ``orthoskill_state.safetensors`` — per-layer subspace bases ``M`` (float32) and, when the checkpoint
  was taken during a skill, that skill's consolidation: the grown bases and the expert's routing basis;
* ``orthoskill_state.json`` — format version, the adapter's fingerprint (adapted layers, shapes,
  decoder size), the skill registry, per-layer ``m_k`` and the open stage, if any.

The decoder experts and the routing bases of finished skills are module parameters/buffers, so they
live in the model's own weight file. A checkpoint taken during a skill keeps the LoRA modules
unmerged (for an exact resume) *and* carries the consolidation computed at save time, so loading it
for inference or for the next skill gives a consolidated model (see :meth:`OrthoSkillAdapter.restore`).

A save's files are committed together (:class:`~lerobot_orthoskill.files.AtomicFileGroup`). A ``save_id`` carried
by every tensor file (safetensors metadata) and the JSON turns the one remaining window, a kill between the final
renames, into a "from another save" error instead of a silently mixed checkpoint.

Integrity (format 2). The JSON records each tensor file's size and xxh3-128 digest and a digest of its own
content; :meth:`AdapterState.read` and the plugin's loader check them before anything is decoded, so a flipped
byte anywhere is an error that names the file (xxh3: memory speed; damage, not tampering). Format-1 files (no
digests) still load (:mod:`lerobot_orthoskill.compat`).
The subspace bases are also checked for orthonormality (:func:`~lerobot_orthoskill.subspace.orthonormality_defect`).
"""

from __future__ import annotations

import json
import logging
import uuid
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import xxhash
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors
from torch import Tensor

from .adapter import AdapterSnapshot, Consolidation, OpenStage, OrthoSkillAdapter, SkillRecord
from .compat import UNDIGESTED_VERSIONS
from .files import (
    DIGEST_ALGORITHM,
    AtomicFileGroup,
    bytes_digest,
    file_digest,
    safetensors_metadata,
)
from .subspace import SkillSubspace, all_finite, orthonormality_defect

logger = logging.getLogger(__name__)

STATE_JSON = "orthoskill_state.json"
STATE_TENSORS = "orthoskill_state.safetensors"
#: 2 adds the integrity block (digests); 1 (no digests) is still read.
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)
#: The largest orthonormality defect a loaded basis may have. Bases grown here are re-orthonormalized above 1e-5
#: per entry of MᵀM − I (``subspace.ORTHONORMAL_TOL``) and measure ~1e-6; a damaged tensor measures 1 or more.
ORTHONORMALITY_TOLERANCE = 1e-2


class OrthoSkillStateError(ValueError):
    """An OrthoSkill state file is missing, corrupted, or belongs to another model."""


def check_digest(path: str | Path, expected: Mapping[str, Any], found: Mapping[str, Any]) -> None:
    """Refuse ``path`` when its size or digest (``found``) is not the one its save recorded (``expected``)."""
    if found["bytes"] != expected.get("bytes"):
        raise OrthoSkillStateError(
            f"{path} is corrupted: it has {found['bytes']} bytes, its save wrote {expected.get('bytes')} (truncated "
            "or overwritten); re-download the checkpoint (or copy it again), or use another checkpoint folder"
        )
    if found[DIGEST_ALGORITHM] != expected.get(DIGEST_ALGORITHM):
        raise OrthoSkillStateError(
            f"{path} is corrupted: its content does not match the {DIGEST_ALGORITHM} digest its save recorded in "
            f"{STATE_JSON} ({found[DIGEST_ALGORITHM]} vs {expected.get(DIGEST_ALGORITHM)}); re-download the "
            "checkpoint (hf download --force-download, or copy it again), or use another checkpoint folder"
        )


def check_save_id(path: str | Path, found: str | None, save_id: str) -> None:
    """Refuse a file whose save id is not the JSON's: it was written by another save. A file without one (an
    unreadable header, or not written by this plugin) is left to the digest check, which calls it corrupted."""
    if found is not None and found != save_id:
        raise OrthoSkillStateError(
            f"{path} is from another save (its save id {found}, {STATE_JSON} has {save_id}): the folder mixes the "
            "files of two saves (a save killed between its final renames, or a file copied in from another "
            "checkpoint); use a folder written by one save: the previous checkpoint, or copy/download this one again"
        )


#: The consolidation's routing tensors (a mean, and bases with zeroed weak directions): not subspace bases.
_ROUTING_TENSORS = ("consolidated/routing_basis", "consolidated/routing_mean", "consolidated/routing_affine_basis")


def _content_digest(meta: Mapping[str, Any]) -> str:
    """The digest of the JSON state's own content (everything but the integrity block), in a canonical form."""
    canonical = json.dumps({k: v for k, v in meta.items() if k != "integrity"}, sort_keys=True, separators=(",", ":"))
    return xxhash.xxh3_128_hexdigest(canonical.encode())


def fingerprint(adapter: OrthoSkillAdapter) -> dict[str, Any]:
    """What a state file must match to be loaded into ``adapter``."""
    found = {
        "layers": [[spec.name, spec.role.value, spec.in_features, spec.out_features] for spec in adapter.layers],
        "decoder": [
            adapter.decoder_name,
            adapter.decoder.in_features,
            adapter.decoder.out_features,
            adapter.decoder.n_basis,
        ],
        "rank": adapter.rank,
    }
    if not adapter.decoder_experts:  # only when set, so format-1 files written before the option still match
        found["decoder_experts"] = False
    if adapter.routing_probe is not None:  # likewise: states without it routed on the decoder's input
        found["routing_probe"] = [adapter.routing_probe, adapter.decoder.routing_dim]
    if adapter.routed_layers:  # likewise: states without them route the decoder expert alone
        found["routed_layers"] = [
            [spec.name, spec.role.value, spec.in_features, spec.out_features] for spec in adapter.routed_layers
        ]
        found["routed_rank"] = adapter.routed_rank
    return found


def _routing_source(found: Mapping[str, Any]) -> str:
    probe = found.get("routing_probe")
    return "the decoder's input" if probe is None else f"the input of {probe[0]} (width {probe[1]})"


def _record_from_dict(data: Mapping[str, Any]) -> SkillRecord:
    return SkillRecord(**dict(data))


@dataclass
class AdapterState:
    """An adapter's saved state, read from a checkpoint folder (see module docstring)."""

    meta: dict[str, Any]
    tensors: dict[str, Tensor]
    #: Each subspace basis's orthonormality defect, measured by :meth:`read` (which refuses a bad one).
    base_defects: dict[str, float] = field(default_factory=dict)

    # ---------------------------------------------------------------- writing
    @classmethod
    def capture(
        cls,
        adapter: OrthoSkillAdapter,
        consolidation: Consolidation | None = None,
        stage_info: Mapping[str, Any] | None = None,
        save_id: str | None = None,
    ) -> AdapterState:
        """The state of ``adapter`` now; ``consolidation`` is required while a skill is open."""
        if adapter.in_skill and consolidation is None:
            raise ValueError(
                f"skill {adapter.current_skill!r} is still open: consolidate it (adapter.consolidate(G_k)) "
                "before saving"
            )
        tensors: dict[str, Tensor] = {}
        dims: dict[str, list[int]] = {}
        stage = None
        for name, live in adapter.subspaces.items():
            tensors[f"subspace/{name}"] = live.basis.detach().to("cpu", torch.float32).contiguous()
            dims[name] = list(live.skill_dims)
        if consolidation is not None:
            grown_dims = {}
            for name, grown in consolidation.subspaces.items():
                tensors[f"consolidated/{name}"] = grown.basis.detach().to("cpu", torch.float32).contiguous()
                grown_dims[name] = list(grown.skill_dims)
            if consolidation.routing_basis is not None:
                tensors["consolidated/routing_basis"] = (
                    consolidation.routing_basis.detach().to("cpu", torch.float32).contiguous()
                )
            if consolidation.routing_mean is not None:
                tensors["consolidated/routing_mean"] = (
                    consolidation.routing_mean.detach().to("cpu", torch.float32).contiguous()
                )
                tensors["consolidated/routing_affine_basis"] = (
                    consolidation.routing_affine_basis.detach().to("cpu", torch.float32).contiguous()
                )
            stage = {
                "skill": adapter.current_skill,
                "expert_index": adapter.decoder.active_expert,
                "record": consolidation.record.to_dict(),
                "consolidated_skill_dims": grown_dims,
                **dict(stage_info or {}),
            }
        meta = {
            "format_version": FORMAT_VERSION,
            "save_id": save_id,
            "fingerprint": fingerprint(adapter),
            "num_experts": adapter.decoder.num_experts,
            "skills": [record.to_dict() for record in adapter.skills],
            "skill_dims": dims,
            "stage": stage,
        }
        return cls(meta=meta, tensors=tensors)

    def write(
        self, directory: str | Path | AtomicFileGroup, digests: Mapping[str, Mapping[str, Any]] | None = None
    ) -> None:
        """Write both files (into an :class:`AtomicFileGroup` to commit them with other files). The JSON records
        the tensors file's digest, ``digests`` of the save's other tensor files (:func:`file_digest`) and its own."""
        if not isinstance(directory, AtomicFileGroup):
            with AtomicFileGroup(directory) as group:
                self.write(group, digests)
            return
        # every write is a save with an id of its own (captured without one: a fresh one), carried by both files
        save_id = self.meta.get("save_id") or uuid.uuid4().hex
        metadata = {"format_version": str(FORMAT_VERSION), "save_id": save_id}
        tensors = save_safetensors(self.tensors, metadata=metadata)
        directory.write_bytes(STATE_TENSORS, tensors)
        meta = {k: v for k, v in self.meta.items() if k != "integrity"}
        meta["save_id"], meta["format_version"] = save_id, FORMAT_VERSION
        meta["integrity"] = {
            "algorithm": DIGEST_ALGORITHM,
            "files": {**dict(digests or {}), STATE_TENSORS: bytes_digest(tensors)},
            "content": _content_digest(meta),
        }
        directory.write_bytes(STATE_JSON, (json.dumps(meta, indent=2) + "\n").encode())

    # ---------------------------------------------------------------- reading
    @classmethod
    def read(cls, json_file: str | Path, tensor_file: str | Path) -> AdapterState:
        json_file, tensor_file = Path(json_file), Path(tensor_file)
        for file in (json_file, tensor_file):
            if not file.is_file():
                raise OrthoSkillStateError(
                    f"{file.name} is missing next to the model weights ({file.parent}): this is not an orthoskill "
                    "checkpoint, or its save was interrupted; use a folder that a complete save wrote"
                )
        try:
            meta = json.loads(json_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise OrthoSkillStateError(
                f"{json_file} is corrupted (not valid JSON: {err}); re-download or re-save the checkpoint"
            ) from err
        if not isinstance(meta, dict) or meta.get("format_version") not in READABLE_VERSIONS:
            version = meta.get("format_version") if isinstance(meta, dict) else None
            raise OrthoSkillStateError(
                f"{json_file} has format version {version!r}; this lerobot_orthoskill reads versions "
                f"{list(READABLE_VERSIONS)} (a newer checkpoint needs a newer lerobot-policy-orthoskill)"
            )
        integrity = meta.get("integrity")
        if integrity is None and meta["format_version"] not in UNDIGESTED_VERSIONS:
            raise OrthoSkillStateError(f"{json_file} is corrupted: it lacks its integrity block")
        if integrity is not None and integrity.get("content") != _content_digest(meta):
            raise OrthoSkillStateError(
                f"{json_file} is corrupted: its content does not match the digest its save recorded in it (edited "
                "or damaged); re-download the checkpoint (or copy it again), or use another checkpoint folder"
            )
        data = tensor_file.read_bytes()
        if integrity is not None:  # the save id first: a whole file from another save is not "corrupted"
            check_save_id(tensor_file, safetensors_metadata(tensor_file).get("save_id"), meta.get("save_id"))
            check_digest(tensor_file, integrity["files"].get(STATE_TENSORS, {}), bytes_digest(data))
        try:
            tensors = load_safetensors(data)
        except (SafetensorError, ValueError, OSError) as err:
            raise OrthoSkillStateError(
                f"{tensor_file} is corrupted ({err}); re-download or re-save the checkpoint"
            ) from err
        required = ("fingerprint", "num_experts", "skills", "skill_dims", "stage")
        absent = [key for key in required if key not in meta]
        if absent:
            raise OrthoSkillStateError(f"{json_file} is corrupted: it lacks {absent}")
        state = cls(meta=meta, tensors=tensors)
        state.base_defects = state.check_bases()
        return state

    def verify_file(self, name: str, path: str | Path, save_id: str | None) -> bool:
        """Check another tensor file of this save (``model.safetensors``) against the save id (``save_id``: the
        one in its metadata) and the digest recorded here; False when the state predates digests (format 1)."""
        integrity = self.meta.get("integrity")
        if integrity is None:
            return False
        check_save_id(path, save_id, self.meta.get("save_id"))
        if name not in integrity["files"]:
            raise OrthoSkillStateError(f"{STATE_JSON} is corrupted: it records no digest for {name}")
        check_digest(path, integrity["files"][name], file_digest(path))
        return True

    def check_bases(self, tolerance: float = ORTHONORMALITY_TOLERANCE) -> dict[str, float]:
        """Every subspace basis's :func:`orthonormality_defect`, refused above ``tolerance``."""
        defects = {}
        for key, basis in self.tensors.items():
            if not key.startswith(("subspace/", "consolidated/")) or key in _ROUTING_TENSORS:
                continue
            if basis.ndim != 2:
                raise OrthoSkillStateError(f"{STATE_TENSORS} is corrupted: {key!r} has shape {tuple(basis.shape)}")
            defects[key] = orthonormality_defect(basis)
            if defects[key] > tolerance:
                raise OrthoSkillStateError(
                    f"{STATE_TENSORS} is corrupted: the basis {key!r} is not orthonormal (defect {defects[key]:.3g}, "
                    f"tolerance {tolerance:g}): the next skill would be learned on garbage; re-download the "
                    "checkpoint or use another checkpoint folder"
                )
        return defects

    @property
    def stage(self) -> dict[str, Any] | None:
        return self.meta["stage"]

    @property
    def skill_names(self) -> list[str]:
        names = [record["name"] for record in self.meta["skills"]]
        return names + ([self.stage["skill"]] if self.stage else [])

    def check_compatible(self, adapter: OrthoSkillAdapter) -> None:
        """Refuse a state written for another base, role map or LoRA rank."""
        saved, ours = self.meta["fingerprint"], fingerprint(adapter)
        if saved == ours:
            return
        problems = []
        if saved.get("rank") != ours["rank"]:
            problems.append(f"LoRA rank {saved.get('rank')} vs {ours['rank']}")
        if saved.get("decoder") != ours["decoder"]:
            problems.append(f"decoder {saved.get('decoder')} vs {ours['decoder']}")
        if (saved.get("routed_layers"), saved.get("routed_rank")) != (
            ours.get("routed_layers"),
            ours.get("routed_rank"),
        ):
            problems.append(
                f"routed skill adapters: {len(saved.get('routed_layers') or [])} layers at rank "
                f"{saved.get('routed_rank')} in the checkpoint, {len(ours.get('routed_layers') or [])} at rank "
                f"{ours.get('routed_rank')} here (--policy.skill_adapters / skill_adapter_rank)"
            )
        if saved.get("routing_probe") != ours.get("routing_probe"):
            problems.append(
                f"routing features: the checkpoint's statistics are of {_routing_source(saved)}, this model routes on "
                f"{_routing_source(ours)} (build the model with the routing features it was trained with)"
            )
        saved_layers = {tuple(x[:1]): x for x in saved.get("layers", [])}
        our_layers = {tuple(x[:1]): x for x in ours["layers"]}
        only_saved = sorted(k[0] for k in saved_layers.keys() - our_layers.keys())
        only_ours = sorted(k[0] for k in our_layers.keys() - saved_layers.keys())
        if only_saved or only_ours:
            problems.append(
                f"adapted layers differ (only in the checkpoint: {only_saved[:3]}, only in this model: {only_ours[:3]})"
            )
        changed = [k[0] for k in saved_layers.keys() & our_layers.keys() if saved_layers[k] != our_layers[k]]
        if changed:
            problems.append(f"layer shapes or roles differ, e.g. {changed[:3]}")
        raise OrthoSkillStateError(
            "the OrthoSkill state was written for another model: "
            + "; ".join(problems or ["fingerprints differ"])
            + ". Load the checkpoint with its own config (do not override base_config, lora_rank, role_map or "
            "min_adapted_dim)"
        )

    def decode(self, adapter: OrthoSkillAdapter) -> AdapterSnapshot:
        """The whole saved state as objects for ``adapter`` (on its device), every tensor checked first, so a bad
        file fails here, before any of it reaches the model (see :meth:`OrthoSkillAdapter.restore`)."""
        self.check_compatible(adapter)
        device = adapter.decoder.routing_bases.device

        def subspaces(prefix: str, dims: Mapping[str, list[int]]) -> dict[str, SkillSubspace]:
            found = {}
            for spec in adapter.layers:
                basis = self._tensor(f"{prefix}/{spec.name}", (spec.in_features, None)).to(device)
                found[spec.name] = SkillSubspace(spec.in_features, basis, list(dims[spec.name]))
            return found

        stage = None
        saved = self.stage
        if saved is not None:
            expert = None if saved["expert_index"] is None else int(saved["expert_index"])
            routing = mean = affine = None
            if expert is not None:
                decoder = adapter.decoder
                routing = self._tensor("consolidated/routing_basis", tuple(decoder.routing_bases.shape[1:]))
                if "consolidated/routing_mean" in self.tensors:  # (absent in states written before the affine rule)
                    mean = self._tensor("consolidated/routing_mean", (decoder.routing_dim,))
                    affine = self._tensor(
                        "consolidated/routing_affine_basis", tuple(decoder.routing_affine_bases.shape[1:])
                    )
            consolidation = Consolidation(
                subspaces=subspaces("consolidated", saved["consolidated_skill_dims"]),
                routing_basis=routing,
                record=_record_from_dict(saved["record"]),
                routing_mean=mean,
                routing_affine_basis=affine,
            )
            stage = OpenStage(saved["skill"], expert, int(saved.get("steps", 0)), consolidation)
        return AdapterSnapshot(
            num_experts=int(self.meta["num_experts"]),
            subspaces=subspaces("subspace", self.meta["skill_dims"]),
            skills=[_record_from_dict(r) for r in self.meta["skills"]],
            stage=stage,
        )

    def _tensor(self, key: str, shape: tuple[int | None, ...]) -> Tensor:
        if key not in self.tensors:
            raise OrthoSkillStateError(f"{STATE_TENSORS} is corrupted: it lacks {key!r}")
        tensor = self.tensors[key]
        if tensor.ndim != len(shape) or any(
            want is not None and got != want for got, want in zip(tensor.shape, shape, strict=True)
        ):
            raise OrthoSkillStateError(
                f"{STATE_TENSORS} is corrupted: {key!r} has shape {tuple(tensor.shape)}, expected {shape}"
            )
        if not all_finite(tensor):
            raise OrthoSkillStateError(f"{STATE_TENSORS} is corrupted: {key!r} has non-finite entries")
        return tensor
