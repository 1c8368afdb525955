"""Perception metrics (mIoU, rotated BEV IoU, AP) on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchrl_stitch.metrics.perception import (
    average_precision,
    box_iou_bev,
    confusion_matrix,
    mean_average_precision,
    miou,
    miou_from_confusion,
)


def box(x=0.0, y=0.0, length=4.0, width=2.0, heading=0.0):
    return [x, y, length, width, heading]


def frame(*boxes_scores):
    """A prediction frame from ``(box, score)`` pairs."""
    if not boxes_scores:
        return np.zeros((0, 5)), np.zeros(0)
    boxes, scores = zip(*boxes_scores, strict=True)
    return np.array(boxes), np.array(scores)


FAR = box(50.0, 50.0)


# --- segmentation -------------------------------------------------------------------------


def test_confusion_matrix_rows_are_target():
    target = torch.tensor([0, 0, 1, 1, 2, 2])
    pred = torch.tensor([0, 1, 1, 1, 2, 0])
    cm = confusion_matrix(pred, target, 3)
    assert cm.dtype == torch.int64
    assert cm.tolist() == [[1, 1, 0], [0, 2, 0], [1, 0, 1]]


def test_miou_perfect():
    target = torch.randint(0, 4, (2, 5, 6), generator=torch.Generator().manual_seed(0))
    target[0, 0, :4] = torch.arange(4)  # every class present
    out = miou(target.clone(), target, 4)
    assert out["per_class"] == [1.0, 1.0, 1.0, 1.0]
    assert out["mean"] == 1.0


def test_miou_hand_computed_3x3():
    # IoU_0 = 1 / (1 + 1 + 1), IoU_1 = 2 / (2 + 1 + 0), IoU_2 = 1 / (1 + 0 + 1)
    target = torch.tensor([[0, 0, 1], [1, 2, 2]])
    pred = torch.tensor([[0, 1, 1], [1, 2, 0]])
    out = miou(pred, target, 3)
    assert out["per_class"] == pytest.approx([1 / 3, 2 / 3, 1 / 2])
    assert out["mean"] == pytest.approx(0.5)


def test_ignore_index_skips_pixels():
    # the ignored pixel (target 255) is neither range-checked nor counted, whatever its pred
    target = torch.tensor([0, 255, 1])
    pred = torch.tensor([0, 1, 0])
    assert confusion_matrix(pred, target, 2, ignore_index=255).tolist() == [[1, 0], [1, 0]]
    assert miou(pred, target, 2, ignore_index=255)["per_class"] == pytest.approx([0.5, 0.0])
    # an in-range ignore_index drops that class's row only
    assert confusion_matrix(pred, target.clamp(max=1), 2, ignore_index=0).tolist() == [
        [0, 0],
        [1, 1],
    ]


def test_absent_class_is_none_and_out_of_the_mean():
    target = torch.tensor([0, 0, 1, 1])
    pred = torch.tensor([0, 0, 1, 0])
    out = miou(pred, target, 3)
    assert out["per_class"][2] is None
    assert out["per_class"][:2] == pytest.approx([2 / 3, 1 / 2])
    assert out["mean"] == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert miou_from_confusion(torch.zeros(2, 2, dtype=torch.int64)) == {
        "per_class": [None, None],
        "mean": None,
    }


def test_confusion_accumulates_over_batches():
    target = torch.tensor([[0, 0, 1], [1, 2, 2]])
    pred = torch.tensor([[0, 1, 1], [1, 2, 0]])
    cm = confusion_matrix(pred[0], target[0], 3) + confusion_matrix(pred[1], target[1], 3)
    assert miou_from_confusion(cm) == miou(pred, target, 3)
    assert miou_from_confusion(cm.numpy())["mean"] == pytest.approx(0.5)


@pytest.mark.parametrize(
    "pred, target, num_classes, ignore_index, match",
    [
        (torch.zeros(2, 3), torch.zeros(3, 2), 2, None, r"same shape.*\(2, 3\).*\(3, 2\)"),
        (torch.zeros(3), torch.zeros(3, dtype=torch.long), 2, None, "pred must be an integer"),
        (torch.zeros(3, dtype=torch.long), torch.zeros(3, dtype=torch.long), 0, None, ">= 1"),
        (
            torch.tensor([0, 1]),
            torch.tensor([0, 3]),
            2,
            None,
            r"target values .*\[0, 1\].*\[0, 3\]",
        ),
        (torch.tensor([0, 1]), torch.tensor([0, 3]), 2, 255, "or equal ignore_index=255"),
        (torch.tensor([-1, 1]), torch.tensor([0, 1]), 2, None, r"pred values .*\[-1, 1\]"),
    ],
)
def test_segmentation_bad_input(pred, target, num_classes, ignore_index, match):
    with pytest.raises(ValueError, match=match):
        confusion_matrix(pred, target, num_classes, ignore_index)


def test_miou_from_confusion_bad_input():
    with pytest.raises(ValueError, match=r"square.*\(2, 3\)"):
        miou_from_confusion(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="non-negative"):
        miou_from_confusion(torch.tensor([[1, -1], [0, 1]]))


# --- rotated BEV IoU ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "a, b, expected",
    [
        (box(1.0, 2.0, heading=0.7), box(1.0, 2.0, heading=0.7), 1.0),
        (box(1.0, 2.0, heading=0.7), box(1.0, 2.0, heading=0.7 + math.pi), 1.0),
        (box(), box(10.0, 0.0), 0.0),
        (box(0.0, 0.0, 2.0, 2.0), box(1.0, 0.0, 2.0, 2.0), 1 / 3),  # 2 / (4 + 4 - 2)
        (box(), box(heading=math.pi / 2), 1 / 3),  # 2x2 overlap of a 4x2 and its 90 deg turn
        # unit square vs its 45 deg turn: regular octagon of area 2 (sqrt 2 - 1)
        (
            box(0, 0, 1, 1),
            box(0, 0, 1, 1, math.pi / 4),
            2 * (math.sqrt(2) - 1) / (2 - 2 * (math.sqrt(2) - 1)),
        ),
        (box(0, 0, 4, 4, 0.3), box(0.2, -0.1, 1, 1, 1.0), 1 / 16),  # rotated, fully inside
    ],
)
def test_box_iou_bev(a, b, expected):
    assert box_iou_bev([a], [b])[0, 0] == pytest.approx(expected, abs=1e-12)
    assert box_iou_bev([b], [a])[0, 0] == pytest.approx(expected, abs=1e-12)


def test_box_iou_bev_matrix_shape_and_inputs():
    a = torch.tensor([box(), box(0.0, 0.0, 2.0, 2.0)])
    b = np.array([box(), FAR, box(heading=math.pi / 2)])
    iou = box_iou_bev(a, b)
    assert iou.shape == (2, 3)
    assert iou[:, 1].tolist() == [0.0, 0.0]
    assert iou[1, 0] == pytest.approx(0.5) and iou[1, 2] == pytest.approx(0.5)
    assert box_iou_bev(np.zeros((0, 5)), b).shape == (0, 3)


def test_box_iou_bev_bad_input():
    with pytest.raises(ValueError, match=r"a must have shape \(N, 5\).*\(1, 4\)"):
        box_iou_bev([[0.0, 0.0, 1.0, 1.0]], [box()])
    with pytest.raises(ValueError, match="b length and width must be positive"):
        box_iou_bev([box()], [box(width=0.0)])


# --- average precision --------------------------------------------------------------------


def test_ap_perfect():
    gts = [np.array([box(), box(10.0, 0.0)]), np.array([box(0.0, 5.0, heading=1.0)])]
    preds = [frame((box(), 0.9), (box(10.0, 0.0), 0.3)), frame((box(0.0, 5.0, heading=1.0), 0.5))]
    assert average_precision(preds, gts) == 1.0
    assert average_precision(preds, gts, "distance", 0.5) == 1.0


def test_ap_no_predictions_is_zero():
    assert average_precision([frame(), frame()], [np.array([box()]), np.zeros((0, 5))]) == 0.0


def test_ap_no_ground_truth_is_none():
    assert average_precision([frame((box(), 0.9))], [np.zeros((0, 5))]) is None
    assert average_precision([], []) is None


def test_ap_one_miss():
    gts = [np.array([box(), box(10.0, 0.0)])]
    assert average_precision([frame((box(), 0.9))], gts) == pytest.approx(0.5)


def test_ap_false_positive_below_true_positive():
    assert average_precision([frame((box(), 0.9), (FAR, 0.1))], [np.array([box()])]) == 1.0


def test_ap_false_positive_above_true_positive():
    # P-R points (r=0, p=0), (r=1, p=1/2): interpolated precision 1/2 over the recall step
    ap = average_precision([frame((box(), 0.1), (FAR, 0.9))], [np.array([box()])])
    assert ap == pytest.approx(0.5)


def test_ap_ties_keep_input_order():
    """Equal scores rank in input order: earlier frame, then lower box index, comes first."""
    gt = [np.array([box()])]
    fp_first = [frame((FAR, 0.5), (box(), 0.5))]
    tp_first = [frame((box(), 0.5), (FAR, 0.5))]
    assert {average_precision(fp_first, gt) for _ in range(5)} == {0.5}
    assert {average_precision(tp_first, gt) for _ in range(5)} == {1.0}
    gts = [np.zeros((0, 5)), np.array([box()])]
    assert average_precision([frame((FAR, 0.5)), frame((box(), 0.5))], gts) == pytest.approx(0.5)


def test_ap_distance_criterion():
    gts = [np.array([box()])]
    preds = [frame((box(0.54, 0.72), 0.9))]  # 0.9 m away
    assert average_precision(preds, gts, "distance", 1.0) == 1.0
    assert average_precision(preds, gts, "distance", 0.5) == 0.0


def test_duplicate_detection_is_false_positive():
    # TP, duplicate FP, TP over 2 GT: precision 1, 1/2, 2/3 at recall 1/2, 1/2, 1
    # -> AP = 1/2 * 1 + 1/2 * 2/3
    gts = [np.array([box(), box(10.0, 0.0)])]
    preds = [frame((box(), 0.9), (box(0.1, 0.0), 0.8), (box(10.0, 0.0), 0.7))]
    assert average_precision(preds, gts) == pytest.approx(1 / 2 + 1 / 3)


def test_one_prediction_matches_one_ground_truth():
    # both GTs are within the threshold of the single prediction; it takes one of them
    gts = [np.array([box(), box(1.0, 0.0)])]
    assert average_precision([frame((box(0.5, 0.0), 0.9))], gts, "distance", 1.0) == 0.5
    gts = [np.array([box(), box(0.5, 0.0)])]  # IoU 0.88 with each
    assert average_precision([frame((box(0.25, 0.0), 0.9))], gts) == 0.5


def test_match_takes_the_best_unmatched_ground_truth():
    # the first prediction is nearer the second GT (0.6 m) than the first (0.9 m); taking the
    # first GT by index would leave the second prediction (0.5 m from the first GT) unmatched
    gts = [np.array([box(1.5, 0.0), box()])]
    preds = [frame((box(0.6, 0.0), 0.9), (box(2.0, 0.0), 0.8))]
    assert average_precision(preds, gts, "distance", 1.0) == 1.0


def test_ap_accepts_torch():
    gts = [torch.tensor([box()])]
    preds = [(torch.tensor([box(), FAR]), torch.tensor([0.1, 0.9]))]
    assert average_precision(preds, gts) == pytest.approx(0.5)


def test_mean_average_precision():
    gts = [np.array([box()])]
    # 0.9 m sideways: IoU 4.4 / 11.6 < 0.5, matched at 1, 2 and 4 m but not at 0.5 m
    out = mean_average_precision([frame((box(0.0, 0.9), 0.9))], gts)
    assert out["map50"] == 0.0
    assert out["ap_distance"] == {0.5: 0.0, 1.0: 1.0, 2.0: 1.0, 4.0: 1.0}
    assert out["nds_map"] == pytest.approx(0.75)
    none = mean_average_precision([frame((box(), 0.9))], [np.zeros((0, 5))])
    assert none["map50"] is None and none["nds_map"] is None
    assert set(none["ap_distance"].values()) == {None}


@pytest.mark.parametrize(
    "preds, gts, kw, match",
    [
        ([frame()], [], {}, "one entry per frame, got 1 and 0"),
        ([frame()], [np.zeros((0, 5))], {"criterion": "giou"}, r"one of \('iou', 'distance'\)"),
        ([frame()], [np.zeros((0, 5))], {"threshold": 1.5}, r"IoU threshold .*\(0, 1\]"),
        ([frame()], [np.zeros((0, 5))], {"criterion": "distance", "threshold": 0}, "> 0 metres"),
        (
            [(np.array([box()]), np.array([0.5, 0.4]))],
            [np.zeros((0, 5))],
            {},
            "1 boxes but 2 scores",
        ),
        ([(np.array([box()]), np.array([np.nan]))], [np.zeros((0, 5))], {}, "finite"),
        ([frame()], [np.zeros((2, 4))], {}, r"ground_truths\[0\] must have shape \(N, 5\)"),
        ([(np.array([box()]),)], [np.zeros((0, 5))], {}, r"\(boxes, scores\) pair"),
    ],
)
def test_ap_bad_input(preds, gts, kw, match):
    with pytest.raises(ValueError, match=match):
        average_precision(preds, gts, **kw)
