"""The viser page's widgets and panel, without a browser (skips without viser)."""

from __future__ import annotations

import socket
import time

from fvkv._spec import Tier
from fvkv.view import Viewer
from tests._optional import require
from tests.test_view import _update

require("viser", "view")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_pause_button_and_slider_drive_the_viewer_and_the_panel_follows_the_memory():
    from fvkv.view.viser_scene import ViserScene

    port = _free_port()
    scene = ViserScene(port=port)
    with Viewer(scene=scene, min_interval=0.0, confidence=0.3) as viewer:
        assert viewer.url == f"http://127.0.0.1:{port}" and scene.slider.value == 0.3
        for i in range(5):
            viewer.submit(_update(i, retained={0: Tier.FIRST, 2: Tier.ANCHOR, i: Tier.MID}))
        assert viewer.flush()
        assert viewer.stats()["errors"] == 0 and viewer.stats()["draws"] >= 1
        assert scene.memory.content == viewer.state.retained_markdown()
        assert "anchors: 2" in scene.memory.content and "mid-term: 4" in scene.memory.content
        assert "frame **4**" in scene.status.content
        assert set(scene._frustums) == {0, 1, 2, 3, 4} and scene._frustums[4] == "current"
        for callback in scene.pause._impl.update_cb:  # what a click runs
            callback(None)
        assert viewer.paused and scene.pause.label == "Resume"
        scene.slider.value = 0.8  # a page's slider update reaches the viewer
        deadline = time.monotonic() + 5
        while viewer.confidence != 0.8 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert viewer.confidence == 0.8
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", port)) != 0  # closing the viewer stops the page's server
