"""The benchmark's launcher with the one-line column-select fix alone: every read makes its column selection anew,
as the upstream fix does (the launcher reuses them). Only ``perf.training_step --levers`` runs it, to measure what
reusing them gives::

    python -m orthoskill_bench.perf.launcher_select_each_read <lerobot-train arguments>

Its stages read in this process only (``--num_workers=0``): a spawned DataLoader worker imports the launcher afresh
and reuses selections again.
"""

from __future__ import annotations

from orthoskill_bench import lerobot_train_compat


def main() -> None:
    lerobot_train_compat._column = lambda hf_dataset, key: hf_dataset.select_columns(key)
    lerobot_train_compat.main()


if __name__ == "__main__":
    from orthoskill_bench.perf.launcher_select_each_read import main as package_main

    package_main()
