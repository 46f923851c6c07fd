"""``lerobot-train`` with LeRobot 0.6.1's two resume gaps closed, to show what is left of the plugin's own: nothing.

A plain ``lerobot-train --resume=true`` of any policy (orthoskill or not) ends with other weights than the
uninterrupted run, for two reasons in LeRobot / accelerate, not in the plugin (docs/design.md, "Resume exactness"):

1. the RNG is one draw ahead: ``lerobot_train.py`` restores the checkpoint's RNG (``load_training_state``) before
   the DataLoader iterator exists; building it (``torch/utils/data/dataloader.py``, ``_BaseDataLoaderIter.__init__``)
   draws ``_base_seed`` from the global torch RNG, so every noise and time sample after the resume differs;
2. the data order restarts at epoch 0: ``sampler.load_state_dict`` restores the epoch, then accelerate's
   ``DataLoaderShard.__iter__`` calls ``self.set_epoch(self.iteration)`` with ``iteration == 0`` in a fresh process,
   which overwrites it (``EpisodeAwareSampler.set_epoch``): the resumed steps read other batches.

This runner applies the two fixes an upstream patch would (set the loader's ``iteration`` to the restored epoch;
restore the RNG again once the iterator exists) and then runs LeRobot's own main, with its own argument parsing::

    python tests/exact_resume_cli.py <kind> --resume=true --config_path=<ckpt>/train_config.json ...

``<kind>`` is a tiny base of ``orthoskill_bench.fixtures.bases`` (pi0 and pi0.5 through ``tiny_pi_cli``).
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path


@contextlib.contextmanager
def lerobot_resume_fixes():
    import lerobot.scripts.lerobot_train as train
    from lerobot.utils.constants import TRAINING_STATE_DIR
    from lerobot.utils.random_utils import load_rng_state

    original_load, original_cycle = train.load_training_state, train.cycle
    restored: dict[str, Path] = {}

    def load_training_state(checkpoint_dir, *args, **kwargs):
        restored["checkpoint"] = Path(checkpoint_dir)
        return original_load(checkpoint_dir, *args, **kwargs)

    def cycle(dataloader):
        if "checkpoint" not in restored:
            return original_cycle(dataloader)
        dataloader.iteration = dataloader.batch_sampler.sampler.state_dict()["epoch"]  # gap 2
        iterator = iter(dataloader)
        first = next(iterator)  # (accelerate builds the torch iterator, and draws its seed, at the first batch)
        load_rng_state(restored["checkpoint"] / TRAINING_STATE_DIR)  # gap 1

        def batches():
            yield first
            yield from iterator
            yield from original_cycle(dataloader)

        return batches()

    train.load_training_state, train.cycle = load_training_state, cycle
    try:
        yield
    finally:
        train.load_training_state, train.cycle = original_load, original_cycle


def main() -> None:
    kind, *args = sys.argv[1:]
    with lerobot_resume_fixes():
        if kind in ("pi0", "pi05"):
            from orthoskill_bench.fixtures import tiny_pi_cli

            tiny_pi_cli.main(["train", *args])
        else:
            import lerobot.scripts.lerobot_train as train

            sys.argv = ["lerobot-train", *args]
            train.main()


if __name__ == "__main__":
    main()
