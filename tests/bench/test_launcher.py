"""The bench's lerobot-train launcher: LeRobot's own main with the column-select read fix (and the PEFT one).

On LeRobot 0.6.1 a dataset item with a 10-step action chunk and two PNG cameras decodes 22 images where 2 are
used; under :func:`decode_only_queried_columns` it decodes 2 and is bit-identical, in-process and in a spawned
DataLoader worker (what lerobot-train's ``--num_workers`` uses).
"""

from __future__ import annotations

import ast
import copyreg
import hashlib
import inspect
import sys
import textwrap

import datasets
import pytest
import torch
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from orthoskill_bench import lerobot_train_compat as launcher
from orthoskill_bench import regularizers, train
from orthoskill_bench.fixtures.tiny_bases import write_skill_dataset
from orthoskill_bench.lerobot_train_compat import decode_only_queried_columns

CHUNK, FPS = 10, 10
CAMERAS = ("wrist", "third_person")
LEROBOT_METHOD = DatasetReader._query_hf_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two episodes of 12 frames, two PNG cameras, read with a 10-step action chunk (as the bench's stages)."""
    root = tmp_path_factory.mktemp("launcher") / "flip"
    write_skill_dataset(root, "flip", episodes=2, frames=12, fps=FPS, cameras=CAMERAS)
    return LeRobotDataset("orthoskill/flip", root=root, delta_timestamps={"action": [i / FPS for i in range(CHUNK)]})


class DecodeCounter:
    """Counts ``datasets.Image.decode_example`` calls (every PNG the dataset decodes)."""

    def __init__(self):
        self.calls = 0
        self.original = datasets.Image.decode_example

    def __enter__(self):
        def counted(image, *args, **kwargs):
            self.calls += 1
            return self.original(image, *args, **kwargs)

        datasets.Image.decode_example = counted
        return self

    def __exit__(self, *exc):
        datasets.Image.decode_example = self.original


def read(dataset, index):
    with DecodeCounter() as counter:
        item = dataset[index]
    return item, counter.calls


def assert_same_item(a: dict, b: dict):
    assert a.keys() == b.keys()
    for key, value in a.items():
        if isinstance(value, torch.Tensor):
            assert value.dtype == b[key].dtype and torch.equal(value, b[key]), key
        else:
            assert value == b[key], key


def test_items_are_bit_identical_and_decode_two_images_instead_of_22(dataset):
    # the first frame, one inside an episode, the last of an episode (padded chunk) and the second episode's first
    for index in (0, 5, 11, 12, 23):
        plain, plain_decodes = read(dataset, index)
        with decode_only_queried_columns():
            fixed, fixed_decodes = read(dataset, index)
        assert_same_item(plain, fixed)
        assert plain["action"].shape == (CHUNK, 15) and plain["action_is_pad"].shape == (CHUNK,)
        assert (plain_decodes, fixed_decodes) == (len(CAMERAS) * (1 + CHUNK), len(CAMERAS)), index
    assert bool(dataset[11]["action_is_pad"][1:].all())  # the padded chunk was among them


def test_each_column_is_selected_once_per_dataset(dataset, monkeypatch):
    """A column selection is a new ``Dataset`` (its metadata deep-copied): the fix makes it once and reuses it."""
    calls = []
    original = datasets.Dataset.select_columns

    def counted(self, *args, **kwargs):
        calls.append(args)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(datasets.Dataset, "select_columns", counted)
    launcher._COLUMNS.clear()
    with decode_only_queried_columns():
        first = dataset[3]
        made = len(calls)
        later = [dataset[i] for i in (3, 7, 11, 12)]
    assert made == 1 and len(calls) == made  # the action chunk's column, once
    assert_same_item(first, later[0])
    for index, item in zip((3, 7, 11, 12), later, strict=True):
        assert_same_item(item, dataset[index])  # and what LeRobot's own method reads


def test_spawned_dataloader_workers_read_with_the_fix(dataset):
    """lerobot-train's workers are spawned (LeRobot's default ``dataloader_multiprocessing_context``): the dataset
    reaches them pickled, and the fix with it."""
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=None,
        sampler=[5, 11],
        num_workers=1,
        multiprocessing_context="spawn",
        worker_init_fn=count_decodes_in_worker,
        collate_fn=with_decode_count,
    )
    with decode_only_queried_columns():
        results = list(loader)
    for index, (item, decodes) in zip((5, 11), results, strict=True):
        assert decodes == len(CAMERAS), index
        assert_same_item(dataset[index], item)
    assert DatasetReader not in copyreg.dispatch_table


def count_decodes_in_worker(_worker_id: int) -> None:
    global WORKER_COUNTER
    WORKER_COUNTER = DecodeCounter().__enter__()


def with_decode_count(item: dict) -> tuple[dict, int]:
    decodes, WORKER_COUNTER.calls = WORKER_COUNTER.calls, 0
    return item, decodes


def test_the_fix_is_restored_on_exit_even_after_an_error_and_nests():
    assert DatasetReader._query_hf_dataset is LEROBOT_METHOD
    with pytest.raises(KeyError), decode_only_queried_columns():
        assert DatasetReader._query_hf_dataset is launcher._query_hf_dataset
        with decode_only_queried_columns():  # a nested block leaves the fix to the outer one
            assert DatasetReader in copyreg.dispatch_table
        assert DatasetReader._query_hf_dataset is launcher._query_hf_dataset
        raise KeyError("inside")
    assert DatasetReader._query_hf_dataset is LEROBOT_METHOD and DatasetReader not in copyreg.dispatch_table


def test_the_fix_is_lerobots_method_with_one_line_changed():
    lerobot = textwrap.dedent(inspect.getsource(LEROBOT_METHOD))
    ours = inspect.getsource(launcher._query_hf_dataset)
    assert lerobot.count(launcher.ORIGINAL_LINE) == 1 and ours.count(launcher.FIXED_LINE) == 1
    assert hashlib.sha256(inspect.getsource(LEROBOT_METHOD).encode()).hexdigest() == launcher.QUERY_SOURCE_SHA256
    # the same syntax tree (ruff wraps one expression differently) once the fixed line is put back
    assert ast.dump(ast.parse(ours.replace(launcher.FIXED_LINE, launcher.ORIGINAL_LINE))) == ast.dump(
        ast.parse(lerobot)
    )
    assert ast.dump(ast.parse(ours)) != ast.dump(ast.parse(lerobot))


def test_another_lerobot_method_is_refused(monkeypatch):
    def _query_hf_dataset(self, query_indices):  # what an upgraded LeRobot could have
        return {}

    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", _query_hf_dataset)
    with pytest.raises(RuntimeError, match=r"not the LeRobot 0\.6\.1 method"), decode_only_queried_columns():
        pass
    assert DatasetReader._query_hf_dataset is _query_hf_dataset


def test_the_launcher_runs_lerobots_own_main_under_both_fixes(monkeypatch):
    from lerobot.policies.pretrained import PreTrainedPolicy
    from lerobot.scripts import lerobot_train

    seen = []

    def lerobot_main():
        fixed = DatasetReader._query_hf_dataset is launcher._query_hf_dataset
        seen.append((fixed, getattr(PreTrainedPolicy._preprocess_peft_cli_overrides, "_orthoskill_compat", False)))

    monkeypatch.setattr(lerobot_train, "main", lerobot_main)
    launcher.main()
    assert seen == [(True, True)] and DatasetReader._query_hf_dataset is LEROBOT_METHOD
    monkeypatch.delenv(regularizers.ENV_KIND, raising=False)
    regularizers.main()  # EWC / O-LoRA: the penalty, then the same launcher
    assert seen == [(True, True)] * 2


@pytest.mark.parametrize(
    ("args", "env", "entry"),
    [
        (["--policy.type=xvla"], None, "orthoskill_bench.lerobot_train_compat"),  # warm-up
        (["--policy.type=orthoskill"], None, "orthoskill_bench.lerobot_train_compat"),
        (["--policy.path=b", "--peft.method_type=LORA"], None, "orthoskill_bench.lerobot_train_compat"),
        (["--policy.path=b", "--peft.method_type=OSF"], None, "orthoskill_bench.lerobot_train_compat"),
        (
            ["--policy.path=b", "--peft.method_type=LORA"],
            {regularizers.ENV_KIND: "ewc"},
            "orthoskill_bench.regularizers",
        ),
    ],
)
def test_every_stage_the_bench_launches_goes_through_the_launcher(monkeypatch, tmp_path, args, env, entry):
    commands = []

    def run(command, **kwargs):
        commands.append(command)
        return type("Done", (), {"returncode": 0})()

    monkeypatch.setattr(train.subprocess, "run", run)
    record = train.train_stage(tmp_path / "stage", args, extra_env=env)
    assert record["entry"] == entry and commands == [[sys.executable, "-m", entry, *args]]


def test_the_levers_one_line_entry_selects_the_column_at_every_read(dataset, monkeypatch):
    """``perf.launcher_select_each_read`` (what ``training_step --levers`` compares the launcher with) reads as the
    upstream one-line fix does: a new selection per read, the same items."""
    from lerobot.scripts import lerobot_train

    from orthoskill_bench.perf import launcher_select_each_read

    reads = []

    def lerobot_main():
        launcher._COLUMNS.clear()
        with DecodeCounter() as counter:
            reads.extend([dataset[5], dataset[5]])
        assert counter.calls == 2 * len(CAMERAS) and not launcher._COLUMNS  # nothing kept between reads

    monkeypatch.setattr(lerobot_train, "main", lerobot_main)
    monkeypatch.setattr(launcher, "_column", launcher._column)  # restored after the test
    launcher_select_each_read.main()
    assert len(reads) == 2
    assert_same_item(reads[0], dataset[5])
