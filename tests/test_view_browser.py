"""The live view as a user sees it: a stream through the viser page, looked at in headless Chromium.

Skips (with the reason) when viser or Chromium is absent; tests/test_view.py covers the same machinery
without either.
"""

from __future__ import annotations

import re
import socket

import numpy as np
import pytest
import torch

import fvkv.integrations.streamvggt as adapter
from fvkv.view import Viewer, view_stream
from fvkv.view.browser import capture, find_chromium
from tests._optional import require
from tests.fake_streamvggt import FakeStreamVGGT

require("viser", "view")
if find_chromium() is None:
    pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium)", allow_module_level=True)

SIZE = (1200, 800)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _magenta(img: np.ndarray) -> np.ndarray:
    """Pixels of magenta hue (red and blue well above green), however light: new objects fade in."""
    r, g, b = (img[..., c].astype(int) for c in range(3))
    return (r - g > 60) & (b - g > 60)


def _canvas(shot: np.ndarray) -> np.ndarray:
    """The 3D canvas of a screenshot: it spans the window; the panel sits at the right, a notice at the top left."""
    canvas = shot[:, : int(0.7 * SIZE[0])].copy()
    canvas[:170, :330] = 255
    return canvas


def test_page_draws_the_cloud_and_lists_the_frames_the_memory_holds(tmp_path):
    from PIL import Image

    from fvkv.view.viser_scene import ViserScene

    torch.manual_seed(0)
    model = FakeStreamVGGT().eval()
    handle = adapter.apply_fvkv_to_streamvggt(model, mid_capacity=3)
    frames = torch.zeros(10, 3, 56, 84)
    frames[:, 0] = frames[:, 2] = 1.0  # magenta frames: magenta points, a colour nothing else on the page has
    # No image inside the current frustum: the magenta on the canvas is then the cloud's alone.
    scene = ViserScene(port=_free_port(), frustum_image=False)
    try:
        with Viewer(scene=scene, confidence=0.0, min_interval=0.0) as viewer:
            for _ in view_stream(model, frames, viewer=viewer, outputs=(), progress=False):
                pass
            assert viewer.flush()
            # One browser run for screenshot and DOM, polled in real time until the panel (sent over the page's
            # websocket) has rendered and the canvas has drawn the cloud; a loaded machine takes long for both.
            dom = capture(
                viewer.url,
                tmp_path / "view.png",
                size=SIZE,
                timeout=90.0,
                until=lambda d: "first:" in d and "evicted:" in d,
                until_image=lambda p: _magenta(_canvas(np.asarray(Image.open(p).convert("RGB")))).sum() > 200,
            )
            shot = np.asarray(Image.open(tmp_path / "view.png").convert("RGB"))
            stats = viewer.stats()
        tiers = handle.cache.tiers(handle.cache.cfg.num_layers - 1)
    finally:
        adapter.revert_fvkv(model)
    assert stats["submitted"] == 10 and stats["errors"] == 0
    canvas = _canvas(shot)
    assert _magenta(canvas).sum() > 200, "no points drawn on the 3D canvas"
    assert (canvas < 250).any(-1).sum() > _magenta(canvas).sum()  # frustums and trajectory drawn too

    def listed(label):
        m = re.search(rf"{label}: ([^<]*)", dom)
        assert m, f"the retained-frames panel has no '{label}' line"
        return [] if m.group(1) == "none" else [int(x) for x in m.group(1).split(",")]

    assert listed("first") == tiers["first"][0].tolist() == [0]
    assert listed("anchors") == tiers["anchors"][0].tolist()
    assert listed("mid-term") == tiers["mid"][0].tolist() and len(tiers["mid"][0]) == 3
    assert re.search(r"evicted: 6 frames", dom)
    assert "confidence" in dom and "Pause" in dom


def test_capture_returns_the_page_as_it_is_at_the_deadline_and_reports_a_browser_that_exits(monkeypatch, tmp_path):
    from PIL import Image

    page = "data:text/html,<p>loading</p>"
    seen = []
    dom = capture(page, tmp_path / "shot.png", size=(320, 200), timeout=3.0, until=lambda d: seen.append(d) or False)
    assert seen and dom == seen[-1]  # never ready: the last DOM comes back for the caller to judge, and a screenshot
    assert Image.open(tmp_path / "shot.png").size == (320, 200)
    for bad in ({"timeout": 0}, {"poll_s": -1}, {"size": (0, 10)}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            capture(page, tmp_path / "bad.png", **bad)
    monkeypatch.setenv("FVKV_CHROMIUM", "false")  # a "browser" that exits at once
    with pytest.raises(RuntimeError, match="chromium exited"):
        capture(page, tmp_path / "none.png", timeout=30.0)
