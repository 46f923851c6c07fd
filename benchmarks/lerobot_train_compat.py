"""The benchmark's ``lerobot-train``: LeRobot's own main, unchanged but for two LeRobot 0.6.1 fixes.

Every stage the benchmark launches runs through :func:`main` (warm-up, LoRA, orthoskill, OSF); EWC and O-LoRA
stages through :mod:`.regularizers`, whose main adds the method's penalty and then calls this one::

    python -m orthoskill_bench.lerobot_train_compat --policy.path=… --peft.method_type=OSF …

* :func:`drop_foreign_peft_keys`: LeRobot 0.6.1 copies every field of its ``--peft`` config into the PEFT config it
  builds, and ``r`` always has a value (16), so ``--peft.method_type=OSF`` fails with ``TypeError:
  OSFConfig.__init__() got an unexpected keyword argument 'r'`` (``r`` is a LoRA-family field; ``draccus`` cannot
  set it to None). The fix drops the keys the chosen PEFT config class does not have (none for LoRA, and a run
  without ``--peft`` never builds one).
* :func:`decode_only_queried_columns`: ``DatasetReader._query_hf_dataset`` reads each delta-indexed key as
  ``hf_dataset[key][indices]``; under the dataset's custom transform ``datasets`` decodes every column of those
  rows before it picks the key, so an item with a 10-step action chunk and two PNG cameras costs 22 image
  decodes where 2 are used. The upstream one-line fix selects the column first. Items are bit-identical.
  ``select_columns`` itself builds a new ``Dataset`` (a deep copy of its metadata: 55 % of an item's read once the
  decodes are gone), so the launcher makes each column's selection once per dataset and reuses it
  (:func:`_column`): 4.0 → 2.0 → 0.8 ms per item on the bench's press data, items bit-identical.

The plugin itself patches nothing: only the benchmark's runs read this way.
"""

from __future__ import annotations

import contextlib
import copyreg
import dataclasses
import hashlib
import inspect
import weakref
from collections.abc import Iterator

import torch


def drop_foreign_peft_keys() -> None:
    from lerobot.policies.pretrained import PreTrainedPolicy
    from peft.mapping import PEFT_TYPE_TO_CONFIG_MAPPING

    original = PreTrainedPolicy._preprocess_peft_cli_overrides
    if getattr(original, "_orthoskill_compat", False):
        return

    def preprocess(self, cli_overrides, peft_method_type):
        overrides = original(self, cli_overrides, peft_method_type)
        known = {f.name for f in dataclasses.fields(PEFT_TYPE_TO_CONFIG_MAPPING[peft_method_type])}
        return {k: v for k, v in overrides.items() if k in known}

    preprocess._orthoskill_compat = True  # type: ignore[attr-defined]
    PreTrainedPolicy._preprocess_peft_cli_overrides = preprocess


#: sha256 of ``inspect.getsource(DatasetReader._query_hf_dataset)`` in LeRobot 0.6.1, the method copied below.
QUERY_SOURCE_SHA256 = "336ace4535aca2dd49f3ec1169383df7b9210bd4972f60291c85d5bc66309837"
ORIGINAL_LINE = "result[key] = torch.stack(self.hf_dataset[key][relative_indices])"
FIXED_LINE = "result[key] = torch.stack(_column(self.hf_dataset, key)[relative_indices][key])"

#: Each ``datasets.Dataset``'s one-column selections, made once (freed with the dataset).
_COLUMNS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _column(hf_dataset, key: str):
    """``hf_dataset.select_columns(key)``, made once per dataset and key: a selection is a new ``Dataset`` (its
    metadata deep-copied), which cost more than the read itself. The view keeps the dataset's format and transform
    as they were when it was made; LeRobot sets them once, when it loads the dataset."""
    columns = _COLUMNS.setdefault(hf_dataset, {})
    if key not in columns:
        columns[key] = hf_dataset.select_columns(key)
    return columns[key]


# LeRobot 0.6.1's method, copied exactly (line wrapping aside) but for FIXED_LINE; tests/bench/test_launcher.py
# compares the two syntax trees.
def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict:
    """Query dataset for indices across keys, skipping video keys."""
    result: dict = {}
    for key, q_idx in query_indices.items():
        if key in self._meta.video_keys:
            continue
        relative_indices = (
            q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[idx] for idx in q_idx]
        )
        try:
            result[key] = torch.stack(_column(self.hf_dataset, key)[relative_indices][key])
        except (KeyError, TypeError, IndexError):
            result[key] = torch.stack(self.hf_dataset[relative_indices][key])
    return result


def _install() -> tuple | None:
    """Swap the fixed method in (after checking LeRobot's is the one it was written for); returns what it
    replaced, or None when it was in already."""
    import lerobot
    from lerobot.datasets.dataset_reader import DatasetReader

    if DatasetReader._query_hf_dataset is _query_hf_dataset:
        return None
    try:
        source = inspect.getsource(DatasetReader._query_hf_dataset)
    except (OSError, TypeError) as err:
        raise RuntimeError("decode_only_queried_columns: cannot read DatasetReader._query_hf_dataset's source") from err
    if hashlib.sha256(source.encode()).hexdigest() != QUERY_SOURCE_SHA256:
        raise RuntimeError(
            f"decode_only_queried_columns: LeRobot {lerobot.__version__}'s DatasetReader._query_hf_dataset is not "
            "the LeRobot 0.6.1 method this fix replaces. If it already reads each key through a column selection "
            "(upstream huggingface/lerobot#4314), drop the fix; otherwise copy the new method into "
            "orthoskill_bench.lerobot_train_compat with the one line changed and update QUERY_SOURCE_SHA256."
        )
    previous = DatasetReader._query_hf_dataset, copyreg.dispatch_table.get(DatasetReader)
    DatasetReader._query_hf_dataset = _query_hf_dataset
    copyreg.pickle(DatasetReader, _reduce_reader)
    return previous


def _reduce_reader(reader):
    # pickle's default for a plain object (``copyreg.__newobj__`` and its state), through _unpickle_reader
    return _unpickle_reader, (type(reader),), reader.__getstate__()


def _unpickle_reader(cls):
    # LeRobot's DataLoader workers are spawned (``dataloader_multiprocessing_context="spawn"``): fresh interpreters
    # that get the dataset, and its reader, pickled. A reader pickled under the fix brings it to the process that
    # loads it, for that process's lifetime (a worker's), so the training loop's reads are fixed too.
    _install()
    return cls.__new__(cls)


@contextlib.contextmanager
def decode_only_queried_columns() -> Iterator[None]:
    """While the block runs, LeRobot datasets read a delta-indexed key by decoding that key's column only
    (``DatasetReader._query_hf_dataset`` with the one-line column-select fix), in this process and in the
    DataLoader workers it spawns. Restored on exit; raises RuntimeError if LeRobot's method is not 0.6.1's."""
    from lerobot.datasets.dataset_reader import DatasetReader

    previous = _install()
    try:
        yield
    finally:
        if previous is not None:  # None: the fix was in already (a nested block), and stays
            method, reducer = previous
            DatasetReader._query_hf_dataset = method
            if reducer is None:
                copyreg.dispatch_table.pop(DatasetReader, None)
            else:
                copyreg.dispatch_table[DatasetReader] = reducer


def main() -> None:
    """LeRobot's ``lerobot-train`` main (it parses ``sys.argv``) with both fixes."""
    drop_foreign_peft_keys()
    from lerobot.scripts.lerobot_train import main as lerobot_train_main

    with decode_only_queried_columns():
        lerobot_train_main()


if __name__ == "__main__":
    # Through the package's module, not this ``__main__`` copy: a spawned worker unpickles _unpickle_reader by its
    # module's name.
    from orthoskill_bench.lerobot_train_compat import main as package_main

    package_main()
