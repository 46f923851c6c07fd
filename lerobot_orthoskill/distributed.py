"""The few ``torch.distributed`` helpers the lifecycle needs (``accelerate launch`` sets up the group).

The rule: gradient passes are all-reduced (every rank contributes its shard of the data), SVDs run on
rank 0 only, and their results are broadcast, so every rank holds bit-identical adapters and bases.
Everything degrades to a no-op in a single process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch


def is_distributed() -> bool:
    return torch.distributed.is_available() and torch.distributed.is_initialized()


def world_size() -> int:
    return torch.distributed.get_world_size() if is_distributed() else 1


def rank() -> int:
    return torch.distributed.get_rank() if is_distributed() else 0


def is_main_process() -> bool:
    return rank() == 0


def shard[T](items: Sequence[T]) -> list[T]:
    """This rank's share of ``items`` (round-robin), all of them in a single process."""
    return list(items[rank() :: world_size()])


def run_on_main_and_broadcast[T](compute: Callable[[], T]) -> T:
    """``compute()`` on rank 0 only; every rank returns rank 0's result.

    The result travels as a pickled object over the process group (rank-to-rank, never from disk).
    Tensors are moved to CPU for the trip and come back on CPU.
    """
    if world_size() == 1:
        return compute()
    payload: list = [None]
    if is_main_process():
        payload[0] = _to_cpu(compute())
    device = torch.device("cuda", torch.cuda.current_device()) if torch.distributed.get_backend() == "nccl" else None
    torch.distributed.broadcast_object_list(payload, src=0, device=device)
    return payload[0]


def _to_cpu(value):
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: _to_cpu(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_to_cpu(v) for v in value)
    return value
