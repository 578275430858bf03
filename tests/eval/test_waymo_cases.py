"""Hand-built Waymo cases whose AP / APH are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pillar_od.eval.waymo import average_precision, breakdown_names, evaluate_waymo

from .waymo_helpers import CYCLIST, PEDESTRIAN, SIGN, VEHICLE, box, ground_truth, predictions

VEH_L1 = "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_1"
VEH_L2 = "OBJECT_TYPE_TYPE_VEHICLE_LEVEL_2"
PED_L1 = "OBJECT_TYPE_TYPE_PEDESTRIAN_LEVEL_1"
PED_L2 = "OBJECT_TYPE_TYPE_PEDESTRIAN_LEVEL_2"


def ap(result, name, key="AP"):
    return result.metrics[name][key]


@pytest.mark.parametrize("box_type", ["3d", "bev"])
def test_perfect_predictions_score_one(box_type):
    kinds = [VEHICLE, PEDESTRIAN, SIGN, CYCLIST]
    gt_rows, pred_rows = [], []
    for frame in range(3):
        for i, kind in enumerate(kinds):
            # One box per range bucket and type, each its own detection.
            for distance in (10.0, 40.0, 60.0):
                b = box(distance, 5.0 * i, kind, heading=0.3 * i - 1.0)
                gt_rows.append((b, kind, 100, 0, f"f{frame}"))
                pred_rows.append((b, kind, 0.5 + 0.1 * i, False, f"f{frame}"))
    result = evaluate_waymo(ground_truth(gt_rows), predictions(pred_rows), box_type)
    assert list(result.metrics) == breakdown_names(("OBJECT_TYPE", "RANGE"))
    for name, values in result.metrics.items():
        assert values == {"AP": pytest.approx(1.0, abs=1e-6), "APH": pytest.approx(1.0, abs=1e-6)}, name


def test_no_predictions_score_zero():
    gt = ground_truth([(box(10.0), VEHICLE, 100), (box(5.0, 5.0, PEDESTRIAN), PEDESTRIAN, 100)])
    result = evaluate_waymo(gt, predictions([]))
    assert all(v == {"AP": 0.0, "APH": 0.0} for v in result.metrics.values())
    curve = result.curves[VEH_L1]
    assert (curve.tp == 0).all() and (curve.fp == 0).all() and (curve.fn == 1).all()


def test_no_ground_truth_scores_zero():
    result = evaluate_waymo(ground_truth([]), predictions([(box(10.0), VEHICLE, 0.9)]))
    assert ap(result, VEH_L1) == 0.0
    assert (result.curves[VEH_L1].fp[:91] == 1).all()


def test_single_true_positive_among_false_positives():
    # Scores 0.9 (FP), 0.5 (TP), 0.3 (FP). Cutoffs <= 0.3: P 1/3, R 1; (0.3, 0.5]: P 1/2,
    # R 1; above 0.5 recall is 0. Best precision at recall 1 is 1/2, the curve is flat: AP 1/2.
    gt = ground_truth([(box(10.0), VEHICLE, 100)])
    pred = predictions([(box(30.0), VEHICLE, 0.9), (box(10.0), VEHICLE, 0.5), (box(-20.0), VEHICLE, 0.3)])
    result = evaluate_waymo(gt, pred)
    assert ap(result, VEH_L1) == pytest.approx(0.5, abs=1e-6)
    curve = result.curves[VEH_L1]
    assert curve.tp[30].item() == 1 and curve.fp[30].item() == 2  # cutoff 0.30
    assert curve.fp[31].item() == 1  # cutoff 0.31
    assert curve.precision[60].item() == 1.0 and curve.recall[60].item() == 0.0


def test_gap_wider_than_recall_delta_is_interpolated():
    # Two ground truths; TP at 0.9, FP at 0.8, TP at 0.7: points (R 0.5, P 1) and (R 1, P 2/3).
    # The gap from 0.5 to 1 is filled every 0.05 at precision 2/3, so only the last 0.05
    # before recall 0.5 is a sloped trapezoid: AP = 0.5 + 0.45 * 2/3 + 0.05 * (1 + 2/3) / 2.
    gt = ground_truth([(box(10.0), VEHICLE, 100), (box(20.0), VEHICLE, 100)])
    pred = predictions([(box(10.0), VEHICLE, 0.9), (box(40.0), VEHICLE, 0.8), (box(20.0), VEHICLE, 0.7)])
    expected = 0.5 + 0.45 * 2 / 3 + 0.05 * (1 + 2 / 3) / 2
    assert ap(evaluate_waymo(gt, pred), VEH_L1) == pytest.approx(expected, abs=1e-5)


def test_average_precision_direct():
    assert average_precision(np.array([1.0]), np.array([1.0])) == pytest.approx(1.0)
    assert average_precision(np.array([1.0, 1.0]), np.array([0.0, 0.0])) == 0.0
    # A single point at recall 0.3: flat precision 0.8 from 0 to 0.3.
    assert average_precision(np.array([0.8]), np.array([0.3])) == pytest.approx(0.24, abs=1e-6)


def test_duplicates():
    gt = ground_truth([(box(10.0), VEHICLE, 100)])
    same_score = predictions([(box(10.0), VEHICLE, 0.6), (box(10.0), VEHICLE, 0.6)])
    assert ap(evaluate_waymo(gt, same_score), VEH_L1) == pytest.approx(0.5, abs=1e-6)
    # A lower-scored duplicate never lowers the best precision at recall 1.
    lower = predictions([(box(10.0), VEHICLE, 0.9), (box(10.0), VEHICLE, 0.4)])
    result = evaluate_waymo(gt, lower)
    assert ap(result, VEH_L1) == pytest.approx(1.0, abs=1e-6)
    assert result.curves[VEH_L1].fp[40].item() == 1 and result.curves[VEH_L1].fp[41].item() == 0


@pytest.mark.parametrize("box_type", ["3d", "bev"])
def test_flipped_heading_scores_ap_one_aph_zero(box_type):
    gt = ground_truth([(box(10.0, heading=0.4), VEHICLE, 100)])
    pred = predictions([(box(10.0, heading=0.4 + math.pi), VEHICLE, 0.8)])
    result = evaluate_waymo(gt, pred, box_type)
    assert ap(result, VEH_L1) == pytest.approx(1.0, abs=1e-6)
    assert ap(result, VEH_L1, "APH") == pytest.approx(0.0, abs=1e-6)


def test_quarter_turn_heading_scores_aph_half():
    # A square footprint turned by 90 degrees overlaps fully: AP 1, heading accuracy 1/2.
    square = (2.0, 2.0, 1.5)
    gt = ground_truth([(box(10.0, size=square, heading=3.0), VEHICLE, 100)])
    pred = predictions([(box(10.0, size=square, heading=3.0 + math.pi / 2), VEHICLE, 0.8)])
    result = evaluate_waymo(gt, pred)
    assert ap(result, VEH_L1) == pytest.approx(1.0, abs=1e-6)
    assert ap(result, VEH_L1, "APH") == pytest.approx(0.5, abs=1e-6)


@pytest.mark.parametrize("box_type", ["3d", "bev"])
def test_iou_exactly_at_threshold_counts(box_type):
    # Same centre, length 7 inside length 10: IoU 7/10 (area and volume) = the vehicle threshold.
    gt = ground_truth([(box(10.0, size=(10.0, 2.0, 2.0)), VEHICLE, 100)])
    at = predictions([(box(10.0, size=(7.0, 2.0, 2.0)), VEHICLE, 0.8)])
    below = predictions([(box(10.0, size=(6.99, 2.0, 2.0)), VEHICLE, 0.8)])
    assert ap(evaluate_waymo(gt, at, box_type), VEH_L1) == pytest.approx(1.0, abs=1e-6)
    assert ap(evaluate_waymo(gt, below, box_type), VEH_L1) == 0.0
    # Pedestrian threshold 0.5: a 1 x 1 box inside a 2 x 1 box.
    gt_ped = ground_truth([(box(10.0, kind=PEDESTRIAN, size=(2.0, 1.0, 1.8)), PEDESTRIAN, 100)])
    inside = predictions([(box(10.0, kind=PEDESTRIAN, size=(1.0, 1.0, 1.8)), PEDESTRIAN, 0.8)])
    assert ap(evaluate_waymo(gt_ped, inside, box_type), PED_L1) == pytest.approx(1.0, abs=1e-6)


def test_level_2_match_is_a_true_positive_at_level_1():
    # A 3-point box is LEVEL_2; its detection still counts as a TP (not an FP) at LEVEL_1.
    gt = ground_truth([(box(10.0), VEHICLE, 3)])
    pred = predictions([(box(10.0), VEHICLE, 0.8)])
    result = evaluate_waymo(gt, pred)
    assert result.curves[VEH_L1].tp[0].item() == 1 and result.curves[VEH_L1].fp[0].item() == 0
    assert ap(result, VEH_L1) == pytest.approx(1.0, abs=1e-6)
    assert ap(result, VEH_L2) == pytest.approx(1.0, abs=1e-6)


def test_missed_level_2_box_only_counts_at_level_2():
    gt = ground_truth([(box(10.0), VEHICLE, 100), (box(20.0), VEHICLE, 4)])
    pred = predictions([(box(10.0), VEHICLE, 0.8)])
    result = evaluate_waymo(gt, pred)
    assert ap(result, VEH_L1) == pytest.approx(1.0, abs=1e-6)
    assert ap(result, VEH_L2) == pytest.approx(0.5, abs=1e-6)  # recall 1/2 at precision 1


def test_difficulty_given_overrides_point_rule_and_empty_boxes_are_dropped():
    gt = ground_truth(
        [
            (box(10.0), VEHICLE, 100, 2),  # labelled LEVEL_2 despite its points
            (box(20.0), VEHICLE, 0),  # no points: not ground truth
        ]
    )
    pred = predictions([(box(20.0), VEHICLE, 0.8)])  # detects only the dropped box
    result = evaluate_waymo(gt, pred)
    assert result.curves[VEH_L1].fn[0].item() == 0  # the LEVEL_2 box is no FN at LEVEL_1
    assert result.curves[VEH_L2].fn[0].item() == 1
    assert result.curves[VEH_L1].fp[0].item() == 1  # the dropped box's detection is an FP


def test_ranges_split_by_each_box_own_distance():
    # Ground truth at 29.8 m, its detection at 30.1 m (pedestrian IoU 0.7 / 1.3 > 0.5).
    gt = ground_truth([(box(29.8, kind=PEDESTRIAN), PEDESTRIAN, 100)])
    pred = predictions([(box(30.1, kind=PEDESTRIAN), PEDESTRIAN, 0.8)])
    result = evaluate_waymo(gt, pred)
    assert ap(result, PED_L1) == pytest.approx(1.0, abs=1e-6)
    near = result.curves["RANGE_TYPE_PEDESTRIAN_[0, 30)_LEVEL_1"]
    mid = result.curves["RANGE_TYPE_PEDESTRIAN_[30, 50)_LEVEL_1"]
    assert (near.fn[0], near.tp[0], near.fp[0]) == (1, 0, 0)
    assert (mid.fn[0], mid.tp[0], mid.fp[0]) == (0, 0, 1)
    assert ap(result, "RANGE_TYPE_PEDESTRIAN_[0, 30)_LEVEL_1") == 0.0
    assert ap(result, "RANGE_TYPE_PEDESTRIAN_[30, 50)_LEVEL_1") == 0.0


def test_range_uses_the_3d_distance():
    # (28, 0, 11) is 30.08 m from the origin in 3D but 28 m in the ground plane.
    gt = ground_truth([(box(28.0, z=11.0), VEHICLE, 100)])
    pred = predictions([(box(28.0, z=11.0), VEHICLE, 0.8)])
    result = evaluate_waymo(gt, pred)
    assert ap(result, "RANGE_TYPE_VEHICLE_[30, 50)_LEVEL_1") == pytest.approx(1.0, abs=1e-6)
    assert ap(result, "RANGE_TYPE_VEHICLE_[0, 30)_LEVEL_1") == 0.0


def test_no_label_zone_prediction_is_not_a_false_positive():
    gt = ground_truth([(box(10.0), VEHICLE, 100)])
    rows = [(box(10.0), VEHICLE, 0.8), (box(40.0), VEHICLE, 0.95)]
    assert ap(evaluate_waymo(gt, predictions(rows)), VEH_L1) == pytest.approx(0.5, abs=1e-6)
    flagged = [rows[0], (*rows[1], True)]
    assert ap(evaluate_waymo(gt, predictions(flagged)), VEH_L1) == pytest.approx(1.0, abs=1e-6)


def test_types_never_match_across():
    gt = ground_truth([(box(10.0, kind=CYCLIST), CYCLIST, 100)])
    pred = predictions([(box(10.0, kind=CYCLIST), PEDESTRIAN, 0.8)])
    result = evaluate_waymo(gt, pred)
    assert ap(result, "OBJECT_TYPE_TYPE_CYCLIST_LEVEL_1") == 0.0
    assert result.curves[PED_L1].fp[0].item() == 1


def test_hungarian_maximises_total_iou_over_a_crowd():
    # p1 overlaps g1 (IoU 0.905) and g2 (0.6); p2 overlaps g1 (0.667) only. Taking the best
    # pair p1-g1 leaves p2 unmatched; the optimum matches p1-g2 and p2-g1.
    p = PEDESTRIAN
    gt = ground_truth([(box(10.05, kind=p), p, 100), (box(9.75, kind=p), p, 100)])
    pred = predictions([(box(10.0, kind=p), p, 0.9), (box(10.25, kind=p), p, 0.3)])
    result = evaluate_waymo(gt, pred)
    curve = result.curves[PED_L1]
    assert (curve.tp[0], curve.fp[0], curve.fn[0]) == (2, 0, 0)
    # Above 0.3 only p1 is left and takes g1, its best match.
    assert (curve.tp[31], curve.fp[31], curve.fn[31]) == (1, 0, 1)
    assert ap(result, PED_L1) == pytest.approx(1.0, abs=1e-6)


def test_frames_never_match_across():
    gt = ground_truth([(box(10.0), VEHICLE, 100, 0, "a")])
    pred = predictions([(box(10.0), VEHICLE, 0.8, False, "b")])
    assert ap(evaluate_waymo(gt, pred), VEH_L1) == 0.0


def test_one_shard_breakdown():
    gt = ground_truth([(box(10.0), VEHICLE, 100), (box(5.0, 5.0, PEDESTRIAN), PEDESTRIAN, 100)])
    pred = predictions([(box(10.0), VEHICLE, 0.8)])
    result = evaluate_waymo(gt, pred, breakdowns=("ONE_SHARD",), levels=(2,))
    assert list(result.metrics) == ["ONE_SHARD_LEVEL_2"]
    assert result.metrics["ONE_SHARD_LEVEL_2"]["AP"] == pytest.approx(0.5, abs=1e-6)


def test_custom_iou_threshold():
    gt = ground_truth([(box(10.0, size=(10.0, 2.0, 2.0)), VEHICLE, 100)])
    pred = predictions([(box(10.0, size=(6.0, 2.0, 2.0)), VEHICLE, 0.8)])  # IoU 0.6
    assert ap(evaluate_waymo(gt, pred), VEH_L1) == 0.0
    assert ap(evaluate_waymo(gt, pred, iou_thresholds={VEHICLE: 0.6}), VEH_L1) == pytest.approx(1.0, abs=1e-6)
