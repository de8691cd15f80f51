"""Depth metrics and point-cloud metrics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mvg.evaluate import METRIC_NAMES, DepthMetrics, depth_metrics, format_table, image_metrics
from mvg.pointcloud import VoxelMask, accuracy_completeness, in_bbox, nearest_distances

# One image: GT with an invalid pixel, a prediction with known errors.
#   valid pixels (row-major): gt 10, 20, 40, 50, 60; pred 10.4, 22.5, 43.5, 50, NaN (-> 0)
#   |err| = 0.4, 2.5, 3.5, 0, 60;  rel = 0.04, 0.125, 0.0875, 0, 1
GT = np.array([[10.0, 20.0, 0.0], [40.0, 50.0, 60.0]], dtype=np.float32)
PRED = np.array([[10.4, 22.5, 99.0], [43.5, 50.0, np.nan]], dtype=np.float32)
HINTS = np.array([[0.0, 20.0, 0.0], [40.0, 0.0, 0.0]], dtype=np.float32)  # at pixels (0,1), (1,0)


def test_metric_names_are_the_documented_json_keys():
    assert METRIC_NAMES == (
        "err_abs_1", "err_abs_2", "err_abs_3", "err_abs_4",
        "err_rel_0.01", "err_rel_0.02", "err_rel_0.05", "mae",
    )  # fmt: skip


def test_image_metrics_hand_computed():
    m = image_metrics(PRED, GT)
    assert m["err_abs_1"] == pytest.approx(3 / 5)  # 2.5, 3.5, 60
    assert m["err_abs_2"] == pytest.approx(3 / 5)
    assert m["err_abs_3"] == pytest.approx(2 / 5)  # 3.5, 60
    assert m["err_abs_4"] == pytest.approx(1 / 5)  # 60
    assert m["err_rel_0.01"] == pytest.approx(4 / 5)  # 0.04, 0.125, 0.0875, 1
    assert m["err_rel_0.02"] == pytest.approx(4 / 5)
    assert m["err_rel_0.05"] == pytest.approx(3 / 5)  # 0.125, 0.0875, 1
    assert m["mae"] == pytest.approx((0.4 + 2.5 + 3.5 + 0 + 60) / 5, rel=1e-5)


def test_nonhint_group_excludes_hint_pixels():
    m = depth_metrics(torch.from_numpy(PRED), torch.from_numpy(GT), torch.from_numpy(HINTS))
    # non-hint valid pixels: gt 10, 50, 60 with |err| 0.4, 0, 60
    assert m["err_abs_1_nonhint"] == pytest.approx(1 / 3)
    assert m["err_rel_0.01_nonhint"] == pytest.approx(2 / 3)
    assert m["mae_nonhint"] == pytest.approx((0.4 + 0 + 60) / 3, rel=1e-5)
    assert m["err_abs_1"] == pytest.approx(3 / 5)  # the all-pixel group includes the hints


def test_threshold_is_strict():
    gt = np.full((1, 2), 10.0, np.float32)
    pred = np.array([[11.0, 11.5]], np.float32)  # errors exactly 1 and 1.5
    assert image_metrics(pred, gt)["err_abs_1"] == pytest.approx(0.5)


def test_per_image_averaging_not_pixel_pooling():
    acc = DepthMetrics()
    gt_a = np.array([[10.0, 0.0, 0.0, 0.0]], np.float32)  # 1 valid pixel, error 5
    acc.update(gt_a + np.float32(5.0), gt_a)
    gt_b = np.array([[10.0, 10.0, 10.0, 0.0]], np.float32)  # 3 valid pixels, exact
    acc.update(gt_b.copy(), gt_b)
    out = acc.compute()
    assert out["images"] == 2
    assert out["err_abs_1"] == pytest.approx(0.5)  # pooled over pixels it would be 0.25
    assert out["mae"] == pytest.approx(2.5)


def test_images_without_valid_gt_or_without_nonhint_pixels():
    acc = DepthMetrics()
    acc.update(np.ones((2, 2), np.float32), np.zeros((2, 2), np.float32))  # no valid GT: skipped
    gt = np.array([[10.0, 20.0]], np.float32)
    pred = np.array([[12.0, 20.0]], np.float32)
    acc.update(pred, gt, hints=gt)  # every valid pixel is a hint: no non-hint group
    gt2 = np.array([[10.0, 20.0]], np.float32)
    acc.update(np.array([[10.0, 30.0]], np.float32), gt2, hints=np.array([[10.0, 0.0]], np.float32))
    out = acc.compute()
    assert out["images"] == 2
    assert out["err_abs_1"] == pytest.approx((0.5 + 0.5) / 2)
    assert out["err_abs_1_nonhint"] == pytest.approx(1.0)  # only the second image defines it
    assert out["mae_nonhint"] == pytest.approx(10.0)


def test_batch_update_equals_single_updates():
    rng = np.random.default_rng(0)
    gt = rng.uniform(1, 10, (3, 8, 9)).astype(np.float32)
    gt[rng.random(gt.shape) < 0.3] = 0
    pred = gt + rng.normal(0, 2, gt.shape).astype(np.float32)
    hints = np.where(rng.random(gt.shape) < 0.1, gt, 0).astype(np.float32)
    batched = DepthMetrics()
    batched.update(torch.from_numpy(pred), torch.from_numpy(gt), torch.from_numpy(hints))
    single = DepthMetrics()
    for b in range(3):
        single.update(pred[b], gt[b], hints[b])
    a, s = batched.compute(), single.compute()
    for key in a:
        assert a[key] == pytest.approx(s[key])
    # and equals a direct numpy computation of the mean over images
    expected = np.mean([np.mean(np.abs(pred[b] - gt[b])[gt[b] > 0] > 1) for b in range(3)])
    assert a["err_abs_1"] == pytest.approx(expected)


def test_metrics_reject_bad_shapes():
    with pytest.raises(ValueError, match="pred/gt"):
        image_metrics(np.zeros((2, 3)), np.zeros((3, 2)))
    with pytest.raises(TypeError, match="pred"):
        image_metrics([[1.0]], np.zeros((1, 1)))


def test_format_table_lists_every_metric():
    acc = DepthMetrics()
    acc.update(PRED, GT, HINTS)
    table = format_table(acc.compute())
    for name in METRIC_NAMES:
        assert name in table
    assert "images" in table


# --- point clouds ---------------------------------------------------------------------------

PRED_CLOUD = np.array([[0.0, 0, 0], [1, 0, 0], [5, 0, 0]])
REF_CLOUD = np.array([[0.0, 0, 0], [1, 0, 0], [1, 3, 0]])


def test_accuracy_completeness_hand_built():
    m = accuracy_completeness(PRED_CLOUD, REF_CLOUD)
    # pred -> ref: 0, 0, 4 ; ref -> pred: 0, 0, 3
    assert m.accuracy == pytest.approx(4 / 3)
    assert m.completeness == pytest.approx(1.0)
    assert m.overall == pytest.approx((4 / 3 + 1) / 2)
    assert math.isnan(m.fscore)


def test_distance_cap_and_outlier_threshold():
    capped = accuracy_completeness(PRED_CLOUD, REF_CLOUD, max_distance=2.0)
    assert capped.accuracy == pytest.approx(2 / 3)  # 0, 0, min(4, 2)
    assert capped.completeness == pytest.approx(2 / 3)
    dtu = accuracy_completeness(PRED_CLOUD, REF_CLOUD, max_distance=60, outlier_distance=3.5)
    assert dtu.accuracy == pytest.approx(0.0)  # 4 is an outlier
    assert dtu.completeness == pytest.approx(1.0)  # 3 < 3.5 is kept


def test_precision_recall_fscore():
    m = accuracy_completeness(PRED_CLOUD, REF_CLOUD, threshold=3.5)
    assert m.precision == pytest.approx(2 / 3)
    assert m.recall == pytest.approx(1.0)
    assert m.fscore == pytest.approx(2 * (2 / 3) / (2 / 3 + 1))


def test_an_empty_prediction_scores_zero_recall_and_fscore():
    m = accuracy_completeness(np.zeros((0, 3)), REF_CLOUD, threshold=3.5)
    assert m.recall == 0.0 and m.fscore == 0.0 and m.num_pred == 0
    assert math.isnan(m.accuracy) and math.isnan(m.precision) and m.completeness > 0


def test_masks_select_points_but_not_the_trees():
    # the far predicted point is outside the bbox: not averaged, but it still serves as a neighbour
    bbox = (np.array([-1.0, -1, -1]), np.array([2.0, 4, 1]))
    m = accuracy_completeness(PRED_CLOUD, REF_CLOUD, bbox=bbox)
    assert m.num_pred == 2 and m.num_ref == 3
    assert m.accuracy == pytest.approx(0.0)
    assert m.completeness == pytest.approx(1.0)
    m2 = accuracy_completeness(PRED_CLOUD, REF_CLOUD, ref_valid=np.array([True, True, False]))
    assert m2.completeness == pytest.approx(0.0)


def test_voxel_mask():
    occ = np.zeros((3, 3, 3), bool)
    occ[1, 1, 1] = True
    mask = VoxelMask(occ, origin=[0.0, 0.0, 0.0], voxel_size=2.0)
    pts = np.array([[2.0, 2, 2], [2.9, 1.1, 2.0], [3.1, 2, 2], [-10, 0, 0]])
    assert mask.contains(pts).tolist() == [True, True, False, False]
    m = accuracy_completeness(PRED_CLOUD + 2, REF_CLOUD + 2, observation_mask=mask)
    assert m.num_pred == 1
    assert m.accuracy == pytest.approx(0.0)


def test_nearest_distances_match_brute_force():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(200, 3))
    r = rng.normal(size=(150, 3))
    brute = np.sqrt(((q[:, None] - r[None]) ** 2).sum(-1)).min(1)
    np.testing.assert_allclose(nearest_distances(q, r), brute, rtol=1e-12)
    np.testing.assert_allclose(nearest_distances(q, r, max_distance=0.3), np.minimum(brute, 0.3), rtol=1e-12)
    assert np.all(nearest_distances(q, np.zeros((0, 3)), max_distance=5.0) == 5.0)
    np.testing.assert_array_equal(nearest_distances(q, r, workers=1), nearest_distances(q, r, workers=2))
    with pytest.raises(ValueError, match="workers: expected a thread count"):
        nearest_distances(q, r, workers=0)


def test_pointcloud_bad_input():
    with pytest.raises(ValueError, match="pred"):
        accuracy_completeness(np.zeros((4, 2)), REF_CLOUD)
    with pytest.raises(ValueError, match="max_distance"):
        nearest_distances(PRED_CLOUD, REF_CLOUD, max_distance=0)
    with pytest.raises(ValueError, match="bbox"):
        in_bbox(PRED_CLOUD, [1, 1, 1], [0, 0, 0])
    with pytest.raises(ValueError, match="non-finite"):
        accuracy_completeness(np.array([[np.nan, 0, 0]]), REF_CLOUD)


def test_confidence_halves_split_each_image_by_confidence() -> None:
    from mvg.evaluate import CONFIDENCE_HALVES, confidence_halves

    gt = torch.ones(2, 3)
    pred = torch.tensor([[1.0, 1.5, 1.0], [1.5, 1.0, 1.5]])  # wrong at 3 of 6 pixels
    confidence = torch.tensor([[0.9, 0.1, 0.8], [0.2, 0.7, 0.3]])  # the right ones most confident
    got = confidence_halves(pred, confidence, gt)
    assert got == {CONFIDENCE_HALVES[0]: 0.0, CONFIDENCE_HALVES[1]: 1.0}
    assert confidence_halves(pred, -confidence, gt) == {CONFIDENCE_HALVES[0]: 1.0, CONFIDENCE_HALVES[1]: 0.0}
    # hint pixels are left out: the most confident right pixel is a hint, leaving 5 pixels (the
    # odd one goes to the less confident half): 2 right ones confident, 3 wrong ones not
    hints = torch.zeros(2, 3)
    hints[0, 0] = 1.0
    got = confidence_halves(pred, confidence, gt, hints)
    assert got[CONFIDENCE_HALVES[0]] == 0.0 and got[CONFIDENCE_HALVES[1]] == pytest.approx(1.0)
    # ties keep pixel order (right, wrong, right | wrong, right, wrong); a NaN confidence ranks last
    nan_first = confidence.clone()
    nan_first[0, 0] = math.nan
    assert confidence_halves(pred, nan_first, gt)[CONFIDENCE_HALVES[1]] == pytest.approx(2 / 3)
    flat = confidence_halves(pred, torch.zeros(2, 3), gt)
    assert flat == {CONFIDENCE_HALVES[0]: pytest.approx(1 / 3), CONFIDENCE_HALVES[1]: pytest.approx(2 / 3)}
    assert confidence_halves(pred[:1, :1], confidence[:1, :1], gt[:1, :1]) == {}
    with pytest.raises(ValueError, match="confidence"):
        confidence_halves(pred, confidence[:1], gt)


def test_depth_metrics_average_the_halves_when_given_a_confidence() -> None:
    from mvg.evaluate import CONFIDENCE_HALVES, DepthMetrics, format_table

    acc = DepthMetrics()
    gt = torch.ones(2, 2, 2)
    pred = torch.tensor([[[1.0, 2.0], [1.0, 2.0]], [[1.0, 1.0], [1.0, 2.0]]])
    confidence = torch.tensor([[[1.0, 0.0], [1.0, 0.0]], [[0.0, 1.0], [0.5, 0.7]]])
    acc.update(pred, gt, None, confidence)
    out = acc.compute()
    # image 1: confident (1, 1) right, others wrong -> 0, 1; image 2: confident = pixels 1 (1.0)
    # and 3 (0.7, wrong) -> 0.5; others 0.0 and 0.5 right -> 0
    assert out[CONFIDENCE_HALVES[0]] == pytest.approx(0.25) and out[CONFIDENCE_HALVES[1]] == pytest.approx(0.5)
    assert CONFIDENCE_HALVES[0] in format_table(out)
    plain = DepthMetrics()
    plain.update(pred, gt)
    assert CONFIDENCE_HALVES[0] not in plain.compute()
