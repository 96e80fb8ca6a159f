"""Live frame sources: camera indices and stream URLs through OpenCV, videos decoded lazily (OpenCV or PyAV)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from fvkv.integrations.frames import count_frames, iter_frames, live_source, parse_source
from tests._optional import require

cv2 = require("cv2", what="opencv (cv2)")


class FakeCapture:
    """Stands in for cv2.VideoCapture: ``frames`` BGR images whose value names their index; counts decoding."""

    opened: list = []

    def __init__(self, source, frames: int = 6, ok: bool = True):
        self.source, self.left, self.ok = source, frames, ok
        self.index = self.decoded = self.grabbed = 0
        self.released = False
        self.props = {}
        FakeCapture.opened.append(self)

    def isOpened(self):
        return self.ok

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def grab(self):
        if not self.left:
            return False
        self.left -= 1
        self.index += 1
        self.grabbed += 1
        return True

    def read(self):
        if not self.left:
            return False, None
        self.left -= 1
        self.decoded += 1
        img = np.full((28, 42, 3), self.index * 10, np.uint8)
        self.index += 1
        return True, img

    def release(self):
        self.released = True


@pytest.fixture
def capture(monkeypatch):
    FakeCapture.opened = []
    monkeypatch.setattr(cv2, "VideoCapture", FakeCapture)
    return FakeCapture


def test_live_source_tells_cameras_and_urls_from_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert live_source(0) == 0 and live_source("2") == 2 and live_source(Path("1")) == 1
    assert live_source("rtsp://cam.local:554/live") == "rtsp://cam.local:554/live"
    # pathlib folds '//', as argparse's type=Path does to a URL: the scheme's '//' is restored
    assert live_source(Path("rtsp://cam.local/live")) == "rtsp://cam.local/live"
    assert (
        live_source("clip.mp4") is None and live_source(Path("frames")) is None and live_source(torch.zeros(3)) is None
    )
    (tmp_path / "0").mkdir()  # an existing folder named like a camera is a folder
    assert live_source("0") is None and parse_source("0") == Path("0")
    assert parse_source("3") == 3 and parse_source("http://h/x.mjpg") == "http://h/x.mjpg"
    with pytest.raises(ValueError, match="camera index must be >= 0"):
        live_source(-1)


def test_camera_index_is_read_lazily_and_released(capture):
    frames = iter_frames("0", stride=2)
    first = next(frames)
    cam = capture.opened[0]
    assert cam.source == 0 and isinstance(cam.source, int)  # OpenCV opens a device for an int, not a file "0"
    assert cam.props.get(cv2.CAP_PROP_BUFFERSIZE) == 1
    assert cam.decoded == 1 and cam.grabbed == 0  # nothing read ahead
    second = next(frames)
    assert cam.decoded == 2 and cam.grabbed == 1  # the skipped frame is grabbed, not decoded
    assert first.shape == (3, 350, 518) and 0.0 <= first.min() <= first.max() <= 1.0
    assert second.mean() > first.mean()  # frame 2 (value 20) after frame 0 (value 0)
    frames.close()
    assert cam.released


def test_stream_url_ends_when_reads_fail_and_is_counted_unknown(capture):
    url = "rtsp://example.invalid/stream"
    got = list(iter_frames(url, max_frames=4))
    assert len(got) == 4 and capture.opened[0].source == url and capture.opened[0].released
    assert len(list(iter_frames(Path(url)))) == 6  # the stream ends after the fake's 6 frames
    assert count_frames(url) is None and count_frames("0", max_frames=5) == 5


def test_a_camera_that_does_not_open_is_named(monkeypatch):
    monkeypatch.setattr(cv2, "VideoCapture", lambda source: FakeCapture(source, ok=False))
    with pytest.raises(FileNotFoundError, match="could not open camera 3"):
        next(iter_frames(3))


def _write_video(path: Path, frames: int) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (56, 28))
    assert writer.isOpened()
    for i in range(frames):
        img = np.zeros((28, 56, 3), np.uint8)
        img[:, : 4 * (i + 1)] = 255  # a bar that grows: frame i is recognisable
        writer.write(img)
    writer.release()


def test_video_files_decode_lazily_with_opencv_and_pyav(tmp_path, monkeypatch):
    path = tmp_path / "clip.avi"
    _write_video(path, 7)
    via_cv2 = list(iter_frames(path, stride=3))
    assert len(via_cv2) == 3 and via_cv2[0].shape == (3, 252, 518)
    bars = [float(f.mean()) for f in via_cv2]
    assert bars == sorted(bars) and bars[0] < bars[-1]  # frames 0, 3, 6 in order
    # Lazily: the capture is opened at the first frame asked, not when iter_frames is called.
    opened = []
    real = cv2.VideoCapture
    monkeypatch.setattr(cv2, "VideoCapture", lambda s: opened.append(s) or real(s))
    frames = iter_frames(path)
    assert opened == []
    next(frames)
    assert opened == [str(path)]
    frames.close()
    monkeypatch.undo()
    av = require("av", what="PyAV")
    assert av is not None
    monkeypatch.setitem(sys.modules, "cv2", None)  # OpenCV absent: PyAV decodes
    import importlib.util

    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "cv2" else object())
    via_av = list(iter_frames(path, stride=3))
    assert len(via_av) == 3
    for a, b in zip(via_av, via_cv2):
        assert (a - b).abs().mean() < 0.02  # one MJPEG, two decoders
    with pytest.raises(FileNotFoundError, match="could not open video"):
        next(iter_frames(tmp_path / "missing.mp4"))
    with pytest.raises(ImportError, match="reading camera 0 needs opencv"):  # PyAV opens no camera index
        next(iter_frames(0))


def test_existing_file_errors_are_unchanged(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither a folder, an image nor a video"):
        next(iter_frames(tmp_path / "notes.txt"))
    with pytest.raises(FileNotFoundError, match="could not open video"):
        next(iter_frames(tmp_path / "missing.mp4"))
