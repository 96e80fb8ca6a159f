"""Reconstruction metrics on hand-built clouds with known answers; alignment, crop, back-projection."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fvkv.eval.recon import (
    align_points,
    average_recon_metrics,
    backproject_depth,
    center_crop,
    long3d_metrics,
    recon_metrics,
)
from tests._optional import require

require("open3d")


def grid(nx: int, ny: int, nz: int = 1, spacing: float = 1.0) -> np.ndarray:
    axes = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    return np.stack([a.ravel() for a in axes], axis=1).astype(np.float64) * spacing


def wavy_surface(n: int = 60, seed: int = 0) -> np.ndarray:
    """A non-planar surface z = 0.3 sin(2x) cos(3y) sampled at jittered points in [0, 2]^2."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 2, size=(n * n, 2))
    return np.c_[xy, 0.3 * np.sin(2 * xy[:, 0]) * np.cos(3 * xy[:, 1])]


def test_offset_plane_gives_the_offset_as_acc_and_comp():
    gt = grid(12, 12)  # z = 0, spacing 1
    pred = gt + [0.0, 0.0, 0.3]  # nearest neighbour: the point straight below, 0.3 away
    out = recon_metrics(pred, gt, icp=False)
    for key in ("acc", "acc_med", "comp", "comp_med"):
        assert out[key] == pytest.approx(0.3, abs=1e-12), key
    assert out["nc"] == pytest.approx(1.0, abs=1e-9)  # both planes have normals +-z
    assert out["nc_med"] == pytest.approx(1.0, abs=1e-9)
    assert set(out) == {"acc", "acc_med", "comp", "comp_med", "nc", "nc_med"}
    assert all(isinstance(v, float) for v in out.values())


def test_partial_prediction_gives_exact_completion():
    gt = grid(5, 5, 5)  # layers x = 0..4 of 25 points
    pred = gt[gt[:, 0] < 2]  # only layers x = 0, 1
    out = recon_metrics(torch.from_numpy(pred), gt, icp=False)
    assert out["acc"] == 0.0 and out["acc_med"] == 0.0
    # GT layers x = 2, 3, 4 are 1, 2, 3 away: mean (0 + 0 + 1 + 2 + 3) / 5, median 1.
    assert out["comp"] == pytest.approx(1.2, abs=1e-12)
    assert out["comp_med"] == pytest.approx(1.0, abs=1e-12)


def test_a_cloud_against_itself_scores_zero_and_nc_one():
    cloud = wavy_surface()
    out = recon_metrics(cloud, cloud, icp=True)
    assert out["acc"] == pytest.approx(0.0, abs=1e-9) and out["comp"] == pytest.approx(0.0, abs=1e-9)
    assert out["acc_med"] == pytest.approx(0.0, abs=1e-9) and out["comp_med"] == pytest.approx(0.0, abs=1e-9)
    assert out["nc"] == pytest.approx(1.0, abs=1e-9) and out["nc_med"] == pytest.approx(1.0, abs=1e-9)


def test_icp_removes_a_small_rigid_misregistration():
    gt = wavy_surface(seed=1)
    angle = math.radians(1.0)
    rot = np.array([[math.cos(angle), -math.sin(angle), 0], [math.sin(angle), math.cos(angle), 0], [0, 0, 1]])
    pred = (gt - 1.0) @ rot.T + 1.0 + [0.02, -0.01, 0.015]
    without = recon_metrics(pred, gt, icp=False)
    with_icp = recon_metrics(pred, gt, icp=True)
    assert without["acc"] > 0.01
    assert with_icp["acc"] < 1e-4 and with_icp["comp"] < 1e-4
    assert with_icp["nc"] > 0.999


def test_recon_metrics_rejects_bad_clouds():
    with pytest.raises(ValueError, match="pred_pts"):
        recon_metrics(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="gt_pts"):
        recon_metrics(np.zeros((5, 3)), np.full((5, 3), np.nan))
    with pytest.raises(ValueError, match="pred_pts must hold at least 1"):
        recon_metrics(np.zeros((0, 3)), np.zeros((5, 3)))


# --- alignment ------------------------------------------------------------------------------------------


def test_median_alignment_undoes_scale_and_depth_shift_and_ignores_invalid_pixels():
    rng = np.random.default_rng(2)
    gt = rng.normal(size=(2, 6, 7, 3)) + [0, 0, 4]
    valid = rng.uniform(size=(2, 6, 7)) > 0.2
    pred = 2.5 * gt + [0.0, 0.0, 7.0]
    pred[~valid] = np.nan  # garbage outside the mask must not matter
    p, g = align_points(pred, gt, valid)
    expected_g = gt.copy()
    expected_g[..., 2] -= np.median(gt[valid][:, 2])
    np.testing.assert_allclose(g, expected_g, atol=1e-12)
    np.testing.assert_allclose(p[valid], expected_g[valid], atol=1e-12)


def test_median_alignment_scale_is_clipped():
    gt = np.random.default_rng(3).normal(size=(50, 3))
    pred = gt * 1e-6  # sigma_pred = 1e-6 * sigma_gt, clipped to 1e-3
    p, g = align_points(pred, gt)
    sigma = lambda x: np.median(np.linalg.norm(x - np.median(x, 0), axis=1))  # noqa: E731
    pz = pred.copy()
    pz[:, 2] -= np.median(pred[:, 2])
    np.testing.assert_allclose(p, pz * sigma(g) / 1e-3, rtol=1e-9)


def test_umeyama_alignment_removes_a_rotation_that_median_alignment_keeps():
    rng = np.random.default_rng(4)
    gt = rng.normal(size=(100, 3)) + [0, 0, 3]
    angle = 0.4
    rot = np.array([[1, 0, 0], [0, math.cos(angle), -math.sin(angle)], [0, math.sin(angle), math.cos(angle)]])
    pred = 0.5 * gt @ rot.T + [1.0, 2.0, 3.0]
    p_u, g_u = align_points(pred, gt, mode="umeyama")
    np.testing.assert_allclose(p_u, g_u, atol=1e-9)
    p_m, g_m = align_points(pred, gt, mode="median")
    assert np.abs(p_m - g_m).max() > 0.1


def test_align_points_rejects_bad_input():
    with pytest.raises(ValueError, match="mode"):
        align_points(np.zeros((4, 3)), np.zeros((4, 3)), mode="icp")
    with pytest.raises(ValueError, match="one shape"):
        align_points(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="at least 3"):
        align_points(np.ones((4, 3)), np.ones((4, 3)), np.array([True, True, False, False]))


# --- back-projection and crop ----------------------------------------------------------------------------


def test_backproject_depth_pixel_geometry_and_validity():
    depth = np.zeros((1, 4, 5))
    depth[0, 1, 3] = 2.0
    depth[0, 2, 0] = np.nan
    depth[0, 3, 4] = -1.0
    K = np.array([[100.0, 0, 2.0], [0, 50.0, 1.5], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, 3] = [10.0, 20.0, 30.0]
    pts, valid = backproject_depth(depth, K, c2w[None])
    assert valid.sum() == 1 and valid[0, 1, 3]
    np.testing.assert_allclose(pts[0, 1, 3], [(3 - 2.0) * 2 / 100 + 10, (1 - 1.5) * 2 / 50 + 20, 32.0])
    assert np.all(pts[~valid] == 0)
    with pytest.raises(ValueError, match="K"):
        backproject_depth(depth, np.eye(4))


def test_center_crop_takes_the_central_window():
    x = np.arange(2 * 392 * 518).reshape(2, 392, 518)
    out = center_crop(x, 224)
    assert out.shape == (2, 224, 224)
    assert out[0, 0, 0] == x[0, 84, 147] and out[1, -1, -1] == x[1, 84 + 223, 147 + 223]
    with pytest.raises(ValueError, match="larger"):
        center_crop(x, 400)


# --- Long3D and dataset averages --------------------------------------------------------------------------


def test_long3d_scores_zero_for_a_translated_copy():
    cloud = wavy_surface(80, seed=5)
    out = long3d_metrics(cloud + [3.0, -2.0, 1.0], cloud)
    assert out["acc"] < 1e-6 and out["comp"] < 1e-6
    assert out["nc"] > 1 - 1e-6


def test_long3d_rescales_the_prediction_and_subsamples():
    cloud = wavy_surface(80, seed=6)
    out = long3d_metrics(1.7 * cloud, cloud, pred_fraction=0.5)
    assert out["acc"] < 0.02 and out["comp"] < 0.02  # scale recovered up to voxel/subsampling noise
    with pytest.raises(ValueError, match="pred_fraction"):
        long3d_metrics(cloud, cloud, pred_fraction=0.0)


def test_dataset_recon_score_is_the_plain_mean():
    rows = [dict.fromkeys(("acc", "acc_med", "comp", "comp_med", "nc", "nc_med"), v) for v in (0.1, 0.3)]
    assert average_recon_metrics(rows) == pytest.approx(dict.fromkeys(rows[0], 0.2))
