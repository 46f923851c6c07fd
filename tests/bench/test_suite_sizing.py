"""The CPU suite's sizing study: its four rows and checks, read from a pipeline result (no run)."""

from __future__ import annotations

from orthoskill_bench.studies.suite_sizing import rows_of, table

SKILLS = ["a", "b", "c", "d"]


def sim(wins: int, n: int = 20) -> dict:
    return {"successes": [True] * wins + [False] * (n - wins)}


def result(single: list[int], joint: list[int], base: list[int], seqlora: list[list[int]]) -> dict:
    def row(wins):
        return {"eval": {"sim": {s: sim(w) for s, w in zip(SKILLS, wins, strict=True)}}, "train_seconds": 1.0}

    stages = [
        {"eval": {"sim": {s: sim(w) for s, w in zip(SKILLS[: k + 1], wins, strict=False)}}, "train_seconds": 1.0}
        for k, wins in enumerate(seqlora)
    ]
    return {
        "single": {"single": row(single), "joint": row(joint), "base": row(base)},
        "continual": {"seqlora": [{"stages": stages}]},
    }


def test_the_rows_and_checks_follow_the_targets():
    seqlora = [[20], [4, 19], [18, 2, 20], [3, 18, 1, 20]]  # a forgets 17, b 1, c 19 points (of 20)
    rows = rows_of(result([20, 16, 18, 19], [17, 16, 20, 18], [4, 0, 1, 0], seqlora), SKILLS)
    assert rows["checks"] == {"single": True, "joint": True, "base": True, "seqlora_forgets": True}
    assert rows["seqlora_forgetting"] == {"a": 0.85, "b": 0.95 - 0.9, "c": 0.95}
    assert (
        rows["single"]["b"]["successes"] == 16 and rows["single"]["b"]["ci95"][0] < 0.8 < rows["single"]["b"]["ci95"][1]
    )
    # 15 of 20 is below 0.80; a base at 5 of 20 is above 0.20; one skill forgotten is not two
    failing = rows_of(result([15, 20, 20, 20], [20] * 4, [5, 0, 0, 0], [[20], [0, 20], [20, 20, 20], [20] * 4]), SKILLS)
    assert failing["checks"] == {"single": False, "joint": True, "base": False, "seqlora_forgets": False}
    text = table({"skills": SKILLS, "budgets": {"400": rows, "800": failing}})
    assert "| 400 | single | 20/20 | 16/20 | 18/20 | 19/20 | pass |" in text and text.count("FAIL") == 3


def test_a_finished_runs_results_give_the_same_rows():
    from orthoskill_bench.studies.suite_sizing import budget_from_results

    raw = result([20, 16, 18, 19], [17, 16, 20, 18], [4, 0, 1, 0], [[20], [4, 19], [18, 2, 20], [3, 18, 1, 20]])
    report = {"config": {"orderings": [SKILLS], "stage_steps": 800, "workdir": "w"}, "raw": {**raw, "seconds": 9.0}}
    run = budget_from_results(report, "results.json")
    assert run["stage_steps"] == 800 and run["ordering"] == SKILLS and "workdir" not in run["settings"]
    assert run["seqlora_forgetting"] == rows_of(raw, SKILLS)["seqlora_forgetting"] and run["seconds"] == 9.0
