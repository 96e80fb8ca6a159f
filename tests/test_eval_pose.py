"""Pose metrics: Umeyama, pose decoding, ATE/RPE on trajectories with known answers, and evo's numbers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fvkv.eval.pose import (
    align_trajectory,
    ate,
    average_pose_metrics,
    pose_enc_to_c2w,
    quat_to_rotmat,
    rpe,
    umeyama,
)
from tests._optional import require


def rodrigues(axis, angle) -> np.ndarray:
    """Rotation matrix of ``angle`` about ``axis`` (independent of the quaternion code under test)."""
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def random_rotation(rng) -> np.ndarray:
    return rodrigues(rng.normal(size=3), rng.uniform(0.1, 3.0))


def rz(angle: float) -> np.ndarray:
    return rodrigues([0, 0, 1], angle)


def se3(rot, t) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, t
    return out


def random_trajectory(rng, n: int) -> np.ndarray:
    poses = [se3(random_rotation(rng), rng.normal(size=3))]
    for _ in range(n - 1):
        step = se3(rodrigues(rng.normal(size=3), rng.uniform(0.01, 0.2)), rng.normal(scale=0.3, size=3))
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def apply_sim3(traj: np.ndarray, scale: float, rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    out = traj.copy()
    out[:, :3, :3] = rot @ traj[:, :3, :3]
    out[:, :3, 3] = scale * traj[:, :3, 3] @ rot.T + t
    return out


# --- Umeyama -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_umeyama_recovers_random_sim3(seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(50, 3))
    rot, scale, t = random_rotation(rng), rng.uniform(0.2, 5.0), rng.normal(size=3) * 3
    dst = scale * src @ rot.T + t
    s_hat, r_hat, t_hat = umeyama(src, dst)
    assert abs(s_hat - scale) < 1e-6
    np.testing.assert_allclose(r_hat, rot, atol=1e-6)
    np.testing.assert_allclose(t_hat, t, atol=1e-6)
    assert isinstance(s_hat, float)


def test_umeyama_without_scale_and_torch_inputs():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3))
    rot, t = random_rotation(rng), rng.normal(size=3)
    dst = src @ rot.T + t
    s_hat, r_hat, t_hat = umeyama(torch.from_numpy(src).float(), torch.from_numpy(dst).float(), with_scale=False)
    assert s_hat == 1.0
    np.testing.assert_allclose(r_hat, rot, atol=1e-5)
    np.testing.assert_allclose(t_hat, t, atol=1e-5)


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(30, 3))
    dst = src * np.array([1.0, 1.0, -1.0])  # a mirror image: the best proper rotation is not the mirror
    _, rot, _ = umeyama(src, dst)
    assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-9)


def test_umeyama_rejects_bad_input():
    with pytest.raises(ValueError, match="src"):
        umeyama(np.zeros((5, 2)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="same number"):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="identical"):
        umeyama(np.ones((5, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        umeyama(np.full((5, 3), np.nan), np.zeros((5, 3)))


# --- pose encoding -------------------------------------------------------------------------------------


def test_quat_to_rotmat_matches_rodrigues_scalar_last():
    axis, angle = np.array([0.3, -0.5, 0.8]), 1.1
    unit = axis / np.linalg.norm(axis)
    quat = np.r_[unit * math.sin(angle / 2), math.cos(angle / 2)]  # x, y, z, w
    np.testing.assert_allclose(quat_to_rotmat(quat), rodrigues(axis, angle), atol=1e-12)
    np.testing.assert_allclose(quat_to_rotmat(3.0 * quat), rodrigues(axis, angle), atol=1e-12)


def test_pose_enc_to_c2w_inverts_world_to_camera_and_builds_intrinsics():
    height, width = 392, 518
    axes, angles = [[0.3, -0.5, 0.8], [1.0, 0.2, 0.0]], [1.1, -0.4]
    trans = [np.array([0.5, -1.0, 2.0]), np.array([0.0, 0.3, -0.7])]
    fx, fy = [400.0, 380.0], [410.0, 390.0]
    enc, w2c = [], []
    for axis, angle, t, fxi, fyi in zip(axes, angles, trans, fx, fy):
        unit = np.asarray(axis) / np.linalg.norm(axis)
        quat = np.r_[unit * math.sin(angle / 2), math.cos(angle / 2)]
        fov_h, fov_w = 2 * math.atan((height / 2) / fyi), 2 * math.atan((width / 2) / fxi)
        enc.append(np.r_[t, quat, fov_h, fov_w])
        w2c.append(se3(rodrigues(axis, angle), t))
    c2w, K = pose_enc_to_c2w(torch.tensor(np.stack(enc), dtype=torch.float64), (height, width))
    np.testing.assert_allclose(c2w, np.linalg.inv(np.stack(w2c)), atol=1e-12)
    np.testing.assert_allclose(K[:, 0, 0], fx, rtol=1e-12)
    np.testing.assert_allclose(K[:, 1, 1], fy, rtol=1e-12)
    np.testing.assert_allclose(K[:, :2, 2], [[width / 2, height / 2]] * 2)
    np.testing.assert_allclose(K[:, 2], [[0, 0, 1]] * 2)


def test_pose_enc_to_c2w_rejects_bad_input():
    with pytest.raises(ValueError, match="pose_enc"):
        pose_enc_to_c2w(np.zeros((3, 7)), (10, 10))
    good = np.array([[0, 0, 0, 0, 0, 0, 1, 1.0, 1.0]])
    with pytest.raises(ValueError, match="image_hw"):
        pose_enc_to_c2w(good, (10,))
    with pytest.raises(ValueError, match="zero quaternion"):
        pose_enc_to_c2w(np.array([[0, 0, 0, 0, 0, 0, 0, 1.0, 1.0]]), (10, 10))


# --- ATE / RPE -----------------------------------------------------------------------------------------


def test_ate_and_rpe_vanish_for_a_sim3_copy_of_the_ground_truth():
    rng = np.random.default_rng(5)
    gt = random_trajectory(rng, 40)
    pred = apply_sim3(gt, 0.37, random_rotation(rng), rng.normal(size=3))
    assert ate(pred, gt) < 1e-9
    trans, rot = rpe(pred, gt)
    assert trans < 1e-9 and rot < 1e-6
    np.testing.assert_allclose(align_trajectory(pred, gt), gt, atol=1e-9)


def test_ate_is_bounded_by_the_unaligned_error_of_one_moved_camera():
    # One camera moved by 0.1 m: the optimal Sim(3) alignment can only lower the unaligned RMSE.
    rng = np.random.default_rng(6)
    gt = random_trajectory(rng, 12)
    pred = gt.copy()
    pred[3, :3, 3] += [0.1, 0.0, 0.0]
    unaligned = math.sqrt(0.1**2 / 12)
    assert 0 < ate(pred, gt) <= unaligned + 1e-12


@pytest.mark.parametrize("theta_deg", [0.5, 2.0])
def test_rpe_of_a_constant_per_step_heading_drift_is_analytic(theta_deg):
    # GT: a helix Q_{i+1} = Q_i A with A = [Rz(alpha) | (r, 0, h)]. Prediction: the same positions, but
    # the heading drifts by theta per frame (R_i -> R_i Rz(i theta)). Then E_i = [Rz(theta) | Rz(-alpha)
    # (Rz(-i theta) - I) t_A], so |t(E_i)| = 2 r |sin(i theta / 2)| and angle(E_i) = theta.
    alpha, r, h, theta, n = 0.3, 0.5, 0.1, math.radians(theta_deg), 30
    step = se3(rz(alpha), [r, 0.0, h])
    gt = [np.eye(4)]
    for _ in range(n - 1):
        gt.append(gt[-1] @ step)
    gt = np.stack(gt)
    pred = gt.copy()
    for i in range(n):
        pred[i, :3, :3] = gt[i, :3, :3] @ rz(i * theta)
    # A random Sim(3) on top: the alignment must undo it.
    rng = np.random.default_rng(7)
    pred = apply_sim3(pred, 2.5, random_rotation(rng), rng.normal(size=3))
    trans, rot = rpe(pred, gt)
    expected_trans = math.sqrt(np.mean([(2 * r * math.sin(i * theta / 2)) ** 2 for i in range(n - 1)]))
    assert trans == pytest.approx(expected_trans, rel=1e-9, abs=1e-12)
    assert rot == pytest.approx(theta_deg, rel=1e-9)
    assert ate(pred, gt) < 1e-9


def test_rpe_rotation_is_accurate_for_tiny_angles():
    gt = np.stack([se3(np.eye(3), [i, i * i * 0.1, 0.5 * i]) for i in range(5)])
    pred = gt.copy()
    for i in range(5):
        pred[i, :3, :3] = rz(i * 1e-7)
    _, rot = rpe(pred, gt)
    assert rot == pytest.approx(math.degrees(1e-7), rel=1e-6)


def test_trajectory_metrics_reject_bad_input():
    gt = random_trajectory(np.random.default_rng(8), 5)
    with pytest.raises(ValueError, match="same length"):
        ate(gt[:4], gt)
    with pytest.raises(ValueError, match="at least 2"):
        rpe(gt[:1], gt[:1])
    with pytest.raises(ValueError, match="pred_c2w"):
        ate(gt[:, :3], gt)


def test_dataset_pose_score_is_the_plain_mean():
    rows = [{"ate": 0.1, "rpe_trans": 0.01, "rpe_rot": 1.0}, {"ate": 0.3, "rpe_trans": 0.03, "rpe_rot": 2.0}]
    assert average_pose_metrics(rows) == pytest.approx({"ate": 0.2, "rpe_trans": 0.02, "rpe_rot": 1.5})


# --- cross-check against evo ----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ate_rpe_equal_evo_on_random_trajectories(seed):
    require("evo", "dev", what="evo (the ATE/RPE cross-check)")
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D

    rng = np.random.default_rng(100 + seed)
    gt = random_trajectory(rng, 60)
    noisy = gt.copy()
    for i in range(len(gt)):
        noisy[i] = noisy[i] @ se3(rodrigues(rng.normal(size=3), rng.uniform(0, 0.05)), rng.normal(scale=0.05, size=3))
    pred = apply_sim3(noisy, rng.uniform(0.3, 3.0), random_rotation(rng), rng.normal(size=3))

    ref, est = PosePath3D(poses_se3=list(gt)), PosePath3D(poses_se3=list(pred))
    est.align(ref, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    results = {}
    for name, relation in (
        ("trans", metrics.PoseRelation.translation_part),
        ("rot", metrics.PoseRelation.rotation_angle_deg),
    ):
        metric = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        metric.process_data((ref, est))
        results[name] = metric.get_statistic(metrics.StatisticsType.rmse)

    assert ate(pred, gt) == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-7)
    trans, rot = rpe(pred, gt)
    assert trans == pytest.approx(results["trans"], rel=1e-7)
    assert rot == pytest.approx(results["rot"], rel=1e-6)
