"""Video-depth metrics: scale recovery, the L1 fit, scale&shift, resizing, masks, the weighted average."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fvkv.eval.depth import average_depth_metrics, depth_metrics, fit_scale, fit_scale_shift
from tests._optional import require


def gt_depth(seed: int = 0, shape=(3, 12, 16)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.5, 20.0, size=shape)
    gt[rng.uniform(size=shape) < 0.1] = 0.0  # holes
    return gt


def test_depth_times_a_known_scale_gives_zero_error_and_the_scale():
    gt = gt_depth()
    pred = np.where(gt > 0, gt / 3.2, 5.0)  # garbage where GT is invalid
    out = depth_metrics(pred, gt)
    assert set(out) == {"abs_rel", "delta_1_25", "scale", "valid_pixels"}
    assert out["scale"] == pytest.approx(3.2, rel=1e-9)
    assert out["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    assert out["delta_1_25"] == 1.0
    assert out["valid_pixels"] == int((gt > 0).sum())
    assert isinstance(out["valid_pixels"], int) and isinstance(out["abs_rel"], float)


def test_one_scale_for_all_frames_not_one_per_frame():
    gt = gt_depth(1)
    pred = gt.copy()
    pred[1] *= 2.0  # a per-frame scale would hide this; the sequence scale cannot
    out = depth_metrics(torch.from_numpy(pred).float(), torch.from_numpy(gt).float())
    assert out["abs_rel"] > 0.1


def test_l1_fit_ignores_a_minority_of_outliers():
    rng = np.random.default_rng(2)
    gt = rng.uniform(1, 10, size=1000)
    pred = gt / 2.0
    # 10 % garbage. The L1 objective sum |s p - g| weighs pixels by p, so the garbage is small depths.
    pred[:100] = rng.uniform(0, 1, size=100)
    assert fit_scale(pred, gt) == pytest.approx(2.0, rel=1e-6)


def test_l1_fit_follows_the_protocol_iteration():
    rng = np.random.default_rng(3)
    gt, pred = rng.uniform(1, 10, size=200), rng.uniform(1, 10, size=200)
    s = gt.mean() / pred.mean()
    for _ in range(10):
        w = 1 / (np.abs(s * pred - gt) + 1e-8)
        s = max((w * pred * gt).sum() / (w * pred * pred).sum(), 1e-3)
    assert fit_scale(pred, gt) == pytest.approx(s, rel=1e-12)


def test_scale_is_kept_above_1e_3():
    gt = gt_depth(4)
    out = depth_metrics(gt * 1e6, gt)
    assert out["scale"] == 1e-3


def test_scale_and_shift_alignment():
    gt = gt_depth(5)
    pred = (gt - 0.5) / 2.0
    out = depth_metrics(pred, gt, align="scale&shift")
    assert out["scale"] == pytest.approx(2.0, rel=1e-9) and out["shift"] == pytest.approx(0.5, abs=1e-9)
    assert out["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    s, t = fit_scale_shift(pred[gt > 0], gt[gt > 0])
    assert (s, t) == pytest.approx((2.0, 0.5))


def test_prediction_of_another_size_is_resized_to_the_gt():
    require("cv2", what="opencv (cv2)")
    gt = np.full((2, 8, 10), 4.0)
    pred = np.full((2, 4, 5), 1.0)  # bicubic resize of a constant stays constant
    out = depth_metrics(pred, gt)
    assert out["scale"] == pytest.approx(4.0) and out["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert out["valid_pixels"] == 160


def test_valid_mask_drops_zero_far_and_non_finite_pixels():
    gt = np.array([[[0.0, 1.0, 2.0, 70.0, 80.0, np.nan, 4.0]]])
    pred = np.array([[[9.0, 1.0, 2.0, 9.0, 9.0, 9.0, np.nan]]])
    out = depth_metrics(pred, gt)
    assert out["valid_pixels"] == 2 and out["abs_rel"] == pytest.approx(0.0, abs=1e-9)
    assert depth_metrics(pred, gt, max_depth=100.0)["valid_pixels"] == 4


def test_abs_rel_and_delta_by_hand():
    # Scale 1 is exact for the three pixels that carry most of the L1 weight (p); the fourth is off by 2x.
    gt = np.array([[[8.0, 4.0, 2.0, 1.0]]])
    pred = np.array([[[8.0, 4.0, 2.0, 2.0]]])
    out = depth_metrics(pred, gt)
    assert out["scale"] == pytest.approx(1.0, rel=1e-6)
    assert out["abs_rel"] == pytest.approx(0.25, rel=1e-5)
    assert out["delta_1_25"] == 0.75


def test_delta_clamps_non_positive_predictions():
    gt = np.array([[[1.0, 2.0, 3.0, 4.0]]])
    pred = np.array([[[1.0, 2.0, 3.0, -1.0]]])  # after scale&shift the last one stays negative
    out = depth_metrics(pred, gt, align="scale&shift")
    assert np.isfinite(out["delta_1_25"]) and out["delta_1_25"] < 1.0


def test_dataset_average_is_weighted_by_valid_pixels():
    rows = [
        {"abs_rel": 0.1, "delta_1_25": 0.9, "valid_pixels": 100},
        {"abs_rel": 0.4, "delta_1_25": 0.5, "valid_pixels": 300},
    ]
    out = average_depth_metrics(rows)
    assert out["abs_rel"] == pytest.approx(0.325) and out["delta_1_25"] == pytest.approx(0.6)
    assert out["valid_pixels"] == 400


def test_depth_metrics_reject_bad_input():
    gt = gt_depth()
    with pytest.raises(ValueError, match="align"):
        depth_metrics(gt, gt, align="median")
    with pytest.raises(ValueError, match="pred"):
        depth_metrics(gt[:2], gt)
    with pytest.raises(ValueError, match="gt"):
        depth_metrics(gt[0], gt[0])
    with pytest.raises(ValueError, match="no valid pixel"):
        depth_metrics(gt, np.zeros_like(gt))
    with pytest.raises(ValueError, match="max_depth"):
        depth_metrics(gt, gt, max_depth=0.0)
