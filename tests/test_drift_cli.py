"""`fvkv drift`: every file is written and parses back (simulated stream, the protocol test model, the real
StreamVGGT classes at a tiny size when they import), and every user error is one line on stderr, status 2."""

from __future__ import annotations

import csv
import importlib.util
import json
import math

import pytest
import torch

import fvkv.integrations.streamvggt as adapter
from fvkv.cli import build_parser, main
from fvkv.diagnostics import DRIFT_POLICIES
from fvkv.diagnostics.drift import ATTENTION_FIELDS, OUTPUT_FIELDS
from fvkv.policies import FRAME, TOKEN, policy_names
from tests.fake_streamvggt import FakeStreamVGGT
from tests.streams import write_image_folder

PNG = b"\x89PNG\r\n\x1a\n"
FRAMES, M, LAYERS = 20, 3, 2
SMALL = [
    "--frames",
    str(FRAMES),
    "--mid-capacity",
    str(M),
    "--layers",
    str(LAYERS),
    "--heads",
    "2",
    "--tokens",
    "8",
    "--head-dim",
    "8",
    "--places",
    "4",
    "--no-progress",
]


def _strict_json(path):
    def reject(constant):
        raise ValueError(f"{path} holds {constant}, which is not JSON")

    return json.loads(path.read_text(), parse_constant=reject)


def _csv(path):
    return list(csv.DictReader(path.open()))


def _check_common_files(out, variants, frames, layers, *, free_running):
    rows = _csv(out / "drift_attention.csv")
    assert list(rows[0]) == list(ATTENTION_FIELDS)
    assert len(rows) == frames * len(variants) * layers
    assert {(int(r["frame"]), r["variant"], int(r["layer"])) for r in rows} == {
        (t, v, l) for t in range(frames) for v in variants for l in range(layers)
    }
    for r in rows:
        tf, fr = float(r["teacher_forced"]), float(r["free_running"])
        assert 0.0 <= tf < 10.0
        assert math.isnan(fr) if (not free_running or r["policy"] == "token_diversity") else 0.0 <= fr < 10.0
    summary = _strict_json(out / "drift_summary.json")
    assert set(summary["variants"]) == set(variants) and summary["frames"] == frames
    assert sorted(summary["ranking"]) == sorted(variants)
    finals = [summary["variants"][v]["teacher_forced_final"] for v in summary["ranking"]]
    assert finals == sorted(finals)
    last = [r for r in rows if int(r["frame"]) == frames - 1]
    for v in variants:
        mean = sum(float(r["teacher_forced"]) for r in last if r["variant"] == v) / layers
        assert summary["variants"][v]["teacher_forced_final"] == pytest.approx(mean, rel=1e-4, abs=1e-9)
    assert summary["retention"][variants[0]]["mid_capacity"] >= 1
    text = (out / "drift_summary.txt").read_text()
    assert all(v in text for v in variants) and "ranked by the final teacher-forced error" in text
    for name in ("drift_attention.png", "drift_layers.png"):
        assert (out / name).read_bytes()[:8] == PNG, name
    return summary


def _exit_status(argv: list[str]) -> int:
    """``fvkv argv``'s exit status, whether the command returns it or raises ``SystemExit``."""
    try:
        return main(argv)
    except SystemExit as err:
        return err.code


def test_drift_simulated_writes_every_file_and_they_parse(tmp_path, capsys):
    out = tmp_path / "drift"
    assert main(["drift", *SMALL, "--out", str(out)]) == 0
    summary = _check_common_files(out, list(DRIFT_POLICIES), FRAMES, LAYERS, free_running=False)
    assert not (out / "drift_outputs.csv").exists() and summary["free_running"] is False
    assert summary["evicted"] is True and summary["steady_state_from_frame"] == M + 2
    printed = capsys.readouterr().out
    assert "fvkv drift: simulated camera route" in printed and "wrote " in printed


def test_drift_simulated_without_eviction_says_so(tmp_path, capsys):
    out = tmp_path / "short"
    assert main(["drift", *SMALL, "--frames", "4", "--out", str(out), "--no-plot"]) == 0
    summary = _strict_json(out / "drift_summary.json")
    assert summary["evicted"] is False
    assert all(m["teacher_forced_final"] <= 1e-5 for m in summary["variants"].values())
    assert "the stream ends before any cache evicts" in capsys.readouterr().out
    assert not (out / "drift_attention.png").exists()


def _check_streamvggt_outputs(out, variants, frames, layers):
    summary = _check_common_files(out, variants, frames, layers, free_running=True)
    rows = _csv(out / "drift_outputs.csv")
    assert list(rows[0]) == list(OUTPUT_FIELDS)
    free = [v for v in variants if v != "token_diversity"]
    assert {(int(r["frame"]), r["variant"]) for r in rows} == {(t, v) for t in range(frames) for v in free}
    for r in rows:
        assert float(r["depth_rel"]) >= 0 and float(r["points_rel"]) >= 0
        if int(r["frame"]) >= 1:
            assert float(r["ate"]) >= 0 or math.isnan(float(r["ate"]))
    assert (out / "drift_outputs.png").read_bytes()[:8] == PNG
    assert summary["free_running"] is True
    assert summary["variants"]["token_diversity"]["free_running_final"] is None
    return summary


def test_drift_on_the_streamvggt_layout_writes_every_file(tmp_path, monkeypatch):
    torch.manual_seed(0)
    model = FakeStreamVGGT().eval()
    monkeypatch.setattr(adapter, "load_streamvggt", lambda checkpoint, device: model)
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"stand-in")
    folder = write_image_folder(tmp_path / "frames", 7)
    out = tmp_path / "out"
    assert (
        main(
            [
                "drift",
                "--checkpoint",
                str(ckpt),
                "--input",
                str(folder),
                "--out",
                str(out),
                "--mid-capacity",
                "3",
                "--anchors-from-mid",
                "1",
                "--queries",
                "16",
                "--device",
                "cpu",
                "--no-progress",
            ]
        )
        == 0
    )
    variants = [v for p in policy_names(FRAME) for v in (p, p + "+anchors")] + list(policy_names(TOKEN))
    _check_streamvggt_outputs(out, variants, 7, len(model.aggregator.global_blocks))
    assert adapter.patched_handle(model) is None


@pytest.mark.skipif(
    importlib.util.find_spec("streamvggt") is None,
    reason="StreamVGGT is not importable (put github.com/wzzheng/StreamVGGT's src/ on PYTHONPATH); "
    "the protocol test model covers the same path above",
)
def test_drift_random_weights_tiny_streamvggt_on_cpu(tmp_path):
    out = tmp_path / "tiny"
    assert (
        main(
            [
                "drift",
                "--random-weights",
                "--model-size",
                "tiny",
                "--frames",
                "8",
                "--mid-capacity",
                "2",
                "--anchors-from-mid",
                "1",
                "--policies",
                "kcenter",
                "fifo",
                "token_diversity",
                "--out",
                str(out),
                "--device",
                "cpu",
                "--no-progress",
            ]
        )
        == 0
    )
    _check_streamvggt_outputs(out, ["kcenter", "kcenter+anchors", "fifo", "fifo+anchors", "token_diversity"], 8, 2)


def test_drift_help_documents_every_option():
    parser = build_parser()
    drift = parser._subparsers._group_actions[0].choices["drift"]
    options = [a for a in drift._actions if a.option_strings and a.dest != "help"]
    assert len(options) >= 25
    for action in options:
        assert action.help, f"--{action.dest} has no help text"


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--frames", "0"], "--frames must be >= 1"),
        (["--queries", "0"], "--queries must be >= 1"),
        (["--anchors-from-mid", "-1"], "--anchors-from-mid must be >= 0"),
        # --anchors adds B slots in every other command; drift's variants take B out of M under their own flag.
        (
            ["--anchors", "2"],
            "--anchors is not a drift flag: the '+anchors' variants take B anchors out of M, --anchors-from-mid 2",
        ),
        (["--policies", "fifo", "fifo"], "twice"),
        (["--input", "x"], "--input needs --checkpoint or --random-weights"),
        (["--no-free-running"], "--no-free-running needs"),
        (["--model-size", "tiny"], "--model-size needs"),
        (["--noise", "nan"], "--noise"),
        (["--mid-capacity", "x"], "--mid-capacity"),
        (["--values", "zeros"], "--values"),
        (["--bogus", "1"], "unrecognized arguments: --bogus 1"),
        (["--checkpoint", "missing.pt", "--random-weights"], "not allowed with"),
        (["--checkpoint", "missing.pt"], "--checkpoint needs --input"),
        (["--random-weights", "--anchors-from-mid", "3"], "anchors_from_mid must be < mid_capacity"),
        (["--device", "cuda:7"], "--device"),
    ],
)
def test_drift_user_errors_are_one_line_with_status_2(tmp_path, capsys, argv, match, monkeypatch):
    import fvkv.diagnostics.stand_ins as stand_ins

    def no_model(*args, **kwargs):
        raise AssertionError("a usage error must be reported before any model is built")

    monkeypatch.setattr(stand_ins, "random_streamvggt", no_model)
    if argv[:2] == ["--device", "cuda:7"] and torch.cuda.device_count() > 7:
        pytest.skip("this machine has a cuda:7")
    assert _exit_status(["drift", *SMALL, "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("fvkv drift: "), err
    assert match in err and "Traceback" not in err


def test_drift_checkpoint_and_input_must_exist(tmp_path, capsys):
    folder = write_image_folder(tmp_path / "frames", 2)
    for argv, match in (
        (["--checkpoint", str(tmp_path / "none.pt"), "--input", str(folder)], "checkpoint not found"),
        (["--random-weights", "--input", str(tmp_path / "nothing")], "input not found"),
    ):
        assert _exit_status(["drift", *argv, "--out", str(tmp_path / "o"), "--device", "cpu"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and match in err


def test_drift_without_streamvggt_installed_is_one_line(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "streamvggt.models.aggregator", None)
    assert (
        _exit_status(
            ["drift", "--random-weights", "--model-size", "tiny", "--out", str(tmp_path / "o"), "--device", "cpu"]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "StreamVGGT is not installed" in err


def test_replot_makes_the_text_and_plots_again_from_the_files(tmp_path, capsys):
    out = tmp_path / "drift"
    assert main(["drift", *SMALL, "--out", str(out), "--no-plot"]) == 0
    first = capsys.readouterr().out
    (out / "drift_summary.txt").unlink()
    assert not (out / "drift_attention.png").exists()
    assert main(["drift", "--replot", str(out)]) == 0
    again = capsys.readouterr().out
    # the text read back from the files is the run's own (the CSVs keep 6 digits; the text prints 3)
    assert again.split("wrote ")[0] == first.split("wrote ")[0]
    _check_common_files(out, list(DRIFT_POLICIES), FRAMES, LAYERS, free_running=False)


def test_read_drift_outputs_round_trips_a_free_run(tmp_path, monkeypatch):
    from fvkv.diagnostics.drift_files import read_drift_outputs, write_drift_outputs

    torch.manual_seed(0)
    model = FakeStreamVGGT().eval()  # the protocol test model: a free run without StreamVGGT installed
    monkeypatch.setattr(adapter, "load_streamvggt", lambda checkpoint, device: model)
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"stand-in")
    out = tmp_path / "fr"
    argv = ["--checkpoint", str(ckpt), "--input", str(write_image_folder(tmp_path / "frames", 6))]
    argv += ["--mid-capacity", "2", "--anchors-from-mid", "1", "--policies", "kcenter", "fifo", "--queries", "16"]
    argv += ["--device", "cpu", "--no-progress", "--no-plot", "--out", str(out)]
    assert main(["drift", *argv]) == 0
    result = read_drift_outputs(out)
    assert result.free_running and len(result.output_rows) == 6 * 4 and result.frames == 6  # kcenter, fifo, +anchors
    write_drift_outputs(result, tmp_path / "again", plot=False)
    for name in ("drift_attention.csv", "drift_outputs.csv"):
        assert (tmp_path / "again" / name).read_text() == (out / name).read_text(), name
    # the summary's numbers come back from the CSVs' 6 significant digits
    again, ran = (_strict_json(d / "drift_summary.json") for d in (tmp_path / "again", out))
    assert _close(again, ran)


def _close(a, b) -> bool:
    """Nested JSON values equal, floats within the CSVs' rounding (6 significant digits)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return a == pytest.approx(b, rel=1e-5, abs=1e-12)
    return a == b


@pytest.mark.parametrize(
    "setup, argv, match",
    [
        (None, [], "drift_summary.json not found"),
        ("bad-json", [], "drift_summary.json is not a drift summary"),
        ("bad-csv", [], "has columns"),
        ("ok", ["--random-weights"], "--random-weights does not apply"),
        ("ok", ["--no-plot"], "--no-plot does not apply"),
    ],
)
def test_replot_errors_are_one_line(tmp_path, capsys, setup, argv, match):
    out = tmp_path / "run"
    if setup is not None:
        assert main(["drift", *SMALL, "--out", str(out), "--no-plot"]) == 0
        capsys.readouterr()
    if setup == "bad-json":
        (out / "drift_summary.json").write_text('{"source": "x"}')
    if setup == "bad-csv":
        (out / "drift_attention.csv").write_text("frame,variant\n0,kcenter\n")
    assert _exit_status(["drift", "--replot", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("fvkv drift: ") and match in err, err
