"""The run-to-run comparison of two benchmark results (studies.reproducibility)."""

from __future__ import annotations

import json
import math

import pytest

from orthoskill_bench.studies import reproducibility

NAN = math.nan


def results(orthoskill_matrix, single_rates, final, rollouts=20):
    skills = ["a", "b"]
    return {
        "config": {"preset": "quick", "eval_rollouts": rollouts, "eval_seed": 100000, "stage_steps": 800, "seed": 0},
        "summary": {
            "methods": {
                "orthoskill": {
                    "label": "OrthoSkill",
                    "orderings": [skills],
                    "success_matrices": [orthoskill_matrix],
                    "final_sr_ci": final,
                },
                "single": {
                    "label": "Single",
                    "per_skill_sr": dict(zip(skills, single_rates, strict=True)),
                    "final_sr_ci": final,
                },
            }
        },
    }


def test_cells_are_compared_count_for_count_and_against_each_others_interval(tmp_path, capsys):
    final = {"rate": 0.5, "ci95": [0.3, 0.7]}
    a = results([[0.85, NAN], [0.10, 0.95]], [0.85, 1.0], final)
    b = results([[0.85, NAN], [0.50, 0.90]], [0.80, 1.0], {"rate": 0.6, "ci95": [0.4, 0.8]})
    result = reproducibility.compare(a, b)
    ours = result["methods"]["orthoskill"]
    assert ours["n_cells"] == 3 and ours["equal"] == 1  # the upper triangle (NaN) is not a cell
    # 2/20 against 10/20: each outside the other's interval; 19/20 against 18/20: inside
    assert [c["each_inside_the_others_interval"] for c in ours["cells"]] == [True, False, True]
    assert ours["max_abs_diff_points"] == pytest.approx(40.0)
    assert ours["final_sr_intervals_overlap"]
    assert result["methods"]["single"]["equal"] == 1 and result["cells"] == 5 and result["inside"] == 4
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "b.json").write_text(json.dumps(b))
    reproducibility.main([str(tmp_path / "a.json"), str(tmp_path / "b.json"), "--out", str(tmp_path / "r.json")])
    assert "2 of 5 success cells equal, 4 with each run inside" in capsys.readouterr().out
    assert json.loads((tmp_path / "r.json").read_text())["equal"] == 2


def test_runs_of_other_settings_are_refused():
    final = {"rate": 0.5, "ci95": [0.3, 0.7]}
    a = results([[0.85, NAN], [0.10, 0.95]], [0.85, 1.0], final)
    b = results([[0.85, NAN], [0.10, 0.95]], [0.85, 1.0], final, rollouts=50)
    with pytest.raises(ValueError, match=r"differ in \['eval_rollouts'\]"):
        reproducibility.compare(a, b)
