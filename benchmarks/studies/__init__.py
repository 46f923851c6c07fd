"""Experiments behind the findings in docs/: ``python -m orthoskill_bench.studies.<script>``."""

from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any


def quick_stage_setup(workdir: Path, threads: int) -> tuple[Any, Any, Path]:
    """``(config, data, warm base)`` of the ``quick`` preset in ``workdir`` (made there once, then reused), with this
    process at ``threads`` torch threads: what the studies that rerun the default's stages start from."""
    import torch

    from orthoskill_bench.config import BenchConfig
    from orthoskill_bench.data import prepare_data
    from orthoskill_bench.run import prepare_base

    torch.set_num_threads(threads)
    cfg = BenchConfig(preset="quick", workdir=workdir.resolve(), rerun=False)
    data = prepare_data(cfg)
    return cfg, data, prepare_base(cfg, data)


def machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} CPU cores"
