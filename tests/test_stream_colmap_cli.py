"""``fvkv stream INPUT --export colmap``: the run as a COLMAP scene, and ``--memory`` picking the capacity."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

import fvkv.integrations.streamvggt as adapter
from fvkv.cli import main
from fvkv.eval.pose import quat_to_rotmat
from tests._cli import assert_user_error, write_test_checkpoint
from tests.colmap_files import read_model
from tests.fake_streamvggt import FakeStreamVGGT
from tests.streams import write_image_folder


@pytest.fixture
def setup(tmp_path, monkeypatch):
    torch.manual_seed(0)
    monkeypatch.setattr(adapter, "load_streamvggt", lambda checkpoint, device: FakeStreamVGGT().eval())
    ckpt = write_test_checkpoint(tmp_path / "model.pt")
    folder = write_image_folder(tmp_path / "frames", 6)
    return tmp_path, ckpt, folder


def _argv(ckpt, out, *inputs):
    # The top 1% of each frame's points: a cloud the tests' reader (plain Python) reads back in a moment.
    argv = ["stream", *map(str, inputs), "--checkpoint", str(ckpt), "--out", str(out), "--device", "cpu"]
    return [*argv, "--cloud-quantile", "0.99"]


def test_export_colmap_writes_the_scene_of_every_frame(setup, capsys):
    tmp_path, ckpt, folder = setup
    out = tmp_path / "out"
    argv = [*_argv(ckpt, out, folder), "--mid-capacity", "2", "--stride", "2", "--cloud-every", "1"]
    assert main([*argv, "--no-progress", "--export", "glb,colmap"]) == 0
    assert "points.glb, colmap/" in capsys.readouterr().out
    names = ["00.png", "02.png", "04.png"]  # the input's file names, after the stride
    assert sorted(p.name for p in (out / "colmap" / "images").iterdir()) == names
    with Image.open(out / "colmap" / "images" / "02.png") as img:
        assert img.size == (518, 392)  # the frame as the model saw it: the cameras' size
    sparse = out / "colmap" / "sparse" / "0"
    files = sorted(f"{stem}.{ext}" for stem in ("cameras", "images", "points3D") for ext in ("txt", "bin"))
    assert sorted(p.name for p in sparse.iterdir()) == files
    cameras, images, points = read_model(sparse, "bin")
    assert read_model(sparse, "txt") == (cameras, images, points)
    assert [images[i][3] for i in (1, 2, 3)] == names
    assert {c[:3] for c in cameras.values()} == {("PINHOLE", 518, 392)}
    # the poses are the stream's: the trajectory file's camera centres
    tum = np.loadtxt(out / "poses_tum.txt")
    for i, (qvec, tvec, *_) in images.items():
        rot = quat_to_rotmat(np.r_[qvec[1:], qvec[0]])
        np.testing.assert_allclose(-rot.T @ np.array(tvec), tum[i - 1, 1:4], atol=1e-5)
    ply_points = (out / "points.ply").read_bytes().split(b"element vertex ")[1].split(b"\n")[0]
    assert len(points) == int(ply_points) > 0  # the cloud of points.ply, every point tracked to its pixel
    assert all(len(track) == 1 for *_, track in points.values())
    log = json.loads((out / "log.json").read_text())
    assert log["complete"] and "memory" not in log


def test_export_colmap_of_the_retained_frames(setup):
    tmp_path, ckpt, folder = setup
    out = tmp_path / "out"
    argv = [*_argv(ckpt, out, folder), "--mid-capacity", "2", "--cloud-every", "1", "--no-progress"]
    assert main([*argv, "--export", "colmap", "--colmap-frames", "retained"]) == 0
    _, images, points = read_model(out / "colmap" / "sparse" / "0", "txt")
    names = sorted(img[3] for img in images.values())
    assert len(names) == 3 and names[0] == "00.png"  # the first frame and the 2 mid-term frames
    assert sorted(p.name for p in (out / "colmap" / "images").iterdir()) == names
    tracked = sum(bool(track) for *_, track in points.values())
    assert 0 < tracked < len(points)  # the other frames' points stay, untracked


def test_export_colmap_with_lanes_writes_one_scene_per_input_named_by_index_where_no_folder_names_it(setup):
    tmp_path, ckpt, folder = setup
    image = folder / "03.png"  # an image input: no folder to take names from
    out = tmp_path / "out"
    argv = [*_argv(ckpt, out, folder, image), "--mid-capacity", "2", "--no-progress", "--export", "colmap"]
    assert main(argv) == 0
    _, images, _ = read_model(out / "frames" / "colmap" / "sparse" / "0", "bin")
    assert [images[i][3] for i in sorted(images)] == [f"{i:02d}.png" for i in range(6)]
    _, images, _ = read_model(out / "03" / "colmap" / "sparse" / "0", "bin")
    assert [img[3] for img in images.values()] == ["000000.png"]
    assert (out / "03" / "colmap" / "images" / "000000.png").is_file()
    assert main([*argv, "--overwrite"]) == 0  # --overwrite knows the colmap folder as the run's own


def test_export_options_are_checked(setup, capsys):
    tmp_path, ckpt, folder = setup
    out = tmp_path / "out"
    assert main([*_argv(ckpt, out, folder), "--export", "glb,obj"]) == 2
    assert "invalid choice: 'obj'" in capsys.readouterr().err
    assert_user_error(
        capsys, [*_argv(ckpt, out, folder), "--colmap-frames", "retained"], "--colmap-frames applies to --export colmap"
    )
    assert_user_error(
        capsys,
        [*_argv(ckpt, out, folder, folder), "--export", "colmap", "--colmap-frames", "retained"],
        "--colmap-frames retained reads the memory of one stream",
    )
    assert not out.exists()


def test_memory_picks_the_capacity_and_says_so(setup, capsys):
    tmp_path, ckpt, folder = setup
    model = FakeStreamVGGT()
    from fvkv.memory import format_bytes, plan_memory

    expected = plan_memory("328MB", model, image_hw=(392, 518), dtype=torch.float32, num_anchors=1)
    assert expected.fits and 1 < expected.retention.mid_capacity < 6  # below the 6 frames: the budget decides
    out = tmp_path / "out"
    assert main([*_argv(ckpt, out, folder), "--memory", "328MB", "--anchors", "1", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    said = f"fvkv stream: memory {format_bytes(expected.budget)}: picked M={expected.retention.mid_capacity} with 1 "
    assert said + "anchor(s)" in printed
    log = json.loads((out / "log.json").read_text())
    assert log["retention"]["mid_capacity"] == expected.retention.mid_capacity
    assert log["retention"]["num_anchors"] == 1
    assert log["cache"]["mid_capacity"] == expected.retention.mid_capacity
    assert log["memory"] == {**expected.parts(), "fits": True}
    assert log["cache_bytes"] == expected.pool


def test_memory_beyond_the_stream_keeps_every_frame_and_no_more(setup, capsys):
    tmp_path, ckpt, folder = setup
    out = tmp_path / "out"
    assert main([*_argv(ckpt, out, folder), "--memory", "8GiB", "--max-frames", "5", "--no-progress"]) == 0
    assert "picked M=5 (the stream's length; the budget fits M=" in capsys.readouterr().out
    assert json.loads((out / "log.json").read_text())["retention"]["mid_capacity"] == 5


def test_memory_too_small_for_the_model_warns_before_the_stream_and_runs_with_the_smallest(setup, capsys):
    tmp_path, ckpt, folder = setup
    out = tmp_path / "out"
    assert main([*_argv(ckpt, out, folder), "--memory", "100KB", "--no-progress"]) == 0
    captured = capsys.readouterr()
    (warning,) = [line for line in captured.err.splitlines() if "warning" in line]
    assert "--memory" not in warning and "cannot fit the model at all" in warning and "M=1 anyway" in warning
    assert json.loads((out / "log.json").read_text())["memory"]["fits"] is False


def test_memory_conflicts_and_bad_sizes_are_named(setup, capsys):
    tmp_path, ckpt, folder = setup
    argv = _argv(ckpt, tmp_path / "out", folder)
    line = assert_user_error(capsys, [*argv, "--memory", "8GiB", "--mid-capacity", "4"], "--mid-capacity")
    assert "--memory" in line
    assert_user_error(capsys, [*argv, "--memory", "8 gigs"], "argument --memory: the budget must be a size")
    assert_user_error(capsys, [*argv, "--memory", "0"], "the budget must be at least 1 byte")
