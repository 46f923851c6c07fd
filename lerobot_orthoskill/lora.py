"""Gradient-informed orthogonal LoRA (paper Sec. 4.2): the layer math.

``ΔW = A B`` in the paper's layout (``A ∈ R^{d_in × r}``, ``B ∈ R^{r × d_out}``). ``A`` is set to the top-r
left singular vectors of ``(I − MMᵀ) G′`` and frozen; only ``B`` trains, so every update lies in the
orthogonal complement of the old skills' input subspace and ``x ΔW = 0`` for ``x ∈ span(M)``.

The layer itself is peft's ``lora.Linear`` (its forward, dtype handling and merge are reused); this
module only computes ``A``, writes it into peft's ``lora_A`` (stored as ``A.T``, torch layout) and
freezes it. Module replacement lives in :mod:`lerobot_orthoskill.surgery`.
"""

from __future__ import annotations

import warnings

import torch

# LeRobot 0.6 pins transformers < 5.6, which peft 0.22 flags on import; the pairing is the supported one.
warnings.filterwarnings("ignore", message="Support for Transformers < 5.6", category=FutureWarning)
from peft import LoraConfig  # noqa: E402
from peft.tuners.lora import Linear as PeftLoraLinear  # noqa: E402
from torch import Tensor, nn  # noqa: E402

from .options import LoraInitSvd, choice  # noqa: E402 (as above: after the filter)
from .subspace import (  # noqa: E402 (as above: after the filter)
    ORTHONORMAL_TOL,
    RANDOMIZED_MIN_SIDE,
    exact_svd,
    orthonormality_error,
    orthonormalize_against,
    project_off,
    randomized_applies,
    randomized_svd,
)

ADAPTER_NAME = "orthoskill"


def top_left_singular_vectors(
    matrix: Tensor, k: int, method: str = "auto", seed: int = 0, basis: Tensor | None = None
) -> Tensor:
    """The top-``k`` left singular vectors of ``matrix`` (float32), or of ``(I − basis basisᵀ) matrix`` with a
    ``basis``, by exact or randomized SVD.

    ``"auto"`` takes :func:`~lerobot_orthoskill.subspace.randomized_svd` (a seeded sketch of ``2k + 8`` columns, so
    every run gets the same ``A``; the projection applied to its thin sketches) where it pays
    (:func:`~lerobot_orthoskill.subspace.randomized_applies`), else the exact SVD of the projected matrix. Only
    ``A`` uses this: it needs the top directions, not the spectrum.
    """
    method = choice(LoraInitSvd, method, "SVD method")
    sketch = min(2 * k + 8, *matrix.shape)
    if method == "randomized" or (method == "auto" and randomized_applies(tuple(matrix.shape), sketch)):
        return randomized_svd(matrix, sketch, seed=seed, basis=basis)[0][:, :k]
    return exact_svd(matrix if basis is None else project_off(matrix, basis), columns=k)[0]


def orthogonal_lora_init(gradient: Tensor, basis: Tensor, rank: int, svd: str = "auto") -> Tensor:
    """``A`` (d_in × rank, float32): top-``rank`` left singular vectors of ``(I − MMᵀ) G′`` (Eq. 3).

    Columns are orthonormal and orthogonal to ``basis``. If the projected gradient spans fewer than
    ``rank`` directions, the rest come from the free complement of ``basis``; if the complement itself
    has fewer than ``rank`` dimensions left, the missing columns are zero (those LoRA directions stay
    inert), so a saturated layer can never write into old skills' directions. ``svd`` picks the
    decomposition (see :func:`top_left_singular_vectors`).
    """
    if rank <= 0:
        raise ValueError(f"LoRA rank must be positive, got {rank}")
    d_in = gradient.shape[0]
    u = top_left_singular_vectors(gradient, min(rank, *gradient.shape), svd, basis=basis)[:, :rank]
    if d_in >= RANDOMIZED_MIN_SIDE and basis.shape[1] == 0 and orthonormality_error(u) < ORTHONORMAL_TOL:
        columns = u  # a first skill's SVD gave orthonormal columns already: no QR to redo them
    else:
        columns = orthonormalize_against(u, basis)
    missing = min(rank, d_in - basis.shape[1]) - columns.shape[1]
    if missing > 0:
        # The gradient spans fewer than `rank` new directions (d_out < rank, or too little data):
        # complete A with other directions of the free complement so B keeps its full rank.
        taken = torch.cat([basis.to(columns), columns], dim=1)
        if d_in < RANDOMIZED_MIN_SIDE:
            free = project_off(torch.eye(d_in, dtype=columns.dtype, device=columns.device), taken)
            free_u, free_s = exact_svd(free, columns=missing)
            columns = torch.cat([columns, free_u[:, :missing][:, free_s[:missing] > 0.5]], dim=1)
        else:  # any directions of the free complement serve: seeded random ones, not a d_in × d_in SVD
            generator = torch.Generator(device=columns.device).manual_seed(0)
            draws = torch.randn(d_in, missing, generator=generator, device=columns.device, dtype=columns.dtype)
            columns = torch.cat([columns, orthonormalize_against(draws, taken)], dim=1)
    if columns.shape[1] < rank:
        pad = torch.zeros(d_in, rank - columns.shape[1], dtype=columns.dtype, device=columns.device)
        columns = torch.cat([columns, pad], dim=1)
    return columns


class OrthogonalLoraLinear(PeftLoraLinear):
    """peft ``lora.Linear`` whose ``A`` is a fixed orthonormal frame and whose ``B`` starts at zero."""

    def __init__(self, base_layer: nn.Linear, down_projection: Tensor, lora_alpha: float | None = None) -> None:
        if not isinstance(base_layer, nn.Linear):
            raise TypeError(f"orthogonal LoRA adapts nn.Linear layers, got {type(base_layer).__name__}")
        d_in, rank = down_projection.shape
        if d_in != base_layer.in_features:
            raise ValueError(f"A has {d_in} rows but the layer takes {base_layer.in_features} inputs")
        alpha = float(rank if lora_alpha is None else lora_alpha)
        config = LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=0.0, init_lora_weights=True)
        super().__init__(base_layer, ADAPTER_NAME, config=config, r=rank, lora_alpha=alpha)
        lora_a = self.lora_A[ADAPTER_NAME]
        with torch.no_grad():
            lora_a.weight.copy_(down_projection.T.to(lora_a.weight))
        lora_a.weight.requires_grad_(False)
        self.lora_B[ADAPTER_NAME].weight.requires_grad_(True)
        base_layer.weight.requires_grad_(False)
        if base_layer.bias is not None:
            base_layer.bias.requires_grad_(False)

    @property
    def down_projection(self) -> Tensor:
        """``A`` in the paper's layout (d_in × r)."""
        return self.lora_A[ADAPTER_NAME].weight.T

    @property
    def up_projection(self) -> nn.Parameter:
        """``B`` (torch layout, d_out × r): the only trainable tensor."""
        return self.lora_B[ADAPTER_NAME].weight

    def delta_weight(self) -> Tensor:
        """``ΔW`` in torch layout (d_out × d_in), scaling included."""
        return self.get_delta_weight(ADAPTER_NAME)

    def merge_into_base(self) -> nn.Linear:
        """Fold ``ΔW`` into the base weight and return the plain base layer."""
        self.merge(adapter_names=[ADAPTER_NAME])
        return self.get_base_layer()
