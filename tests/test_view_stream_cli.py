"""``fvkv stream INPUT --view --export glb``: the live view and the GLB export from the command line."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest
import torch

import fvkv.integrations.streamvggt as adapter
from fvkv.cli import main
from tests._cli import assert_user_error, write_test_checkpoint
from tests._optional import require
from tests.fake_streamvggt import FakeStreamVGGT
from tests.streams import write_image_folder


@pytest.fixture
def run_stream(tmp_path, monkeypatch):
    torch.manual_seed(0)
    monkeypatch.setattr(adapter, "load_streamvggt", lambda checkpoint, device: FakeStreamVGGT().eval())
    ckpt = tmp_path / "model.pt"
    write_test_checkpoint(ckpt)
    folder = write_image_folder(tmp_path / "frames", 6)

    def run(*extra):
        out = tmp_path / "out"
        argv = ["stream", str(folder), "--checkpoint", str(ckpt), "--out", str(out), "--mid-capacity", "2"]
        return main([*argv, "--device", "cpu", "--cloud-every", "2", "--no-progress", *extra]), out

    return run


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_stream_view_serves_the_page_and_logs_the_view_counts(run_stream, capsys):
    require("viser", "view")
    port = _free_port()
    code, out = run_stream("--view", "--view-port", str(port), "--view-linger", "0")
    assert code == 0
    printed = capsys.readouterr().out
    assert f"live view at http://127.0.0.1:{port}" in printed
    log = json.loads((out / "log.json").read_text())
    view = log["view"]
    assert view["submitted"] == 6 and view["dropped"] + view["applied"] == 6 and view["errors"] == 0
    assert view["points"] > 0
    with socket.socket() as s:  # the page's server is stopped once the stream is written
        assert s.connect_ex(("127.0.0.1", port)) != 0


def test_stream_export_glb_writes_the_cloud_and_the_cameras(run_stream):
    trimesh = require("trimesh", "view")
    code, out = run_stream("--export", "glb")
    assert code == 0 and (out / "points.ply").is_file()
    scene = trimesh.load(out / "points.glb")
    cameras = sorted(name for name in scene.geometry if name.startswith("camera_"))
    assert len(cameras) == 6 and cameras[0] == "camera_000000_first"
    # the memory's last state names its frames: the first frame and the 2 mid-term frames
    assert sum(name.endswith("_mid") for name in cameras) == 2
    ply_points = len(np.asarray(scene.geometry["points"].vertices))
    assert ply_points > 0


def test_stream_view_options_are_checked(run_stream, capsys, tmp_path):
    folder = tmp_path / "frames"
    assert run_stream("--export", "obj")[0] == 2
    assert "invalid choice: 'obj'" in capsys.readouterr().err
    assert_user_error(
        capsys,
        ["stream", str(folder), "--checkpoint", str(tmp_path / "model.pt"), "--view", "--view-port", "0"],
        "--view-port must be in 1..65535",
    )
    assert_user_error(
        capsys,
        ["stream", str(folder), str(folder), "--checkpoint", str(tmp_path / "model.pt"), "--view", "--device", "cpu"],
        "--view shows one input",
    )


def test_stream_lanes_export_one_glb_per_input(tmp_path, monkeypatch):
    trimesh = require("trimesh", "view")
    torch.manual_seed(0)
    monkeypatch.setattr(adapter, "load_streamvggt", lambda checkpoint, device: FakeStreamVGGT().eval())
    ckpt = tmp_path / "model.pt"
    write_test_checkpoint(ckpt)
    a, b = write_image_folder(tmp_path / "a", 3), write_image_folder(tmp_path / "b", 4)
    out = tmp_path / "out"
    argv = ["stream", str(a), str(b), "--checkpoint", str(ckpt), "--out", str(out), "--mid-capacity", "2"]
    assert main([*argv, "--device", "cpu", "--cloud-every", "1", "--no-progress", "--export", "glb"]) == 0
    for name, frames in (("a", 3), ("b", 4)):
        scene = trimesh.load(out / name / "points.glb")
        assert sum(g.startswith("camera_") for g in scene.geometry) == frames
        assert "view" not in json.loads((out / name / "log.json").read_text())  # no live view with lanes
