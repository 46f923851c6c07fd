"""``OrthoSkillPolicy``: a LeRobot policy that wraps a flow-matching base with OrthoSkill adapters.

The wrapped base keeps its own modules, inputs and outputs; :class:`~lerobot_orthoskill.OrthoSkillAdapter`
installs the MoE decoder in place of the base's velocity decoder and, during a skill, orthogonal
LoRA adapters on the eligible layers. With no skill learned yet the policy computes exactly what the
base computes.
"""

from __future__ import annotations

import builtins
import contextlib
from pathlib import Path
from typing import Any

import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class
from lerobot.policies.pretrained import PreTrainedPolicy, T
from torch import Tensor

from lerobot_orthoskill import OrthoSkillAdapter

from .configuration_orthoskill import OrthoSkillConfig
from .role_maps import resolve_roles

#: Batch key holding per-sample skill indices, read when ``routing == "oracle"``.
SKILL_INDEX_KEY = "skill_index"


class OrthoSkillPolicy(PreTrainedPolicy):
    config_class = OrthoSkillConfig
    name = "orthoskill"

    def __init__(self, config: OrthoSkillConfig, dataset_stats: dict | None = None, dataset_meta: Any = None, **kwargs):
        super().__init__(config)
        base_config = config.require_base()
        config.validate_features()
        base_cls = get_policy_class(base_config.type)
        if config.pretrained_path is None and config.base_path is not None:
            # A fresh run starts from the base's weights; a saved orthoskill checkpoint carries them itself.
            self.base = base_cls.from_pretrained(config.base_path, config=base_config)
        else:
            self.base = base_cls(base_config)
        role_map, min_dims = resolve_roles(base_config.type, self.base, config.role_map, config.min_adapted_dim)
        self.adapter = OrthoSkillAdapter.from_role_map(
            self.base,
            role_map,
            min_dims,
            config.budget(),
            rank=config.lora_rank,
            lora_alpha=config.lora_alpha,
            n_basis=config.n_basis,
        )
        self.base.requires_grad_(False)
        self.to(config.device)

    @classmethod
    def from_pretrained(
        cls: builtins.type[T],
        pretrained_name_or_path: str | Path,
        *,
        config: PreTrainedConfig | None = None,
        **kwargs: Any,
    ) -> T:
        hub_kwargs = {k: kwargs[k] for k in ("force_download", "token", "cache_dir", "local_files_only", "revision") if k in kwargs}
        if config is None:
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub_kwargs)
        if config.pretrained_path is None:
            # Marks the load as a checkpoint load: the base's weights come from this checkpoint.
            config.pretrained_path = Path(str(pretrained_name_or_path))
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    # ------------------------------------------------------------------ LeRobot policy API
    def reset(self) -> None:
        self.base.reset()

    def get_optim_params(self) -> dict:
        return self.adapter.trainable_parameters()

    def _routed(self, batch: dict[str, Tensor]):
        if self.config.routing == "oracle":
            if SKILL_INDEX_KEY not in batch:
                raise KeyError(f"routing='oracle' needs per-sample skill indices in batch[{SKILL_INDEX_KEY!r}]")
            return self.adapter.decoder.oracle(torch.as_tensor(batch[SKILL_INDEX_KEY]).flatten().long())
        return contextlib.nullcontext()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        with self._routed(batch):
            return self.base.forward(batch)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        with self._routed(batch):
            return self.base.predict_action_chunk(batch, **kwargs)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        with self._routed(batch):
            return self.base.select_action(batch, **kwargs)
