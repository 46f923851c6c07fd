"""Paper metrics on hand-made R matrices, including the paper's Table 2 (real world, 20 trials each)."""

import math

import numpy as np
import pytest

from lerobot_orthoskill.metrics import (
    area_under_curve,
    continual_metrics,
    final_success_rate,
    forward_transfer,
    negative_backward_transfer,
)

NAN = math.nan
# Table 2, successes out of 20: rows = after Flip, Pick, Push, Press.
KEEPLORA = np.array([[16, NAN, NAN, NAN], [14, 18, NAN, NAN], [11, 13, 15, NAN], [11, 12, 15, 19]]) / 20
ORTHOSKILL = np.array([[19, NAN, NAN, NAN], [18, 20, NAN, NAN], [15, 17, 19, NAN], [16, 16, 17, 20]]) / 20


def test_table2_final_success_rates():
    assert final_success_rate(ORTHOSKILL) == pytest.approx(0.8625)
    assert final_success_rate(KEEPLORA) == pytest.approx(0.7125)


def test_definitions_on_a_small_matrix():
    r = [[0.9, NAN, NAN], [0.6, 0.8, NAN], [0.3, 0.7, 1.0]]
    assert forward_transfer(r) == pytest.approx((0.9 + 0.8 + 1.0) / 3)
    # NBT_1 = mean(0.9-0.6, 0.9-0.3) = 0.45; NBT_2 = 0.8-0.7 = 0.1
    assert negative_backward_transfer(r) == pytest.approx((0.45 + 0.1) / 2)
    # AUC_1 = mean(0.9, 0.6, 0.3) = 0.6; AUC_2 = 0.75; AUC_3 = 1.0
    assert area_under_curve(r) == pytest.approx((0.6 + 0.75 + 1.0) / 3)
    assert final_success_rate(r) == pytest.approx(2.0 / 3)


def test_no_forgetting_means_zero_nbt_and_auc_equals_fwt():
    r = np.tril(np.ones((4, 4))) * np.array([0.5, 0.6, 0.7, 0.8])
    r[np.triu_indices(4, 1)] = NAN
    m = continual_metrics(r)
    assert m["nbt"] == pytest.approx(0.0)
    assert m["auc"] == pytest.approx(m["fwt"])


def test_orthoskill_beats_keeplora_on_table2_retention():
    assert negative_backward_transfer(ORTHOSKILL) < negative_backward_transfer(KEEPLORA)
    assert continual_metrics([[0.7]]) == {"fwt": 0.7, "nbt": 0.0, "auc": 0.7, "final_sr": 0.7}


def test_bad_matrices_are_refused():
    with pytest.raises(ValueError, match="square"):
        forward_transfer([[1.0, 0.5]])
    with pytest.raises(ValueError, match="non-finite"):
        forward_transfer([[NAN, NAN], [0.5, 0.5]])


def test_mean_and_std_over_orderings():
    from lerobot_orthoskill.metrics import over_orderings

    a = [[1.0, np.nan], [0.5, 1.0]]  # NBT 0.5, Final 0.75
    b = [[1.0, np.nan], [1.0, 0.5]]  # NBT 0.0, Final 0.75
    summary = over_orderings([a, b])
    assert summary["nbt"] == {"mean": 0.25, "std": 0.25, "n": 2}
    assert over_orderings([a])["nbt"] == {"mean": 0.5, "std": 0.0, "n": 1}  # one ordering: no spread measured
    assert summary["final_sr"]["mean"] == 0.75 and summary["final_sr"]["std"] == 0.0
    with pytest.raises(ValueError):
        over_orderings([])


def test_routing_confusion_rows_are_shares():
    from lerobot_orthoskill.metrics import routing_confusion

    matrix = routing_confusion([[9, 1], [0, 0]])
    assert matrix.tolist() == [[0.9, 0.1], [0.0, 0.0]]
    with pytest.raises(ValueError):
        routing_confusion([1, 2])
