"""`fvkv stream a b c --lanes 2`: one folder per input, equal to one-input runs; sharded over 2 gloo ranks."""

from __future__ import annotations

import json
import os
import socket

import numpy as np
import pytest
import torch

import fvkv.integrations.streamvggt as adapter
from fvkv.cli import main
from fvkv.cli.stream import folder_names
from tests._cli import assert_user_error, write_test_checkpoint
from tests.fake_streamvggt import FakeStreamVGGT
from tests.streams import write_image_folder

LENGTHS = {"a": 4, "b": 2, "c": 3}


def _fake_loader(checkpoint, device):
    torch.manual_seed(0)  # the same weights in every process and every call
    return FakeStreamVGGT().eval()


@pytest.fixture
def inputs(tmp_path):
    folders = [write_image_folder(tmp_path / name, n, seed=i) for i, (name, n) in enumerate(LENGTHS.items())]
    ckpt = tmp_path / "model.pt"
    write_test_checkpoint(ckpt)
    return folders, ckpt


def _argv(inputs, ckpt, out, *extra):
    return [
        "stream",
        *map(str, inputs),
        "--checkpoint",
        str(ckpt),
        "--out",
        str(out),
        "--mid-capacity",
        "2",
        "--device",
        "cpu",
        "--cloud-every",
        "2",
        "--no-progress",
        *extra,
    ]


def _assert_same_outputs(got, ref, frames):
    for i in range(frames):
        for kind in ("depth", "conf"):
            np.testing.assert_allclose(
                np.load(got / kind / f"{i:06d}.npy"), np.load(ref / kind / f"{i:06d}.npy"), rtol=1e-5, atol=1e-5
            )
    a = np.loadtxt(got / "poses_tum.txt")
    b = np.loadtxt(ref / "poses_tum.txt")
    np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
    assert (got / "points.ply").read_bytes().startswith(b"ply")
    log = json.loads((got / "log.json").read_text())
    assert log["frames"] == frames and len(log["per_frame"]) == frames
    assert log["cache_bytes"] == json.loads((ref / "log.json").read_text())["cache_bytes"]


def test_lanes_write_one_folder_per_input_equal_to_one_input_runs(tmp_path, inputs, monkeypatch, capsys):
    monkeypatch.setattr(adapter, "load_streamvggt", _fake_loader)
    folders, ckpt = inputs
    assert main(_argv(folders, ckpt, tmp_path / "many", "--lanes", "2")) == 0
    printed = capsys.readouterr().out
    assert "9 frames" in printed and "frames/s over all lanes (2 lane(s) x 1 process(es))" in printed
    summary = json.loads((tmp_path / "many" / "summary.json").read_text())
    assert summary["frames"] == LENGTHS and summary["total_frames"] == 9 and summary["frames_per_s"] > 0
    for folder in folders:
        one = tmp_path / f"one-{folder.name}"
        assert main(_argv([folder], ckpt, one)) == 0  # today's one-input run: files straight into --out
        assert not (one / folder.name).exists()
        _assert_same_outputs(tmp_path / "many" / folder.name, one, LENGTHS[folder.name])


def test_inputs_of_different_frame_sizes_run_in_groups(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(adapter, "load_streamvggt", _fake_loader)
    wide = write_image_folder(tmp_path / "wide", 2, size=(30, 40))
    tall = write_image_folder(tmp_path / "tall", 1, size=(40, 30), seed=1)
    wide2 = write_image_folder(tmp_path / "wide2", 1, size=(30, 40), seed=2)
    ckpt = tmp_path / "model.pt"
    write_test_checkpoint(ckpt)
    assert main(_argv([wide, tall, wide2], ckpt, tmp_path / "o", "--lanes", "2")) == 0
    assert "4 frames" in capsys.readouterr().out
    heights = {
        name: np.load(tmp_path / "o" / name / "depth" / "000000.npy").shape for name in ("wide", "tall", "wide2")
    }
    assert heights["wide"] == heights["wide2"] == (392, 518) and heights["tall"][1] == 518 and heights["tall"][0] > 392
    assert len(list((tmp_path / "o" / "wide" / "depth").glob("*.npy"))) == 2


def test_lane_options_are_checked(tmp_path, inputs, capsys):
    folders, ckpt = inputs
    assert_user_error(capsys, _argv(folders, ckpt, tmp_path / "o", "--lanes", "0"), "--lanes: must be >= 1")


def test_folder_names_are_unique(tmp_path):
    (tmp_path / "x.y").mkdir()
    names = folder_names([tmp_path / "a.mp4", tmp_path / "b" / "a.mp4", tmp_path / "x.y", tmp_path / "c.mp4"])
    assert names == ["a-0", "a-1", "x.y", "c"]


def _shard_worker(rank, world, port, argv):
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank)
    )
    adapter.load_streamvggt = _fake_loader  # a fresh process: stand the test model in here
    torch.set_num_threads(1)  # two processes on a small CI machine
    assert main(argv) == 0


def test_inputs_are_sharded_over_two_gloo_ranks(tmp_path, inputs, monkeypatch):
    import torch.multiprocessing as mp

    monkeypatch.setattr(adapter, "load_streamvggt", _fake_loader)
    folders, ckpt = inputs
    assert main(_argv(folders, ckpt, tmp_path / "one", "--lanes", "2", "--max-frames", "2")) == 0
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    argv = _argv(folders, ckpt, tmp_path / "two", "--lanes", "2", "--max-frames", "2")
    mp.spawn(_shard_worker, args=(2, port, argv), nprocs=2, join=True)
    summary = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["frames"] == {"a": 2, "b": 2, "c": 2}
    for folder in folders:  # rank 0 ran a and c, rank 1 ran b: the same files as one process
        _assert_same_outputs(tmp_path / "two" / folder.name, tmp_path / "one" / folder.name, 2)
    logs = {f.name: json.loads((tmp_path / "two" / f.name / "log.json").read_text()) for f in folders}
    assert {name: log["rank"] for name, log in logs.items()} == {"a": 0, "b": 1, "c": 0}


def test_source_writer_tells_a_view_of_every_frame_and_the_end(tmp_path):
    import argparse

    from fvkv.cli.stream import SourceWriter

    class Recording:
        def __init__(self):
            self.frames, self.finished = [], None

        def on_result(self, result, image):
            self.frames.append((result["frame"], tuple(image.shape)))

        def finish(self, out, points, colors, c2w, K, image_hw):
            self.finished = (out, points.shape[1], colors.dtype, c2w.shape, K.shape, image_hw)

        def stats(self):
            return {"submitted": len(self.frames)}

    args = argparse.Namespace(cloud_every=1, cloud_quantile=0.5, stride=1)
    view = Recording()
    writer = SourceWriter(tmp_path / "s", "s", args, view=view)
    pose = torch.tensor([[0.0, 0, 0, 0, 0, 0, 1, 1.0, 1.2]])
    for i in range(2):
        r = {"frame": i, "cache_bytes": 8, "depth": torch.ones(1, 4, 6), "depth_conf": torch.ones(1, 4, 6)}
        r |= {"world_points": torch.rand(1, 4, 6, 3), "world_points_conf": torch.rand(1, 4, 6), "pose_enc": pose}
        writer.add(r, torch.rand(3, 4, 6), 1.0, None)
    assert writer.finish({"lanes": 2}) == 2
    assert view.frames == [(0, (3, 4, 6)), (1, (3, 4, 6))]
    assert view.finished[0] == tmp_path / "s" and view.finished[1:] == (3, np.uint8, (2, 4, 4), (2, 3, 3), (4, 6))
    log = json.loads((tmp_path / "s" / "log.json").read_text())
    assert log["view"] == {"submitted": 2} and log["lanes"] == 2 and list(log)[-1] == "per_frame"
