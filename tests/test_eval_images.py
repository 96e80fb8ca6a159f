"""Image conventions (a) and (b): sizes, and intrinsics that agree with where the pixels actually went."""

from __future__ import annotations

import numpy as np
import pytest

from tests._optional import require

require("cv2", what="opencv (cv2)")

from fvkv.eval.images import (  # noqa: E402
    crop_resize_recon,
    read_depth_png,
    read_rgb,
    resize_video,
    to_tensor,
    video_size,
)

K_7SCENES = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1]])


def index_depth(height: int, width: int) -> np.ndarray:
    """A depth map whose value names its pixel: 1 + v * width + u (exact in float32 at these sizes)."""
    return (1 + np.arange(height * width, dtype=np.float32)).reshape(height, width)


def source_pixels(depth_out: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    idx = depth_out.astype(np.int64) - 1
    return idx % width, idx // width  # u, v of the source pixel each output pixel took


@pytest.mark.parametrize("K", [K_7SCENES, np.array([[554.26, 0, 330.0], [0, 554.26, 236.0], [0, 0, 1]])])
def test_convention_a_intrinsics_follow_the_pixels(K):
    height, width = 480, 640
    rgb = np.zeros((height, width, 3), np.uint8)
    rgb_out, depth_out, K_out = crop_resize_recon(rgb, index_depth(height, width), K)
    assert rgb_out.shape == (392, 518, 3) and depth_out.shape == (392, 518)
    # Nearest resampling: each output pixel holds one source pixel; the new intrinsics must map the
    # output pixel's ray onto that source pixel within half a (source) pixel, without systematic shift.
    u_src, v_src = source_pixels(depth_out, width)
    v_out, u_out = np.mgrid[0:392, 0:518]
    u_pred = (u_out - K_out[0, 2]) / K_out[0, 0] * K[0, 0] + K[0, 2]
    v_pred = (v_out - K_out[1, 2]) / K_out[1, 1] * K[1, 1] + K[1, 2]
    err_u, err_v = u_pred - u_src, v_pred - v_src
    assert np.abs(err_u).max() <= 0.5 + 1e-6 and np.abs(err_v).max() <= 0.5 + 1e-6
    assert abs(err_u.mean()) < 0.05 and abs(err_v.mean()) < 0.05


def test_convention_a_for_640x480_centred_principal_point():
    _, _, K_out = crop_resize_recon(np.zeros((480, 640, 3), np.uint8), None, K_7SCENES)
    # No principal-point crop; cover-resize to 523x392 (factor 392/480), then 2 columns off each side.
    sx, sy = 523 / 640, 392 / 480
    np.testing.assert_allclose(K_out[0, 0], 525 * sx)
    np.testing.assert_allclose(K_out[1, 1], 525 * sy)
    np.testing.assert_allclose(K_out[0, 2], (320 + 0.5) * sx - 0.5 - 2)
    np.testing.assert_allclose(K_out[1, 2], (240 + 0.5) * sy - 0.5)


@pytest.mark.parametrize("rounding, height", [("round", 392), ("floor", 378)])
def test_convention_b_sizes_and_intrinsics(rounding, height):
    assert video_size(480, 640, rounding=rounding) == (518, height)
    rgb = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    out, K_out = resize_video(rgb, K_7SCENES, rounding=rounding)
    assert out.shape == (height, 518, 3) and out.dtype == np.uint8
    sx, sy = 518 / 640, height / 480
    np.testing.assert_allclose(K_out, [[525 * sx, 0, 320.5 * sx - 0.5], [0, 525 * sy, 240.5 * sy - 0.5], [0, 0, 1]])
    with pytest.raises(ValueError, match="rounding"):
        video_size(480, 640, rounding="ceil")


def test_depth_png_decoding(tmp_path):
    import cv2

    raw = np.array([[0, 1, 500, 10000, 10001, 65535]], dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    depth = read_depth_png(tmp_path / "d.png", 1000.0, min_depth=1e-3, max_depth=10.0, invalid_raw=(0, 65535))
    np.testing.assert_allclose(depth, [[0, 0.001, 0.5, 10.0, 0, 0]], rtol=1e-6)
    bonn = read_depth_png(tmp_path / "d.png", 5000.0)
    np.testing.assert_allclose(bonn, [[0, 0.0002, 0.1, 2.0, 2.0002, 13.107]], rtol=1e-6)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        read_depth_png(tmp_path / "missing.png", 1000.0)


def test_rgb_reading_is_rgb_and_tensor_in_unit_range(tmp_path):
    import cv2

    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 255  # pure red
    cv2.imwrite(str(tmp_path / "i.png"), rgb[..., ::-1])
    back = read_rgb(tmp_path / "i.png")
    np.testing.assert_array_equal(back, rgb)
    t = to_tensor(back)
    assert tuple(t.shape) == (3, 4, 5) and float(t[0].min()) == 1.0 and float(t[1:].max()) == 0.0
    with pytest.raises(FileNotFoundError, match="nope.png"):
        read_rgb(tmp_path / "nope.png")
