"""Routed skill adapters: a bank of per-skill LoRA factors on one linear layer, picked by the router (the layer math).

``y = x (W + A_k B_k)`` in the paper's layout, where ``k`` is the skill the router chose for the sample (the same
decision that picks the decoder expert, made once per chunk from features no skill moves). ``W`` is never written:
each skill's adapter is trained on its own data (``A_k`` from the top directions of its pre-skill gradient, frozen;
``B_k`` trained from zero) and kept apart from every other, so a later skill changes nothing an earlier one computes.
That is what keeps two skills that share every input but the instruction (conflicting partners) apart: the shared
weights cannot hold both, the router can.

Serving costs one model: at inference the chosen skill's ``W + A_k B_k`` is folded once (and kept while the router
keeps choosing that skill and the weights stay the same), so every denoising step runs the base layer's own single
matmul; a chunk routes once, at the first routed layer it reaches, and every later call checks the plan in a few
attribute reads. Training and mixed batches keep the factored form. Module surgery lives in
:class:`~lerobot_orthoskill.OrthoSkillAdapter`.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from .decoder import train_walking_parameter_lists_flat


def _version(tensor: Tensor) -> int:
    return -1 if tensor.is_inference() else tensor._version


class _NothingStands:
    """The router of a layer without one: no decision ever stands, so every call routes."""

    standing_decision = None


class RoutedLoraLinear(nn.Module):
    """A frozen ``nn.Linear`` plus one LoRA adapter per skill slot, selected per sample by ``route``.

    ``route(x)`` returns ``None`` (the base layer alone: no slot, or the pre-skill pass) or a
    :class:`~lerobot_orthoskill.decoder.RoutingDecision` whose ``experts`` index the slots. Slots follow the decoder's
    experts one to one. Factors are stored in torch layout: ``lora_A[k]`` is ``r × d_in``, ``lora_B[k]`` ``d_out × r``.
    """

    def __init__(self, base_layer: nn.Linear, rank: int, lora_alpha: float | None = None) -> None:
        super().__init__()
        if not isinstance(base_layer, nn.Linear):
            raise TypeError(f"routed skill adapters wrap nn.Linear layers, got {type(base_layer).__name__}")
        if rank <= 0 or rank > base_layer.in_features:
            raise ValueError(f"skill adapter rank must be in [1, {base_layer.in_features}], got {rank}")
        self.base_layer = base_layer
        self.base_layer.requires_grad_(False)
        self.rank = rank
        self.scaling = float(rank if lora_alpha is None else lora_alpha) / rank
        self.lora_A = nn.ParameterList()
        self.lora_B = nn.ParameterList()
        # set by the adapter (plain attributes, not submodules: the decoder is registered once, where it lives)
        self.__dict__["route"] = None
        self.__dict__["router"] = _NothingStands()
        self._folded: tuple | None = None  # (key, W + s·B_k A_k) of the slot last served at inference
        # the serving plan (see _serving): what calls read while the chunk's decision picks its slot
        self._plan: tuple | None = None
        self._slots = 0  # len(lora_A), kept as a plain int: the empty bank's calls read it before anything else

    @property
    def in_features(self) -> int:
        return self.base_layer.in_features

    @property
    def out_features(self) -> int:
        return self.base_layer.out_features

    @property
    def weight(self) -> Tensor:
        """The shared weight (never trained here): what the gradient passes read."""
        return self.base_layer.weight

    @property
    def bias(self) -> Tensor | None:
        return self.base_layer.bias

    @property
    def num_slots(self) -> int:
        return len(self.lora_A)

    def set_route(self, route: Callable[[Tensor], object] | None, router: object | None = None) -> None:
        """``route(x)``: the decision for this call (see the class doc). ``router``: an object whose
        ``standing_decision`` attribute is the decision that stands for the rest of the current chunk, or None while
        none does (nothing decided yet, an expert forced); a plan made while it stands serves the later calls that it
        routes to the same slot without asking ``route`` again (the decoder keeps it current: a plain attribute, read
        at every call). Without one every call routes."""
        self.__dict__["route"] = route
        self.__dict__["router"] = _NothingStands() if router is None else router
        self._plan = None

    def add_slot(self, down: Tensor | None = None) -> int:
        """Append a skill's adapter: ``A`` from ``down`` (paper layout ``d_in × r``; zeros when None, to be filled by
        a checkpoint's weights), ``B`` zero, so the layer's output is unchanged. Returns the slot index."""
        weight = self.base_layer.weight
        shape = (self.rank, self.in_features)
        if down is not None and tuple(down.shape) != (self.in_features, self.rank):
            raise ValueError(f"A must be ({self.in_features}, {self.rank}), got {tuple(down.shape)}")
        a = torch.zeros(shape, dtype=weight.dtype, device=weight.device) if down is None else down.T.to(weight)
        self.lora_A.append(nn.Parameter(a.contiguous(), requires_grad=False))
        self.lora_B.append(
            nn.Parameter(torch.zeros(self.out_features, self.rank, dtype=weight.dtype, device=weight.device))
        )
        self.lora_B[-1].requires_grad_(False)
        self._folded = self._plan = None
        self._slots = len(self.lora_A)
        return self._slots - 1

    def train_slot(self, index: int | None) -> None:
        """Make slot ``index``'s ``B`` the only trainable tensor of the layer (None: none)."""
        for i, up in enumerate(self.lora_B):
            up.requires_grad_(i == index)

    def delta_weight(self, index: int) -> Tensor:
        """``ΔW_k = s·B_k A_k`` in torch layout (``d_out × d_in``)."""
        return self.scaling * (self.lora_B[index] @ self.lora_A[index])

    def _folded_weight(self, index: int) -> Tensor:
        a, b = self.lora_A[index], self.lora_B[index]
        base = self.base_layer.weight
        key = (index, _version(a), _version(b), _version(base))
        if self._folded is None or self._folded[0] != key:
            with torch.no_grad():
                self._folded = (key, base + self.delta_weight(index).to(base.dtype))
        return self._folded[1]

    def train(self, mode: bool = True) -> RoutedLoraLinear:
        return train_walking_parameter_lists_flat(self, mode)

    def _serving(self, slot: int, x: Tensor) -> tuple:
        """A serving plan of ``slot`` for inputs like ``x``: ``(slot, batch, folded weight, bias, A, B, W, and their
        three versions)``, or None where none can be kept. The last plan is reused when it served the same slot and
        nothing it read has changed (a skill usually keeps the robot for many chunks)."""
        last = self._plan
        if last is not None and last[0] == slot and last[1] == x.size(0) and last[2].dtype == x.dtype:
            _, _, _, _, a, b, w, version_a, version_b, version_w = last
            if a._version == version_a and b._version == version_b and w._version == version_w:
                return last
        a, b, w = self.lora_A[slot], self.lora_B[slot], self.base_layer.weight
        folded = self._folded_weight(slot).to(x.dtype)
        if a.is_inference() or b.is_inference() or w.is_inference():
            return None  # inference tensors keep no version counter: a plan of theirs could not tell a write
        return (slot, x.size(0), folded, self.base_layer.bias, a, b, w, a._version, b._version, w._version)

    def _apply(self, fn, *args, **kwargs):
        self._folded = None  # .to() / .half() make new tensors
        self._plan = None
        return super()._apply(fn, *args, **kwargs)

    def forward(self, x: Tensor) -> Tensor:
        # The hot path is written for the interpreter: at inference this layer runs once per denoising step. Once the
        # chunk's decision is made (by the first routed layer the chunk reaches), a call whose slot it already
        # planned costs a few plain-attribute reads, three version reads and the base layer's own matmul.
        plan = self._plan
        if plan is not None and not torch.is_grad_enabled():
            # (flat, and compared without building a tuple: a call allocates nothing of its own for the GC to count)
            slot, batch, folded, bias, a, b, w, version_a, version_b, version_w = plan
            decision = self.router.standing_decision
            if (
                decision is not None
                and decision.single == slot
                and x.size(0) == batch
                and a._version == version_a
                and b._version == version_b
                and w._version == version_w
            ):
                return nn.functional.linear(x, folded, bias)  # the slot's folded weight, nothing it reads changed
        if not self._slots:  # an empty bank: the base layer alone, without routing
            base = self.base_layer
            return nn.functional.linear(x, base.weight, base.bias)
        return self._routed(x)

    def _routed(self, x: Tensor) -> Tensor:
        """A call no plan serves: route it, and at inference plan the later calls while the decision stands."""
        route = self.__dict__["route"]
        decision = None if route is None else route(x)
        if decision is None:  # no router, or the pre-skill pass (the new skill's adapter is still zero)
            return self.base_layer(x)
        if torch.compiler.is_compiling():
            return self._mixed(x, decision.experts)
        single = decision.single_expert()
        if single is None:
            return self._mixed(x, decision.experts)
        if not torch.is_grad_enabled():  # inference: the base layer's single matmul on the folded weight
            plan = self._serving(single, x)
            if plan is None:
                return nn.functional.linear(x, self._folded_weight(single).to(x.dtype), self.base_layer.bias)
            if decision is self.router.standing_decision and decision.experts.size(0) == plan[1]:
                self._plan = plan
            return nn.functional.linear(x, plan[2], plan[3])
        a, b = self.lora_A[single], self.lora_B[single]
        return self.base_layer(x) + self.scaling * nn.functional.linear(
            nn.functional.linear(x, a.to(x.dtype)), b.to(x.dtype)
        )

    def _mixed(self, x: Tensor, experts: Tensor) -> Tensor:
        """Each sample through its own skill's adapter (factored; only the slots chosen are gathered)."""
        output = self.base_layer(x)
        batch = x.shape[0]
        flat = x.reshape(batch, -1, self.in_features)
        down = torch.stack(list(self.lora_A))[experts].to(x.dtype)  # (B, r, d_in)
        up = torch.stack(list(self.lora_B))[experts].to(x.dtype)  # (B, d_out, r)
        delta = (flat @ down.transpose(1, 2)) @ up.transpose(1, 2)
        return output + self.scaling * delta.reshape(output.shape)

    def get_base_layer(self) -> nn.Linear:
        return self.base_layer
