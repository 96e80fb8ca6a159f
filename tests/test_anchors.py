"""The anchor tier's measurements (sharpness vs OpenCV, pose signature) and its promotion rules."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fvkv import FrameKVCache, FrameKVConfig, FrameStats
from fvkv.anchors import laplacian_variance, pose_signature


def _scene(size=(48, 64), seed=0) -> np.ndarray:
    """A real-looking RGB image: smooth shading, a checkerboard patch, edges and texture, float32 [0, 1]."""
    rng = np.random.default_rng(seed)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    shade = 0.3 + 0.4 * (xx / w) * (yy / h)
    checker = (((xx // 6) + (yy // 6)) % 2).astype(np.float32)
    img = np.stack([shade, shade * 0.8, shade * 0.6], axis=-1)
    img[8:32, 10:40] = 0.2 + 0.6 * checker[8:32, 10:40, None]
    img[:, 50:52] = 1.0
    img += 0.02 * rng.normal(size=img.shape).astype(np.float32)
    return np.clip(img, 0, 1).astype(np.float32)


def test_laplacian_variance_matches_opencv_on_sharp_and_blurred_images():
    cv2 = pytest.importorskip("cv2", reason="opencv (the fvkv[eval] extra) is needed for this cross-check")
    sharp = _scene()
    blurred = cv2.GaussianBlur(sharp, (7, 7), 2.0)
    values = []
    for img in (sharp, blurred):
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        want = float(cv2.Laplacian(gray, cv2.CV_32F).var())  # ksize=1, BORDER_DEFAULT = reflect-101
        got = laplacian_variance(torch.from_numpy(img).permute(2, 0, 1)[None]).item()
        assert got == pytest.approx(want, rel=1e-4)
        values.append(got)
    assert values[0] > 5 * values[1]  # the measurement separates sharp from blurred


def test_laplacian_variance_grayscale_input_and_constant_image():
    gray = torch.rand(2, 1, 9, 11)
    rgb = gray.expand(2, 3, 9, 11)
    torch.testing.assert_close(laplacian_variance(gray), laplacian_variance(rgb), rtol=1e-5, atol=1e-7)
    assert laplacian_variance(torch.full((1, 3, 5, 5), 0.5)).item() == pytest.approx(0.0, abs=1e-10)


def test_pose_signature_uses_translation_and_quaternion():
    pose = torch.tensor([[3.0, 0.0, 4.0, 0.0, 0.0, 0.0, 0.0, 1.2, 1.3]])
    sig = pose_signature(pose)
    torch.testing.assert_close(sig, torch.tensor([[0.6, 0.0, 0.8, 0.0, 0.0, 0.0, 0.0]]))


def _stats(conf: float, sharp: bool, pose: list[float]) -> FrameStats:
    img = torch.from_numpy(_scene(size=(16, 16))).permute(2, 0, 1)[None]
    if not sharp:
        img = torch.full_like(img, 0.5)
    return FrameStats(confidence=torch.full((1, 4, 4), conf), image=img, pose_enc=torch.tensor([pose + [1.0, 1.0]]))


def _stream(cfg_opts, frames):
    cfg = FrameKVConfig(
        num_layers=2, num_heads=1, head_dim=4, tokens_per_frame=2, dtype=torch.float32, mid_capacity=2, **cfg_opts
    )
    cache = FrameKVCache(cfg)
    for stats in frames:
        for l in range(2):
            k = torch.randn(1, 1, 2, 4)
            cache.update(k, k, l)
        cache.end_frame(stats)
    return cache


def _pose(i):
    """A camera circling the origin: every frame differs in direction from the others."""
    return [2.0 * float(np.cos(i)), 2.0 * float(np.sin(i)), 0.0, 0.0, 0.0, 0.0, 1.0]


def test_promotion_needs_gap_reliability_and_novelty():
    opts = dict(num_anchors=2, anchor_gap=3, tau_conf=0.5, tau_novel=0.01, anchor_window=4)
    # alternate a poor frame (low confidence, flat image) and a good one so min-max has a range
    frames = [_stats(1.0 + 2 * (t % 2), bool(t % 2), _pose(t)) for t in range(12)]
    cache = _stream(opts, frames)
    anchors = cache.tiers(0)["anchors"][0].tolist()
    # good frames are odd; gap 3 from frame 0 -> 3, then 7 (6 is poor), then 11 (FIFO drops 3)
    assert anchors == [7, 11]
    assert cache.tiers(1)["anchors"][0].tolist() == anchors  # the same frames in every layer
    assert cache.tiers(0)["first"][0].tolist() == [0]


def test_no_promotion_without_novelty():
    opts = dict(num_anchors=2, anchor_gap=1, tau_conf=0.0, tau_novel=0.5, anchor_window=4)
    frames = [_stats(1.0 + t % 2, True, _pose(0)) for t in range(10)]  # the camera never moves
    cache = _stream(opts, frames)
    assert cache.tiers(0)["anchors"][0].tolist() == []


def test_no_promotion_without_stats():
    opts = dict(num_anchors=2, anchor_gap=1, tau_conf=0.0, tau_novel=0.0)
    cache = _stream(opts, [None] * 10)
    assert cache.tiers(0)["anchors"][0].tolist() == []
    assert not cache.is_full  # the anchor slots stay empty, so warm-up masking goes on
    assert cache.attn_mask() is not None
