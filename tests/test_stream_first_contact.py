"""`fvkv stream` as a newcomer meets it: checks before the model, one-line errors, whole files, a marker when a
run does not finish, a refused --out, failed inputs of a --lanes run, and --random-weights --model-size tiny.

On the CPU with the protocol-faithful test model standing in for StreamVGGT; the last test runs StreamVGGT's
own classes at the tiny size and skips, saying so, where its source is absent.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

import fvkv.diagnostics.stand_ins as stand_ins
import fvkv.integrations.streamvggt as adapter
from fvkv.cli import main
from tests._cli import assert_user_error, write_test_checkpoint
from tests.fake_streamvggt import FakeStreamVGGT
from tests.streams import write_image_folder


@pytest.fixture
def built(monkeypatch):
    """The devices the test model was built on (``meta``: the checkpoint check; else the run)."""
    calls = []

    def loader(checkpoint, device):
        calls.append(str(device))
        torch.manual_seed(0)
        return FakeStreamVGGT().eval()

    monkeypatch.setattr(adapter, "load_streamvggt", loader)
    return calls


@pytest.fixture
def ckpt(tmp_path):
    return write_test_checkpoint(tmp_path / "model.pt")


def _argv(inputs, ckpt, out, *extra):
    return ["stream", *map(str, inputs), "--checkpoint", str(ckpt), "--out", str(out), "--mid-capacity", "2"] + [
        "--device",
        "cpu",
        "--cloud-every",
        "2",
        "--no-progress",
        *extra,
    ]


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])  # the header reads, the pixels do not


def _log(folder):
    return json.loads((folder / "log.json").read_text())


# --------------------------------------------------------------------------------------- checks before the model
def test_a_missing_input_is_not_found_before_the_model_and_nothing_is_made(tmp_path, ckpt, built, capsys):
    out = tmp_path / "out"
    assert_user_error(capsys, _argv([tmp_path / "none.mp4"], ckpt, out), r"input not found: .*none\.mp4")
    assert built == [] and not out.exists()


def test_a_video_that_does_not_decode_says_so(tmp_path, ckpt, built, capsys):
    pytest.importorskip("cv2")
    bad = tmp_path / "clip.mp4"
    bad.write_bytes(b"not a video at all")
    assert_user_error(capsys, _argv([bad], ckpt, tmp_path / "out"), r"could not decode video .*clip\.mp4")
    assert built == []


def test_a_folder_of_mixed_sizes_is_refused_before_the_model(tmp_path, ckpt, built, capsys):
    folder = write_image_folder(tmp_path / "frames", 3)
    from PIL import Image

    Image.new("RGB", (40, 60)).save(folder / "09.png")
    line = assert_user_error(capsys, _argv([folder], ckpt, tmp_path / "out"), r"differ in size: 00\.png .*09\.png")
    assert "518x392" in line and built == []


def test_a_text_checkpoint_and_another_models_are_one_short_line(tmp_path, built, capsys):
    folder = write_image_folder(tmp_path / "frames", 2)
    text = tmp_path / "notes.pth"
    text.write_text("hello\n")
    line = assert_user_error(capsys, _argv([folder], text, tmp_path / "out"), r"notes\.pth cannot be read as a torch")
    assert ": 101" not in line and built == []
    other = tmp_path / "other.pth"
    torch.save({f"encoder.layer{i}.weight": torch.zeros(2) for i in range(2000)}, other)
    line = assert_user_error(capsys, _argv([folder], other, tmp_path / "out"), r"other\.pth shares no weight name")
    assert len(line) < 500 and built == ["meta"]  # names and shapes only: the model itself was never built


def test_a_checkpoint_of_the_model_is_checked_on_the_meta_device_then_loaded(tmp_path, ckpt, built):
    folder = write_image_folder(tmp_path / "frames", 2)
    assert main(_argv([folder], ckpt, tmp_path / "out")) == 0
    assert built == ["meta", "cpu"]


@pytest.mark.parametrize("where", ["file", "under-file"])
def test_an_out_that_cannot_be_a_folder_is_refused_first(tmp_path, ckpt, built, capsys, where):
    folder = write_image_folder(tmp_path / "frames", 2)
    afile = tmp_path / "afile"
    afile.write_text("x")
    out = afile if where == "file" else afile / "sub"
    assert_user_error(capsys, _argv([folder], ckpt, out), "is a file")
    assert built == []


def test_model_flags_are_checked(tmp_path, ckpt, capsys):
    folder = write_image_folder(tmp_path / "frames", 2)
    assert_user_error(
        capsys, ["stream", str(folder), "--out", str(tmp_path / "o")], "--checkpoint PATH .*--random-weights"
    )
    assert_user_error(capsys, _argv([folder], ckpt, tmp_path / "o", "--model-size", "tiny"), "applies to --random-w")
    assert_user_error(capsys, _argv([], ckpt, tmp_path / "o"), "give an INPUT")


# ----------------------------------------------------------------------------------------------- --out and files
def test_a_second_run_into_the_same_out_is_refused_unless_overwrite(tmp_path, ckpt, built, capsys):
    out = tmp_path / "out"
    assert main(_argv([write_image_folder(tmp_path / "six", 6)], ckpt, out)) == 0
    one = write_image_folder(tmp_path / "one", 1)
    assert_user_error(capsys, _argv([one], ckpt, out), r"holds an earlier run .*--overwrite")
    assert len(list((out / "depth").iterdir())) == 6 and _log(out)["frames"] == 6  # unchanged
    assert main(_argv([one], ckpt, out, "--overwrite")) == 0
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["000000.npy"]
    assert _log(out)["frames"] == 1 and _log(out)["complete"] is True


def test_overwrite_refuses_a_folder_that_holds_more_than_a_run(tmp_path, ckpt, built, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "thesis.tex").write_text("mine")
    assert_user_error(capsys, _argv([write_image_folder(tmp_path / "f", 1)], ckpt, out, "--overwrite"), "thesis.tex")
    assert (out / "thesis.tex").read_text() == "mine"


def test_a_corrupt_frame_leaves_a_marker_and_no_empty_folder(tmp_path, ckpt, built, capsys):
    folder = write_image_folder(tmp_path / "frames", 5)
    _truncate(folder / "02.png")
    out = tmp_path / "out"
    assert_user_error(capsys, _argv([folder], ckpt, out), r"could not read frame 2 of .*frames \(02\.png\)")
    log = _log(out)
    assert log["complete"] is False and log["status"] == "failed" and log["frames"] == 2
    assert "02.png" in log["error"]
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["000000.npy", "000001.npy"]
    assert len((out / "poses_tum.txt").read_text().splitlines()) == 2  # the frames it wrote
    assert not [p for p in out.rglob(".*")]  # no temporary file left


def test_a_first_frame_that_fails_leaves_only_the_marker(tmp_path, ckpt, built, capsys):
    folder = write_image_folder(tmp_path / "frames", 3)
    _truncate(folder / "00.png")
    out = tmp_path / "out"
    # The first image is decoded before the model, so its failure is a first-contact error: nothing is made.
    assert_user_error(capsys, _argv([folder], ckpt, out), r"could not decode image .*00\.png")
    assert not out.exists()


def test_an_interrupted_run_into_a_finished_one_does_not_look_complete(tmp_path, ckpt, built, monkeypatch, capsys):
    from fvkv.cli.stream import SourceWriter

    out = tmp_path / "out"
    assert main(_argv([write_image_folder(tmp_path / "a", 4)], ckpt, out)) == 0
    add = SourceWriter.add

    def interrupted(self, r, *rest):
        if r["frame"] == 1:
            raise KeyboardInterrupt
        return add(self, r, *rest)

    monkeypatch.setattr(SourceWriter, "add", interrupted)
    assert main(_argv([write_image_folder(tmp_path / "b", 4, seed=3)], ckpt, out, "--overwrite")) == 130
    log = _log(out)
    assert (log["complete"], log["status"], log["frames"]) == (False, "interrupted", 1)
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["000000.npy"]  # none of the first run's


def test_a_killed_run_leaves_a_marker_with_the_frames_so_far(tmp_path, ckpt, built, monkeypatch):
    import fvkv.cli.stream as cli

    monkeypatch.setattr(cli, "MARKER_EVERY_S", 0.0)
    add = cli.SourceWriter.add
    monkeypatch.setattr(cli.SourceWriter, "fail", lambda self, error, info=None: None)  # killed: no last word

    def killed(self, r, *rest):
        if r["frame"] == 3:
            raise SystemError("killed")
        return add(self, r, *rest)

    monkeypatch.setattr(cli.SourceWriter, "add", killed)
    out = tmp_path / "out"
    with pytest.raises(SystemError):
        main(_argv([write_image_folder(tmp_path / "a", 5)], ckpt, out))
    assert (_log(out)["complete"], _log(out)["status"], _log(out)["frames"]) == (False, "running", 3)


# ------------------------------------------------------------------------------------------------ progress bar
def test_the_bar_has_a_total_and_errors_get_their_own_line(tmp_path, ckpt, built, capsys):
    folder = write_image_folder(tmp_path / "frames", 4)
    _truncate(folder / "03.png")
    argv = [a for a in _argv([folder], ckpt, tmp_path / "out") if a != "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "/4 [" in err  # the total: a folder's length is known
    last = err.rstrip("\n").split("\n")[-1]
    assert last.startswith("fvkv stream: error: could not read frame 3") and "frame/s" not in last


def test_max_frames_gives_a_video_a_total(tmp_path, ckpt, built, capsys):
    from fvkv.cli.stream import _length

    class Args:
        stride, max_frames = 1, 7

    assert _length(tmp_path / "clip.mp4", Args()) == 7


# ------------------------------------------------------------------------------------------------------- lanes
def test_lanes_finish_the_other_inputs_and_name_the_failed_one(tmp_path, ckpt, built, capsys):
    a = write_image_folder(tmp_path / "a", 4)
    b = write_image_folder(tmp_path / "b", 5, seed=1)
    c = write_image_folder(tmp_path / "c", 3, seed=2)
    _truncate(b / "02.png")
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(_argv([a, b, c], ckpt, out, "--lanes", "2")) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "1 of 3 inputs failed" in err[0] and "b (could not read frame 2" in err[0]
    assert _log(out / "a")["complete"] and _log(out / "c")["complete"]
    assert (_log(out / "a")["frames"], _log(out / "c")["frames"]) == (4, 3)
    bad = _log(out / "b")
    assert (bad["complete"], bad["status"], bad["frames"]) == (False, "failed", 2)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and list(summary["failed"]) == ["b"] and summary["frames"] == {"a": 4, "c": 3}


def test_lanes_refuse_an_out_with_an_earlier_run(tmp_path, ckpt, built, capsys):
    a, b = write_image_folder(tmp_path / "a", 2), write_image_folder(tmp_path / "b", 2, seed=1)
    out = tmp_path / "out"
    assert main(_argv([a, b], ckpt, out, "--lanes", "2")) == 0
    assert_user_error(capsys, _argv([a, b], ckpt, out, "--lanes", "2"), "holds an earlier run")
    assert main(_argv([a], ckpt, out, "--lanes", "2", "--overwrite")) == 0
    assert sorted(p.name for p in out.iterdir()) == ["a", "summary.json"]


# --------------------------------------------------------------------------------------------- random weights
def test_random_weights_tiny_runs_the_pipeline_without_a_checkpoint(tmp_path, monkeypatch):
    sizes = []

    def tiny(size, device="cpu", seed=0):
        sizes.append(size)
        torch.manual_seed(seed)
        return FakeStreamVGGT().eval()

    monkeypatch.setattr(stand_ins, "random_streamvggt", tiny)
    monkeypatch.setattr("fvkv.cli.stream._check_random_weights", lambda: None)  # the stand-in needs no streamvggt
    out = tmp_path / "out"
    flags = ["--random-weights", "--model-size", "tiny", "--device", "cpu", "--no-progress", "--mid-capacity", "2"]
    assert main(["stream", *flags, "--max-frames", "3", "--out", str(out)]) == 0  # no INPUT: a synthetic pan
    assert sizes == ["tiny"] and _log(out)["frames"] == 3 and _log(out)["input"].startswith("synthetic pan")
    assert np.load(out / "depth" / "000000.npy").shape == (56, 70)  # the tiny model's frame size
    folder = write_image_folder(tmp_path / "frames", 2, size=(300, 400))
    assert main(["stream", str(folder), *flags, "--out", str(tmp_path / "o2")]) == 0
    assert np.load(tmp_path / "o2" / "depth" / "000001.npy").shape == (56, 70)  # a real folder, resized


def test_random_weights_tiny_with_streamvggts_classes_exports_and_lanes(tmp_path, recwarn):
    pytest.importorskip("trimesh")
    try:
        import streamvggt.models.aggregator  # noqa: F401
    except ImportError:
        pytest.skip("StreamVGGT's source is not importable (put its src/ on PYTHONPATH); the CPU sibling above runs")
    import warnings

    a = write_image_folder(tmp_path / "a", 2, size=(60, 80))
    b = write_image_folder(tmp_path / "b", 3, size=(90, 120), seed=1)
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # the pose decoding's divide by zero of a 0 fov
        argv = ["stream", str(a), str(b), "--random-weights", "--model-size", "tiny", "--lanes", "2"]
        assert main([*argv, "--max-frames", "2", "--export", "glb", "--out", str(out), "--no-progress"]) == 0
    for name in ("a", "b"):
        assert _log(out / name)["complete"] and (out / name / "points.glb").stat().st_size > 0
