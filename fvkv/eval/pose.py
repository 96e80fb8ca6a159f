"""Camera-pose metrics of the protocol: pose decoding, Umeyama Sim(3), ATE and RPE (delta = 1 frame).

Conventions: camera-to-world matrices ``c2w[T, 4, 4]`` in OpenCV axes (x right, y down, z forward).
A Sim(3) alignment acts on a trajectory as ``R_i -> R R_i`` and ``p_i -> s R p_i + t``: the scale touches
positions only, so aligned poses keep orthonormal rotations (this is also what ``evo`` does).
"""

from __future__ import annotations

import numpy as np

from fvkv.eval._util import array, to_numpy


def quat_to_rotmat(quat) -> np.ndarray:
    """Rotation matrices of unit quaternions in scalar-last order.

    Parameters
    ----------
    quat : array [..., 4]
        ``(qx, qy, qz, qw)``; normalised here, so any non-zero scale is accepted.

    Returns
    -------
    np.ndarray [..., 3, 3]
    """
    q = to_numpy("quat", quat)
    if q.ndim < 1 or q.shape[-1] != 4:
        raise ValueError(f"quat must have shape [..., 4], got {list(q.shape)}")
    if not np.all(np.isfinite(q)):
        raise ValueError("quat contains non-finite values")
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0):
        raise ValueError("quat contains a zero quaternion")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    rot = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - z * w),
            2 * (x * z + y * w),
            2 * (x * y + z * w),
            1 - 2 * (x * x + z * z),
            2 * (y * z - x * w),
            2 * (x * z - y * w),
            2 * (y * z + x * w),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return rot.reshape(*q.shape[:-1], 3, 3)


def rotmat_to_quat_xyzw(rot) -> np.ndarray:
    """Unit quaternions of rotation matrices, scalar last, with ``w >= 0`` (the inverse of :func:`quat_to_rotmat`).

    Parameters
    ----------
    rot : array [T, 3, 3]

    Returns
    -------
    np.ndarray [T, 4]
        ``(qx, qy, qz, qw)``.
    """
    R = array("rot", rot, shape=(None, 3, 3), finite=True)
    q = np.empty((R.shape[0], 4))
    for i, m in enumerate(R):
        trace = np.trace(m)
        if trace > 0:
            s = 2.0 * np.sqrt(trace + 1.0)
            q[i] = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
        else:
            # Largest diagonal entry first: the branch whose square root stays away from zero.
            k = int(np.argmax(np.diag(m)))
            a, b = (k + 1) % 3, (k + 2) % 3
            s = 2.0 * np.sqrt(1.0 + m[k, k] - m[a, a] - m[b, b])
            v = np.empty(3)
            v[k] = 0.25 * s
            v[a] = (m[a, k] + m[k, a]) / s
            v[b] = (m[b, k] + m[k, b]) / s
            q[i] = [*v, (m[b, a] - m[a, b]) / s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, 3:4] < 0, -q, q)


def umeyama(src, dst, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity transform mapping ``src`` onto ``dst`` (Umeyama, 1991).

    Minimises ``sum_i |dst_i - (scale R src_i + t)|^2`` over rotations ``R`` (det +1), ``t`` and, when
    ``with_scale``, ``scale > 0``.

    Parameters
    ----------
    src, dst : array [N, 3]
        Corresponding points, ``N >= 2``, finite.
    with_scale : bool
        Fit the scale (Sim(3)); otherwise ``scale = 1`` (SE(3)).

    Returns
    -------
    scale : float
    R : np.ndarray [3, 3]
    t : np.ndarray [3]
    """
    src = array("src", src, shape=(None, 3), finite=True)
    dst = array("dst", dst, shape=(None, 3), finite=True)
    if src.shape[0] != dst.shape[0]:
        raise ValueError(f"src and dst must hold the same number of points, got {src.shape[0]} and {dst.shape[0]}")
    if src.shape[0] < 2:
        raise ValueError(f"src must hold at least 2 points, got {src.shape[0]}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    src_c, dst_c = src - mu_s, dst - mu_d
    var_s = float((src_c**2).sum(1).mean())
    if var_s == 0.0:
        raise ValueError("src points are all identical: the alignment is undefined")
    sigma = dst_c.T @ src_c / src.shape[0]
    u, d, vt = np.linalg.svd(sigma)
    s = np.ones(3)
    # Reflection guard: force det(R) = +1.
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2] = -1.0
    rot = u @ np.diag(s) @ vt
    scale = float((d * s).sum() / var_s) if with_scale else 1.0
    t = mu_d - scale * rot @ mu_s
    return scale, rot, t


#: Smallest field of view (radians) :func:`pose_enc_to_c2w` reads: a focal length of about 1000 image widths.
FOV_MIN = 1e-3


def pose_enc_to_c2w(pose_enc, image_hw) -> tuple[np.ndarray, np.ndarray]:
    """Decode StreamVGGT's 9-number pose encoding into camera-to-world matrices and intrinsics.

    The encoding is ``T (3), quaternion XYZW (4), fov_h, fov_w``; ``[R(q) | T]`` is world-to-camera,
    so ``c2w = [R^T | -R^T T]``. ``fy = (H/2)/tan(fov_h/2)``, ``fx = (W/2)/tan(fov_w/2)``, principal point
    at the image centre ``(W/2, H/2)``. A field of view outside (0, pi) has no finite focal length; it is
    clamped to ``[FOV_MIN, pi - FOV_MIN]`` (StreamVGGT's camera head ends in a ReLU, so a model with random
    weights predicts ``fov = 0`` for about half its frames).

    Parameters
    ----------
    pose_enc : array [T, 9]
    image_hw : (int, int)
        Height and width of the images the model saw.

    Returns
    -------
    c2w : np.ndarray [T, 4, 4]
    K : np.ndarray [T, 3, 3]
    """
    enc = array("pose_enc", pose_enc, shape=(None, 9), finite=True)
    try:
        height, width = (float(v) for v in image_hw)
    except (TypeError, ValueError) as err:
        raise ValueError(f"image_hw must be (height, width), got {image_hw!r}") from err
    if height <= 0 or width <= 0:
        raise ValueError(f"image_hw must be positive, got {image_hw!r}")
    fov_h, fov_w = (np.clip(enc[:, k], FOV_MIN, np.pi - FOV_MIN) for k in (7, 8))
    rot_w2c = quat_to_rotmat(enc[:, 3:7])
    rot_c2w = np.swapaxes(rot_w2c, -1, -2)
    c2w = np.tile(np.eye(4), (enc.shape[0], 1, 1))
    c2w[:, :3, :3] = rot_c2w
    c2w[:, :3, 3] = -np.einsum("tij,tj->ti", rot_c2w, enc[:, :3])
    K = np.zeros((enc.shape[0], 3, 3))
    K[:, 0, 0] = (width / 2) / np.tan(fov_w / 2)
    K[:, 1, 1] = (height / 2) / np.tan(fov_h / 2)
    K[:, 0, 2] = width / 2
    K[:, 1, 2] = height / 2
    K[:, 2, 2] = 1.0
    return c2w, K


def _trajectories(pred_c2w, gt_c2w) -> tuple[np.ndarray, np.ndarray]:
    pred = array("pred_c2w", pred_c2w, shape=(None, 4, 4), finite=True)
    gt = array("gt_c2w", gt_c2w, shape=(None, 4, 4), finite=True)
    if pred.shape[0] != gt.shape[0]:
        raise ValueError(f"pred_c2w and gt_c2w must have the same length, got {pred.shape[0]} and {gt.shape[0]}")
    if pred.shape[0] < 2:
        raise ValueError(f"pred_c2w must hold at least 2 poses, got {pred.shape[0]}")
    return pred, gt


def align_trajectory(pred_c2w, gt_c2w, with_scale: bool = True) -> np.ndarray:
    """Align a predicted trajectory to the ground truth by Umeyama on the camera positions.

    Parameters
    ----------
    pred_c2w, gt_c2w : array [T, 4, 4]
    with_scale : bool
        Sim(3) (default, the protocol) or SE(3).

    Returns
    -------
    np.ndarray [T, 4, 4]
        ``pred`` with rotations ``R R_i`` and positions ``s R p_i + t``.
    """
    pred, gt = _trajectories(pred_c2w, gt_c2w)
    scale, rot, t = umeyama(pred[:, :3, 3], gt[:, :3, 3], with_scale=with_scale)
    out = pred.copy()
    out[:, :3, :3] = rot @ pred[:, :3, :3]
    out[:, :3, 3] = scale * pred[:, :3, 3] @ rot.T + t
    return out


def ate(pred_c2w, gt_c2w) -> float:
    """Absolute trajectory error: RMSE of camera positions after Sim(3) alignment (metres).

    Parameters
    ----------
    pred_c2w, gt_c2w : array [T, 4, 4]
        Camera-to-world poses, ``T >= 2``.

    Returns
    -------
    float
    """
    pred, gt = _trajectories(pred_c2w, gt_c2w)
    aligned = align_trajectory(pred, gt)
    err = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    return float(np.sqrt(np.mean(err**2)))


def rotation_angle(rot) -> np.ndarray:
    """Rotation angle (radians) of rotation matrices ``[..., 3, 3]``.

    Uses ``atan2(|axis * sin|, cos)``, which stays accurate for tiny angles where ``arccos`` does not.
    """
    rot = np.asarray(rot, dtype=np.float64)
    cos = (np.trace(rot, axis1=-2, axis2=-1) - 1.0) / 2.0
    vee = np.stack(
        [rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0], rot[..., 1, 0] - rot[..., 0, 1]], axis=-1
    )
    sin = np.linalg.norm(vee, axis=-1) / 2.0
    return np.arctan2(sin, cos)


def _se3_inv(mat: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (*mat.shape[:-2], 1, 1))
    rot_t = np.swapaxes(mat[..., :3, :3], -1, -2)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, mat[..., :3, 3])
    return out


def rpe(pred_c2w, gt_c2w) -> tuple[float, float]:
    """Relative pose error with delta = 1 frame, after Sim(3) alignment.

    ``E_i = (Q_i^-1 Q_{i+1})^-1 (P_i^-1 P_{i+1})`` for ground truth ``Q`` and aligned prediction ``P``.

    Parameters
    ----------
    pred_c2w, gt_c2w : array [T, 4, 4]
        Camera-to-world poses, ``T >= 2``.

    Returns
    -------
    trans : float
        RMSE of ``|t(E_i)|`` (metres).
    rot_deg : float
        RMSE of the rotation angle of ``E_i`` (degrees).
    """
    pred, gt = _trajectories(pred_c2w, gt_c2w)
    aligned = align_trajectory(pred, gt)
    rel_gt = _se3_inv(gt[:-1]) @ gt[1:]
    rel_pred = _se3_inv(aligned[:-1]) @ aligned[1:]
    err = _se3_inv(rel_gt) @ rel_pred
    trans = np.linalg.norm(err[:, :3, 3], axis=1)
    angle = np.degrees(rotation_angle(err[:, :3, :3]))
    return float(np.sqrt(np.mean(trans**2))), float(np.sqrt(np.mean(angle**2)))


def pose_metrics(pred_c2w, gt_c2w) -> dict:
    """ATE, RPE_trans and RPE_rot of one sequence as a dict with keys ``ate, rpe_trans, rpe_rot``."""
    trans, rot = rpe(pred_c2w, gt_c2w)
    return {"ate": ate(pred_c2w, gt_c2w), "rpe_trans": trans, "rpe_rot": rot}


def average_pose_metrics(rows: list[dict]) -> dict:
    """Dataset score: the plain mean over sequences of ``ate, rpe_trans, rpe_rot``."""
    if not rows:
        raise ValueError("rows must hold at least one sequence's metrics")
    return {key: float(np.mean([row[key] for row in rows])) for key in ("ate", "rpe_trans", "rpe_rot")}
