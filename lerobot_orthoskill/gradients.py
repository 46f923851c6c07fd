"""Gradient accumulation over a skill's data (the G′ and G passes of Algorithm 1).

``G = mean over batches of ∂L/∂W`` for a chosen set of parameters only. Every other parameter has
``requires_grad`` switched off for the pass, so autograd computes no gradient it will not use, and
each target's gradient is folded into a float32 accumulator by a post-accumulate hook and freed at
once: no full-model gradient buffers are kept, whatever the model dtype.

Under ``torch.distributed`` (``accelerate launch``) the per-process sums and batch counts are
all-reduced before the mean, so every rank ends with the same G and the SVDs that follow agree.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from contextlib import contextmanager
from typing import Any

import torch
from torch import Tensor, nn
from torch.profiler import record_function
from tqdm.auto import tqdm

from . import distributed


@contextmanager
def only_these_require_grad(model: nn.Module, params: Iterable[nn.Parameter]) -> Any:
    """Temporarily make ``params`` the only parameters of ``model`` that require grad."""
    targets = {id(p) for p in params}
    saved = [(p, p.requires_grad) for p in model.parameters()]
    try:
        for p, _ in saved:
            p.requires_grad_(id(p) in targets)
        for p in params:
            p.requires_grad_(True)
        yield
    finally:
        for p, flag in saved:
            p.requires_grad_(flag)


def _num_batches(batches: Iterable, max_batches: int | None, fraction: float | None) -> int | None:
    if fraction is not None and not 0.0 < fraction <= 1.0:
        raise ValueError(f"data fraction must be in (0, 1], got {fraction}")
    if max_batches is not None and max_batches <= 0:
        raise ValueError(f"max_batches must be positive, got {max_batches}")
    length = len(batches) if hasattr(batches, "__len__") else None  # type: ignore[arg-type]
    limit = max_batches
    if fraction is not None:
        if length is None:
            raise ValueError("a data fraction needs a sized dataloader; pass max_batches instead")
        by_fraction = max(1, math.ceil(fraction * length))
        limit = by_fraction if limit is None else min(limit, by_fraction)
    if length is not None:
        limit = length if limit is None else min(limit, length)
    return limit


def gradient_batches(
    size: int, batch_size: int, seed: int, *, max_batches: int | None = None, fraction: float | None = None
) -> list[list[int]]:
    """Which frames each gradient batch reads: a permutation of ``range(size)`` seeded with ``seed``, cut into full
    batches of ``batch_size`` (the last partial one dropped), at most ``max_batches`` of them or
    ``ceil(fraction · available)``. The one selection behind every pass over a skill's data: the policy's G′ and
    G_k, and the benchmark's EWC Fisher."""
    if size <= 0:
        raise ValueError("a gradient pass needs at least one frame")
    batch_size = max(1, min(batch_size, size))
    available = size // batch_size
    count = available
    if fraction is not None:
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"data fraction must be in (0, 1], got {fraction}")
        count = min(count, max(1, math.ceil(fraction * available)))
    if max_batches is not None:
        if max_batches <= 0:
            raise ValueError(f"max_batches must be positive, got {max_batches}")
        count = min(count, max_batches)
    order = torch.randperm(size, generator=torch.Generator().manual_seed(seed)).tolist()
    return [order[i * batch_size : (i + 1) * batch_size] for i in range(count)]


def accumulate_gradients(
    model: nn.Module,
    params: Mapping[str, nn.Parameter],
    batches: Iterable,
    loss_fn: Callable[[Any], Tensor],
    *,
    max_batches: int | None = None,
    fraction: float | None = None,
    eval_mode: bool = True,
    desc: str = "accumulating gradients",
    progress: bool = True,
    reduce: bool = True,
    squared: bool = False,
) -> dict[str, Tensor]:
    """Mean gradient of ``loss_fn(batch)`` w.r.t. each of ``params`` over ``batches``; with ``squared``, the mean of
    each batch gradient's elementwise square instead (the diagonal empirical Fisher that EWC weighs by).

    Returns float32 tensors shaped like the parameters (torch layout). ``eval_mode`` runs the model
    in eval mode (no dropout) so the subspace estimate is not blurred by dropout noise; the model's
    mode and every parameter's ``requires_grad`` are restored afterwards. ``reduce=False`` keeps the
    result local to this process (for a pass that only one rank runs, e.g. while it saves).
    """
    if not params:
        return {}
    limit = _num_batches(batches, max_batches, fraction)
    sums = {name: torch.zeros(p.shape, dtype=torch.float32, device=p.device) for name, p in params.items()}
    by_param = {id(p): name for name, p in params.items()}

    def fold(param: Tensor) -> None:
        grad = param.grad.detach().to(torch.float32)
        sums[by_param[id(param)]].add_(grad.square() if squared else grad)
        param.grad = None

    was_training = model.training
    count = 0
    handles = []
    # A target may still hold a gradient from a training step; set it aside so it neither leaks into
    # the sums nor gets lost for the trainer.
    stashed = {name: p.grad for name, p in params.items()}
    for p in params.values():
        p.grad = None
    try:
        model.train(not eval_mode)
        with only_these_require_grad(model, params.values()), torch.enable_grad():
            handles = [p.register_post_accumulate_grad_hook(fold) for p in params.values()]
            iterator = iter(batches)
            for _ in tqdm(
                range(limit) if limit is not None else iter(int, 1), desc=desc, disable=not progress, leave=False
            ):
                # named ranges, so a torch.profiler trace of a stage shows where the passes spend their time
                with record_function("orthoskill.gradient_pass.load_batch"):
                    try:
                        batch = next(iterator)
                    except StopIteration:
                        break
                with record_function("orthoskill.gradient_pass.forward"):
                    loss = loss_fn(batch)
                if not torch.isfinite(loss.detach()).all():
                    raise ValueError(f"loss is not finite ({loss.item()}) on batch {count}; check the data")
                with record_function("orthoskill.gradient_pass.backward"):
                    loss.backward()
                count += 1
    finally:
        for handle in handles:
            handle.remove()
        for name, p in params.items():
            p.grad = stashed[name]
        model.train(was_training)

    counter = torch.tensor(float(count), dtype=torch.float64, device=next(iter(sums.values())).device)
    if reduce and distributed.world_size() > 1:
        for value in sums.values():
            torch.distributed.all_reduce(value)
        torch.distributed.all_reduce(counter)
    if counter.item() == 0:
        raise ValueError("the gradient pass saw no batch: the dataloader is empty")
    for value in sums.values():  # in place: a second copy of every target's gradient would double the pass's peak
        value.div_(counter.item())
    return sums
