"""A pose encoding with a field of view of 0 (a random-weights camera head's ReLU) decodes to finite intrinsics."""

from __future__ import annotations

import warnings

import numpy as np

from fvkv.eval.pose import FOV_MIN, pose_enc_to_c2w


def test_zero_and_straight_fov_give_finite_intrinsics_without_a_warning():
    enc = np.zeros((3, 9))
    enc[:, 6] = 1.0  # identity quaternion (xyzw)
    enc[1, 7:] = 0.9  # a plain camera
    enc[2, 7:] = np.pi  # a field of view of 180 degrees: tan is infinite there too
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "divide by zero encountered in divide"
        c2w, K = pose_enc_to_c2w(enc, (56, 70))
    assert np.isfinite(K).all() and np.isfinite(c2w).all() and (K[:, 0, 0] > 0).all()
    np.testing.assert_allclose(K[0, 0, 0], 35 / np.tan(FOV_MIN / 2))
    np.testing.assert_allclose(K[1, 0, 0], 35 / np.tan(0.45))  # inside (0, pi): unchanged


def test_the_glb_export_takes_the_cameras_of_a_zero_fov():
    import pytest

    pytest.importorskip("trimesh")
    from fvkv.view.export import frustum_segments

    enc = np.zeros((2, 9))
    enc[:, 6] = 1.0
    c2w, K = pose_enc_to_c2w(enc, (56, 70))
    assert np.isfinite(frustum_segments(c2w, K, (56, 70), 0.1)).all()
