"""The paper's LIBERO skill-incremental protocol (its appendix A), for users with LIBERO and a GPU.

LIBERO-100's short-horizon tasks regrouped by dominant motion into three skills — *OpenClose* (4 tasks),
*PickPlace* (4) and *Turn* (2) — learned in the three orderings of the paper's Table 7, each task evaluated
with 50 rollouts through LeRobot's own ``libero`` env. It cannot run on the CPU machines this repository is
tested on (no LIBERO assets, no GPU); the task groups, orderings and the commands it prints are tested.

    python -m orthoskill_bench.libero --dataset <LIBERO-90 LeRobot dataset id> --base <X-VLA base>

prints, for each ordering, the ``lerobot-train`` stage commands (episodes of the group's tasks only, through
``--dataset.episodes``) and the ``lerobot-eval`` commands per task. Selecting episodes needs the dataset's
metadata (``meta/episodes``), which :func:`episodes_for` reads from a local or cached copy.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence

#: Paper Table 6: task instructions of the three skills.
SKILL_GROUPS: dict[str, tuple[str, ...]] = {
    "OpenClose": (
        "close the bottom drawer of the cabinet",
        "open the bottom drawer of the cabinet",
        "close the top drawer of the cabinet",
        "open the microwave",
    ),
    "PickPlace": (
        "put the black bowl at the back on the plate",
        "pick up the alphabet soup and put it in the basket",
        "pick up the book and place it in the left compartment of the caddy",
        "pick up the white mug and place it to the right of the caddy",
    ),
    "Turn": ("turn on the stove", "turn off the stove"),
}

#: Paper Table 7: the three skill orderings.
ORDERINGS: tuple[tuple[str, str, str], ...] = (
    ("OpenClose", "PickPlace", "Turn"),
    ("OpenClose", "Turn", "PickPlace"),
    ("PickPlace", "OpenClose", "Turn"),
)

ROLLOUTS_PER_TASK = 50


def _normalize(instruction: str) -> str:
    return " ".join(instruction.lower().replace("_", " ").split())


def episodes_for(episode_tasks: Iterable[tuple[int, Sequence[str]]], group: str) -> list[int]:
    """Episode indices whose task is one of ``group``'s instructions (``episode_tasks``: (index, tasks) pairs,
    e.g. from ``LeRobotDatasetMetadata.episodes``). Instructions are compared case- and space-insensitively."""
    if group not in SKILL_GROUPS:
        raise ValueError(f"unknown skill group {group!r}; the groups are {list(SKILL_GROUPS)}")
    wanted = {_normalize(t) for t in SKILL_GROUPS[group]}
    return sorted(index for index, tasks in episode_tasks if any(_normalize(t) in wanted for t in tasks))


def stage_commands(
    ordering: Sequence[str],
    dataset: str,
    base: str,
    episodes: dict[str, list[int]],
    out: str = "out/libero",
    steps: int = 40_000,
) -> list[str]:
    """The ``lerobot-train`` commands of one ordering (paper Table 5 settings: batch 16, peak lr 5e-5, 1000
    warm-up steps, cosine, LoRA rank 64; ε_VLM 0.99 / ε_Head 0.9999 are the policy type's defaults)."""
    commands, previous = [], None
    for group in ordering:
        start = f"--policy.path={previous}" if previous else f"--policy.type=orthoskill --policy.base_path={base}"
        listed = ",".join(map(str, episodes[group]))
        commands.append(
            f"lerobot-train {start} --policy.skill={group} --dataset.repo_id={dataset} "
            f"--dataset.episodes=[{listed}] --policy.grad_episodes=[{listed}] --batch_size=16 --steps={steps} "
            f"--output_dir={out}/{'-'.join(ordering)}/{group}"
        )
        previous = f"{out}/{'-'.join(ordering)}/{group}/checkpoints/last/pretrained_model"
    return commands


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="print the LIBERO skill-incremental protocol's commands")
    parser.add_argument("--dataset", required=True, help="a LeRobot LIBERO dataset holding the LIBERO-90 tasks")
    parser.add_argument("--root", default=None, help="its local folder (default: the LeRobot cache)")
    parser.add_argument("--base", required=True, help="the X-VLA base (folder or hub id)")
    args = parser.parse_args(argv)
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(args.dataset, root=args.root)
    pairs = [(int(e["episode_index"]), list(e["tasks"])) for e in meta.episodes]
    episodes = {group: episodes_for(pairs, group) for group in SKILL_GROUPS}
    empty = [g for g, e in episodes.items() if not e]
    if empty:
        raise SystemExit(
            f"{args.dataset} has no episodes of {empty}: it must contain the LIBERO-90 tasks of the paper's Table 6"
        )
    for ordering in ORDERINGS:
        print(f"# ordering {' -> '.join(ordering)}")
        print("\n".join(stage_commands(ordering, args.dataset, args.base, episodes)))
    print(f"# after each stage, evaluate every learned group's tasks ({ROLLOUTS_PER_TASK} rollouts each) with e.g.")
    print(
        "# lerobot-eval --policy.path=<stage checkpoint> --env.type=libero --env.task=libero_90 "
        f"--eval.n_episodes={ROLLOUTS_PER_TASK} --env.task_ids=[<the group's task ids in libero_90>]"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
