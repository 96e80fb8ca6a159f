"""`fvkv stream` end to end on a folder of images, with the protocol-faithful test model standing in."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch

import fvkv.integrations.streamvggt as adapter
from fvkv.cli import main
from fvkv.eval.pose import rotmat_to_quat_xyzw
from tests._cli import assert_user_error, write_test_checkpoint
from tests.fake_streamvggt import FakeStreamVGGT
from tests.streams import write_image_folder


@pytest.fixture
def folder(tmp_path):
    return write_image_folder(tmp_path / "frames", 6)


def test_stream_cli_writes_every_output(tmp_path, folder, monkeypatch):
    torch.manual_seed(0)
    monkeypatch.setattr(adapter, "load_streamvggt", lambda checkpoint, device: FakeStreamVGGT().eval())
    ckpt = tmp_path / "model.pt"
    write_test_checkpoint(ckpt)
    out = tmp_path / "out"
    assert (
        main(
            [
                "stream",
                str(folder),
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
            ]
        )
        == 0
    )
    assert len(list((out / "depth").glob("*.npy"))) == 6 and len(list((out / "conf").glob("*.npy"))) == 6
    assert np.load(out / "depth" / "000005.npy").shape == (392, 518)
    lines = (out / "poses_tum.txt").read_text().splitlines()
    assert len(lines) == 6 and all(len(line.split()) == 8 for line in lines)
    q = np.array([[float(x) for x in line.split()[4:]] for line in lines])
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5)
    assert (out / "points.ply").read_bytes().startswith(b"ply")
    log = json.loads((out / "log.json").read_text())
    assert log["frames"] == 6 and len(log["per_frame"]) == 6
    assert len({r["cache_bytes"] for r in log["per_frame"]}) == 1


def test_stream_cli_names_what_is_missing(tmp_path, folder, monkeypatch, capsys):
    assert_user_error(
        capsys,
        ["stream", str(folder), "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o")],
        "checkpoint not found",
    )
    ckpt = tmp_path / "model.pt"
    write_test_checkpoint(ckpt)  # a readable checkpoint: StreamVGGT is imported after the file is read
    monkeypatch.setitem(sys.modules, "streamvggt.models.streamvggt", None)
    assert_user_error(
        capsys,
        ["stream", str(folder), "--checkpoint", str(ckpt), "--out", str(tmp_path / "o"), "--device", "cpu"],
        "StreamVGGT is not installed",
    )


def test_rotmat_to_quat_round_trip():
    from fvkv.eval.pose import quat_to_rotmat

    rng = np.random.default_rng(1)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    R = np.stack([quat_to_rotmat(x) for x in q])
    np.testing.assert_allclose(rotmat_to_quat_xyzw(R), q, atol=1e-9)
