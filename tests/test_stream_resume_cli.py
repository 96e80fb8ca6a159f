"""``fvkv stream --checkpoint-every K`` and ``--resume DIR``: a run that crashed or was interrupted goes on, and the
completed folder equals an uninterrupted run's, file for file (fp32 on the CPU; ``log.json`` without its timings).

On the CPU with the protocol-faithful test model standing in for StreamVGGT (as tests/test_stream_cli.py);
``tests/test_streamvggt_real.py`` runs the same through ``--random-weights --model-size tiny``.
"""

from __future__ import annotations

import json
import signal
from pathlib import Path

import pytest
import torch

import fvkv.diagnostics.stand_ins as stand_ins
import fvkv.integrations.frames as frames_module
import fvkv.integrations.streamvggt as adapter
from fvkv.cli import main
from fvkv.cli import stream as stream_cli
from tests._cli import assert_user_error, write_test_checkpoint
from tests.fake_streamvggt import FakeStreamVGGT
from tests.streams import write_image_folder

FRAMES = 9
# Anchors promoted every other frame: the tier fills and cycles, the bank (M = 2) evicts from frame 4 on.
RETENTION = ["--mid-capacity", "2", "--anchors", "1", "--anchor-gap", "2", "--tau-conf", "0", "--tau-novel", "0"]


@pytest.fixture
def setup(tmp_path, monkeypatch):
    def loader(checkpoint, device):
        torch.manual_seed(0)
        return FakeStreamVGGT().eval()

    monkeypatch.setattr(adapter, "load_streamvggt", loader)
    # Frames read 98 pixels wide instead of 518 (the same pipeline, a tenth of the tokens): a CPU run in seconds.
    monkeypatch.setattr(frames_module, "TARGET_WIDTH", 98)
    folder = write_image_folder(tmp_path / "frames", FRAMES, size=(28, 42))
    ckpt = write_test_checkpoint(tmp_path / "model.pt")
    return folder, ckpt


def _argv(folder, ckpt, *extra) -> list[str]:
    return [
        "stream",
        str(folder),
        "--checkpoint",
        str(ckpt),
        *RETENTION,
        "--device",
        "cpu",
        "--cloud-every",
        "2",
        "--no-progress",
        *extra,
    ]


def _crash_at(monkeypatch, frame: int, error: BaseException | None = None):
    """The run fails while writing ``frame`` (``error``: a crash; None: a Ctrl-C, held until the frame is done)."""
    add = stream_cli.SourceWriter.add

    def failing(self, r, *args, **kwargs):
        if r["frame"] == frame:
            if error is None:
                signal.raise_signal(signal.SIGINT)
            else:
                raise error
        return add(self, r, *args, **kwargs)

    monkeypatch.setattr(stream_cli.SourceWriter, "add", failing)


def _files(folder) -> dict:
    return {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*")) if p.is_file()}


def _log_without_timings(path) -> dict:
    log = json.loads(path.read_text())
    log.pop("resumed_at", None)
    for row in log["per_frame"]:
        row.pop("ms")
    return log


def _assert_same_folder(got, want, frames: int = FRAMES) -> None:
    a, b = _files(got), _files(want)
    assert sorted(a) == sorted(b)
    assert len([name for name in a if name.startswith("depth/")]) == frames
    for name in a:
        if name == "log.json":
            assert _log_without_timings(a[name]) == _log_without_timings(b[name])
        else:
            assert a[name].read_bytes() == b[name].read_bytes(), name


def test_a_crashed_run_resumes_and_its_folder_equals_an_uninterrupted_run(setup, tmp_path, monkeypatch, capsys):
    folder, ckpt = setup
    whole = tmp_path / "whole"
    assert main(_argv(folder, ckpt, "--out", str(whole))) == 0
    assert not (whole / "resume").exists()  # a complete run keeps no checkpoint

    cut = tmp_path / "cut"
    with monkeypatch.context() as m:
        _crash_at(m, 7, RuntimeError("disk on fire"))
        assert main(_argv(folder, ckpt, "--out", str(cut), "--checkpoint-every", "3")) == 2
    log = json.loads((cut / "log.json").read_text())
    assert log["complete"] is False and log["frames"] == 7
    state = torch.load(cut / "resume" / "state.pt", weights_only=True)
    assert state["frames"] == 6  # the last checkpoint: frames 6 (written) and 7 (failed) run again
    capsys.readouterr()
    assert main(_argv(folder, ckpt, "--resume", str(cut))) == 0
    assert json.loads((cut / "log.json").read_text())["resumed_at"] == [6]
    _assert_same_folder(cut, whole)


def test_a_ctrl_c_checkpoints_the_frame_in_flight_and_the_run_resumes(setup, tmp_path, monkeypatch):
    folder, ckpt = setup
    whole = tmp_path / "whole"
    assert main(_argv(folder, ckpt, "--out", str(whole))) == 0
    cut = tmp_path / "cut"
    with monkeypatch.context() as m:
        _crash_at(m, 4)  # a Ctrl-C while frame 4 is written: held until the frame is done, then checkpointed
        assert main(_argv(folder, ckpt, "--out", str(cut), "--checkpoint-every", "100")) == 130
    log = json.loads((cut / "log.json").read_text())
    assert log["status"] == "interrupted" and log["frames"] == 5
    assert torch.load(cut / "resume" / "state.pt", weights_only=True)["frames"] == 5
    assert main(_argv(folder, ckpt, "--resume", str(cut))) == 0
    _assert_same_folder(cut, whole)


def test_resume_refuses_what_it_cannot_go_on_with(setup, tmp_path, monkeypatch, capsys):
    folder, ckpt = setup
    done = tmp_path / "done"
    assert main(_argv(folder, ckpt, "--out", str(done), "--checkpoint-every", "2")) == 0
    assert_user_error(capsys, _argv(folder, ckpt, "--resume", str(done)), "the run there is complete .9 frames.")
    assert_user_error(capsys, _argv(folder, ckpt, "--resume", str(tmp_path / "none")), "holds no fvkv stream run")

    bare = tmp_path / "bare"  # crashed without --checkpoint-every
    with monkeypatch.context() as m:
        _crash_at(m, 3, RuntimeError("crash"))
        main(_argv(folder, ckpt, "--out", str(bare)))
    assert_user_error(capsys, _argv(folder, ckpt, "--resume", str(bare)), "has no checkpoint")

    cut = tmp_path / "cut"
    with monkeypatch.context() as m:
        _crash_at(m, 5, RuntimeError("crash"))
        main(_argv(folder, ckpt, "--out", str(cut), "--checkpoint-every", "2"))
    before = _files(cut)
    snapshot = {name: p.read_bytes() for name, p in before.items()}
    other = write_image_folder(tmp_path / "other", FRAMES, size=(28, 42), seed=3)
    line = assert_user_error(capsys, _argv(other, ckpt, "--resume", str(cut)), "another input or other options")
    assert "input" in line
    argv = _argv(folder, ckpt, "--resume", str(cut))
    argv[argv.index("--mid-capacity") + 1] = "3"
    assert_user_error(capsys, argv, r"other options \(retention")
    assert_user_error(capsys, _argv(folder, ckpt, "--resume", str(cut), "--stride", "2"), "stride")
    assert_user_error(capsys, _argv(folder, ckpt, "--resume", str(cut), "--overwrite"), "drop --overwrite")
    assert_user_error(capsys, _argv(folder, ckpt, "--resume", str(cut), "--out", str(tmp_path / "x")), "drop --out")
    assert_user_error(capsys, _argv(folder, ckpt, "--resume", str(cut), "--lanes", "2"), "one INPUT")
    assert_user_error(capsys, _argv(folder, ckpt, "--resume", str(cut), "--export", "colmap"), "--export colmap")
    assert_user_error(
        capsys,
        _argv(folder, ckpt, "--checkpoint-every", "2", "--lanes", "2", "--out", str(tmp_path / "l")),
        "one INPUT",
    )
    assert {name: p.read_bytes() for name, p in _files(cut).items()} == snapshot  # refusals touch nothing
    assert main(_argv(folder, ckpt, "--resume", str(cut))) == 0  # the right command still resumes it


def test_overwrite_replaces_a_run_with_its_checkpoint(setup, tmp_path, monkeypatch):
    folder, ckpt = setup
    cut = tmp_path / "cut"
    with monkeypatch.context() as m:
        _crash_at(m, 5, RuntimeError("crash"))
        main(_argv(folder, ckpt, "--out", str(cut), "--checkpoint-every", "2"))
    assert (cut / "resume" / "state.pt").is_file()
    assert main(_argv(folder, ckpt, "--out", str(cut), "--overwrite")) == 0  # the checkpoint folder is the run's
    assert not (cut / "resume").exists()


def _synthetic_pan_resumes(tmp_path: Path, monkeypatch) -> None:
    """``--random-weights --model-size tiny`` without INPUT (the synthetic pan): crash at frame 5, resume, compare."""
    flags = ["stream", "--random-weights", "--model-size", "tiny", "--device", "cpu", "--no-progress",
             "--max-frames", "8", "--cloud-every", "3", *RETENTION]  # fmt: skip
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert main([*flags, "--out", str(whole)]) == 0
    with monkeypatch.context() as m:
        _crash_at(m, 5, RuntimeError("crash"))
        assert main([*flags, "--out", str(cut), "--checkpoint-every", "2"]) == 2
    assert main([*flags, "--resume", str(cut)]) == 0
    assert json.loads((cut / "log.json").read_text())["resumed_at"] == [4]
    _assert_same_folder(cut, whole, frames=8)


def test_the_synthetic_pan_resumes_with_the_stand_in(tmp_path, monkeypatch):
    # CPU sibling of the test below: the protocol test model in place of StreamVGGT's tiny build.
    def tiny(size, device="cpu", seed=0):
        torch.manual_seed(seed)
        return FakeStreamVGGT().eval()

    monkeypatch.setattr(stand_ins, "random_streamvggt", tiny)
    monkeypatch.setattr(stream_cli, "_check_random_weights", lambda: None)
    _synthetic_pan_resumes(tmp_path, monkeypatch)


def test_random_weights_tiny_with_streamvggts_classes_resumes(tmp_path, monkeypatch):
    try:
        import streamvggt.models.aggregator  # noqa: F401
    except ImportError:
        pytest.skip("StreamVGGT's source is not importable (put its src/ on PYTHONPATH); the CPU sibling above runs")
    _synthetic_pan_resumes(tmp_path, monkeypatch)
