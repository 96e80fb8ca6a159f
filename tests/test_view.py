"""The live view without a browser: the update queue, the slow-viewer guarantee, tiers, the point budget."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

import fvkv.integrations.streamvggt as adapter
from fvkv._spec import Tier
from fvkv.eval.pose import pose_enc_to_c2w
from fvkv.view import FrameUpdate, PointReservoir, UpdateQueue, Viewer, ViewState, make_update, retained_frames
from fvkv.view.state import TIER_COLORS
from fvkv.view.stream import view_stream
from tests.fake_streamvggt import FakeStreamVGGT


def _update(frame: int, n: int = 100, retained=None) -> FrameUpdate:
    c2w = np.eye(4)
    c2w[0, 3] = 0.1 * frame
    rng = np.random.default_rng(frame)
    return FrameUpdate(
        frame=frame,
        c2w=c2w,
        K=np.array([[50.0, 0, 28], [0, 50.0, 14], [0, 0, 1]]),
        image_hw=(28, 56),
        points=rng.normal(size=(n, 3)).astype(np.float32) + [0, 0, 2],
        colors=np.full((n, 3), 200, np.uint8),
        conf_rank=np.linspace(0, 1, n, dtype=np.float32),
        retained=retained,
    )


class RecordingScene:
    """A drawing backend that records what it was asked to draw, optionally slowly."""

    def __init__(self, delay: float = 0.0):
        self.delay = delay
        self.drawn: list[dict] = []
        self.threads = set()

    def draw(self, state, confidence, stats):
        self.threads.add(threading.current_thread().name)
        time.sleep(self.delay)
        pts, _ = state.cloud.visible(confidence)
        self.drawn.append({"frame": state.latest.frame, "points": len(pts), "memory": state.retained_markdown()})


def test_update_queue_drops_the_oldest_and_counts():
    q = UpdateQueue(maxsize=2)
    assert q.put(1) and q.put(2)
    assert not q.put(3)  # full: 1 is dropped for 3
    assert q.take(timeout=0) == [2, 3]
    assert (q.put_count, q.taken, q.dropped) == (3, 2, 1)
    lost = []
    slot = UpdateQueue(maxsize=1, on_drop=lost.append)  # a latest-value slot
    for i in range(5):
        slot.put(i)
    assert slot.take(timeout=0) == [4] and slot.dropped == 4 and lost == [0, 1, 2, 3]
    assert slot.take(timeout=0.01) == []
    slot.close()
    with pytest.raises(RuntimeError, match="closed"):
        slot.put(9)
    with pytest.raises(ValueError, match="maxsize must be >= 1"):
        UpdateQueue(0)


def test_a_slow_viewer_does_not_slow_the_stream():
    scene = RecordingScene(delay=0.05)
    viewer = Viewer(scene=scene, queue_size=2, min_interval=0.0)
    try:
        start = time.perf_counter()
        for i in range(60):
            viewer.submit(_update(i))
        produced = time.perf_counter() - start
        # 60 draws would take >= 3 s; the producer is done long before the first few are.
        assert produced < 0.5, produced
        assert viewer.flush(timeout=10)
    finally:
        viewer.close()
    stats = viewer.stats()
    assert stats["submitted"] == 60 and stats["dropped"] > 0
    assert stats["dropped"] + stats["applied"] == 60  # every update is either dropped unseen or folded in
    assert stats["draws"] == len(scene.drawn) < 60
    assert scene.drawn[-1]["frame"] == 59  # the newest frame is the one left on screen
    assert sorted(viewer.state.cameras) == list(range(60))  # a dropped update loses its points, not its camera
    np.testing.assert_allclose(viewer.state.trajectory()[:, 0], 0.1 * np.arange(60))  # in frame order
    assert viewer.state.cloud.seen == 100 * stats["applied"]
    assert scene.threads == {"fvkv-viewer"}


def test_flush_waits_for_updates_the_worker_took_but_has_not_folded_in():
    scene = RecordingScene()
    viewer = Viewer(scene=scene, queue_size=8, min_interval=0.0)
    apply = viewer.state.apply

    def slow_apply(update):  # a long fold: the queue is empty while the worker is still at it
        time.sleep(0.1)
        apply(update)

    viewer.state.apply = slow_apply
    try:
        for i in range(3):
            viewer.submit(_update(i))
        assert viewer.flush(timeout=10)
        assert viewer.state.updates == 3 and scene.drawn[-1]["frame"] == 2
    finally:
        viewer.close()


def test_pause_folds_updates_in_without_drawing_and_resume_redraws():
    scene = RecordingScene()
    with Viewer(scene=scene, min_interval=0.0) as viewer:
        viewer.submit(_update(0))
        assert viewer.flush()
        viewer.set_paused(True)
        for i in range(1, 4):
            viewer.submit(_update(i))
        assert viewer.flush()
        assert len(scene.drawn) == 1 and viewer.state.latest.frame == 3
        viewer.set_paused(False)
        assert viewer.flush()
        assert scene.drawn[-1]["frame"] == 3
        viewer.set_confidence(0.9)  # the slider: fewer points drawn, redraw without a new frame
        assert viewer.flush() and _wait(lambda: scene.drawn[-1]["points"] < scene.drawn[-2]["points"])
        with pytest.raises(ValueError, match="confidence must be a quantile"):
            viewer.set_confidence(1.5)
        with pytest.raises(TypeError, match="update must be a FrameUpdate"):
            viewer.submit({"frame": 0})
    assert viewer.confidence == 0.9


def _wait(cond, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


def test_point_budget_is_a_uniform_sample_of_the_stream():
    res = PointReservoir(capacity=2000, seed=1)
    pts = np.zeros((500, 3), np.float32)
    for frame in range(40):
        res.add(pts + frame, np.zeros((500, 3), np.uint8), np.full(500, frame / 40, np.float32), frame)
    assert len(res) == 2000 and res.seen == 20_000
    per_frame = np.bincount(res.frames, minlength=40)
    # 50 expected per frame (binomial sd ~7): early frames are not over-kept, late ones not under-kept
    assert per_frame.min() > 20 and per_frame.max() < 85
    assert np.all(res.points[:, 0] == res.frames)  # points stay with their frame
    shown, _ = res.visible(0.5)
    assert len(shown) == int((res.conf_rank >= 0.5).sum()) < 2000
    with pytest.raises(ValueError, match="colors must be"):
        res.add(pts, np.zeros((3, 3), np.uint8), np.zeros(500, np.float32), 0)


def test_tiers_colour_retained_frames_and_fade_evicted_ones():
    state = ViewState(max_points=1000, max_frustums=6)
    retained = {0: Tier.FIRST, 4: Tier.ANCHOR, 8: Tier.MID, 9: Tier.MID}
    for i in range(10):
        state.apply(_update(i, retained=retained if i == 9 else {0: Tier.FIRST, i: Tier.MID}))
    assert state.role(0) == "first" and state.role(4) == "anchor" and state.role(8) == "mid"
    assert state.role(9) == "current" and state.role(5) == "evicted"
    drawn = state.frustums()
    assert len(drawn) <= 6 and {0, 4, 8, 9} <= set(drawn)  # every retained frame and the current one
    assert {r for f, r in drawn.items() if f not in retained} == {"evicted"}
    assert len({TIER_COLORS[r] for r in ("first", "anchor", "mid", "current", "evicted")}) == 5
    md = state.retained_markdown()
    assert "first: 0" in md and "anchors: 4" in md and "mid-term: 8, 9" in md and "evicted: 6 frames" in md


def _fake_result(frame: int, h: int = 28, w: int = 42) -> dict:
    torch.manual_seed(frame)
    pts = torch.randn(1, h, w, 3)
    pts[0, 0, 0] = float("nan")  # a non-finite point is never drawn
    return {
        "frame": frame,
        "pose_enc": torch.tensor([[0.1 * frame, 0, 0, 0, 0, 0, 1, 1.0, 1.2]]),
        "world_points": pts,
        "world_points_conf": torch.rand(1, h, w) + 1,
        "depth": torch.rand(1, h, w) + 1,
    }


def test_make_update_subsamples_on_the_device_and_decodes_the_pose():
    result = _fake_result(3)
    image = torch.rand(3, 28, 42)
    up = make_update(result, image, points_per_frame=300)
    assert 0 < len(up.points) <= 300 and np.isfinite(up.points).all()
    assert up.colors.shape == (len(up.points), 3) and up.colors.dtype == np.uint8
    assert np.isclose(up.conf_rank.min(), 0) and np.isclose(up.conf_rank.max(), 1)
    c2w, K = pose_enc_to_c2w(result["pose_enc"].numpy(), (28, 42))
    np.testing.assert_allclose(up.c2w, c2w[0])
    np.testing.assert_allclose(up.K, K[0])
    assert up.image.shape == (28, 42, 3) and up.depth.shape == (28, 42) and up.retained is None
    no_image = make_update({k: v for k, v in result.items() if k != "world_points"}, points_per_frame=300)
    assert len(no_image.points) > 0 and no_image.colors.shape == (len(no_image.points), 3)  # unprojected depth
    with pytest.raises(ValueError, match="'frame' and 'pose_enc'"):
        make_update({"frame": 0})


def test_view_stream_shows_what_the_cache_holds():
    torch.manual_seed(0)
    model = FakeStreamVGGT().eval()
    handle = adapter.apply_fvkv_to_streamvggt(model, mid_capacity=3, num_anchors=1)
    scene = RecordingScene()
    try:
        with Viewer(scene=scene, min_interval=0.0) as viewer:
            results = list(
                view_stream(model, torch.rand(9, 3, 28, 42), viewer=viewer, outputs=("depth",), progress=False)
            )
            assert viewer.flush()
        assert [r["frame"] for r in results] == list(range(9)) and set(results[0]) == {"frame", "cache_bytes", "depth"}
        layer = handle.cache.cfg.num_layers - 1
        held = retained_frames(handle.cache)
        tiers = handle.cache.tiers(layer)
        assert sorted(held) == sorted(torch.cat([tiers[k][0] for k in ("first", "anchors", "mid")]).tolist())
        assert {f for f, t in held.items() if t == Tier.FIRST} == set(tiers["first"][0].tolist())
        assert viewer.state.retained == held and scene.drawn[-1]["frame"] == 8
        assert f"mid-term: {', '.join(map(str, tiers['mid'][0].tolist()))}" in scene.drawn[-1]["memory"]
    finally:
        adapter.revert_fvkv(model)


def test_synthetic_stream_sees_its_scene_and_every_tier():
    from fvkv.view.demo import synthetic_updates

    updates = list(synthetic_updates(12, hw=(48, 64), points_per_frame=500))
    assert [u.frame for u in updates] == list(range(12))
    for u in updates:
        cam = (u.points - u.c2w[:3, 3]) @ u.c2w[:3, :3]  # world -> camera
        uv = cam @ u.K.T
        uv = uv[:, :2] / uv[:, 2:]
        assert len(u.points) == 500 and (cam[:, 2] > 0).all()  # every point in front of its camera
        assert ((uv >= 0) & (uv <= [64, 48])).all()  # and inside its image
        assert u.image.shape == (48, 64, 3) and np.isfinite(u.depth).all()
    assert set(updates[-1].retained.values()) == {Tier.FIRST, Tier.ANCHOR, Tier.MID}


def test_view_options_fail_clearly_without_the_extra(monkeypatch, tmp_path):
    import argparse
    import sys

    from fvkv.view.cli import StreamView, add_view_arguments

    parser = argparse.ArgumentParser()
    add_view_arguments(parser)
    args = parser.parse_args([])
    quiet = StreamView.from_args(args)  # neither --view nor --export glb: nothing to open or import
    assert quiet.viewer is None and quiet.stats() is None
    assert (
        quiet.finish(tmp_path, np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.eye(4)[None], np.eye(3), (4, 4)) == []
    )
    monkeypatch.setitem(sys.modules, "viser", None)
    monkeypatch.setitem(sys.modules, "trimesh", None)
    with pytest.raises(SystemExit, match=r"viser \(the fvkv\[view\] extra\) is not installed"):
        StreamView.from_args(parser.parse_args(["--view"]))
    with pytest.raises(SystemExit, match=r"trimesh \(the fvkv\[view\] extra\) is not installed"):
        StreamView.from_args(parser.parse_args(["--export", "glb"]))
    with pytest.raises(SystemExit, match="--view-points must be >= 1"):
        StreamView.from_args(parser.parse_args(["--view", "--view-points", "0"]))
