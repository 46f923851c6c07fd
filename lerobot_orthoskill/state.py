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

All files of a save are first written in full under temporary names, then renamed into place
(:class:`AtomicFileGroup`): a save that fails or is killed while writing leaves the folder's previous
checkpoint untouched. A ``save_id`` shared by the state and the model file exposes the one remaining
window, a kill between the final renames, as a clear error instead of a silently mixed checkpoint.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save as save_safetensors
from torch import Tensor

from .orthoskill import AdapterSnapshot, Consolidation, OpenStage, OrthoSkillAdapter, SkillRecord
from .subspace import SkillSubspace

STATE_JSON = "orthoskill_state.json"
STATE_TENSORS = "orthoskill_state.safetensors"
FORMAT_VERSION = 1


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()  # read once, at import: os.umask can only be read by setting it


class OrthoSkillStateError(ValueError):
    """An OrthoSkill state file is missing, corrupted, or belongs to another model."""


class AtomicFileGroup:
    """Write several files so that none of them changes until all are fully written.

    ``path(name)`` gives a temporary path in the target folder to write to; :meth:`commit` renames
    them all into place (fast renames, after every slow write is done); on error nothing is renamed
    and the temporaries are removed, leaving the folder's previous files untouched.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self._pending: dict[Path, Path] = {}

    def path(self, name: str) -> Path:
        fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=self.directory)
        os.close(fd)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; the files are to be shared like any other
        self._pending[self.directory / name] = Path(tmp)
        return Path(tmp)

    def write_bytes(self, name: str, data: bytes) -> None:
        with open(self.path(name), "wb") as handle:
            handle.write(data)

    def commit(self) -> None:
        try:
            for tmp in self._pending.values():
                with open(tmp, "rb") as handle:
                    os.fsync(handle.fileno())
            for target, tmp in list(self._pending.items()):
                os.replace(tmp, target)
                del self._pending[target]
        finally:
            self.abort()  # whatever could not be renamed (a failed fsync or rename) is not left behind

    def abort(self) -> None:
        for tmp in self._pending.values():
            tmp.unlink(missing_ok=True)
        self._pending.clear()

    def __enter__(self) -> AtomicFileGroup:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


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

    def write(self, directory: str | Path | AtomicFileGroup) -> None:
        """Write both files (into an :class:`AtomicFileGroup` to commit them with other files)."""
        if not isinstance(directory, AtomicFileGroup):
            with AtomicFileGroup(directory) as group:
                self.write(group)
            return
        metadata = {"format_version": str(FORMAT_VERSION), "save_id": str(self.meta.get("save_id"))}
        directory.write_bytes(STATE_TENSORS, save_safetensors(self.tensors, metadata=metadata))
        directory.write_bytes(STATE_JSON, (json.dumps(self.meta, indent=2) + "\n").encode())

    # ---------------------------------------------------------------- reading
    @classmethod
    def read(cls, json_file: str | Path, tensor_file: str | Path) -> AdapterState:
        json_file, tensor_file = Path(json_file), Path(tensor_file)
        for file in (json_file, tensor_file):
            if not file.is_file():
                raise OrthoSkillStateError(
                    f"{file.name} is missing next to the model weights ({file.parent}): this is not an orthoskill "
                    "checkpoint, or its save was interrupted; use a checkpoint written by lerobot-train "
                    "--policy.type=orthoskill (checkpoints/last/pretrained_model)"
                )
        try:
            meta = json.loads(json_file.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise OrthoSkillStateError(
                f"{json_file} is corrupted (not valid JSON: {err}); re-download or re-save the checkpoint"
            ) from err
        try:
            tensors = load_safetensors(tensor_file.read_bytes())
        except (SafetensorError, ValueError, OSError) as err:
            raise OrthoSkillStateError(
                f"{tensor_file} is corrupted ({err}); re-download or re-save the checkpoint"
            ) from err
        if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
            version = meta.get("format_version") if isinstance(meta, dict) else None
            raise OrthoSkillStateError(
                f"{json_file} has format version {version!r}; this lerobot_policy_orthoskill reads version "
                f"{FORMAT_VERSION}"
            )
        required = ("fingerprint", "num_experts", "skills", "skill_dims", "stage")
        absent = [key for key in required if key not in meta]
        if absent:
            raise OrthoSkillStateError(f"{json_file} is corrupted: it lacks {absent}")
        return cls(meta=meta, tensors=tensors)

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
        if saved.get("routing_probe") != ours.get("routing_probe"):
            problems.append(
                f"routing features: the checkpoint's statistics are of {_routing_source(saved)}, this model routes on "
                f"{_routing_source(ours)} (set --policy.routing_features / routing_probe as the checkpoint was trained)"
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
        if not torch.isfinite(tensor).all():
            raise OrthoSkillStateError(f"{STATE_TENSORS} is corrupted: {key!r} has non-finite entries")
        return tensor
