"""The end-to-end benchmark's command line on a CPU-only machine: a clear refusal, ``--combine`` of part files,
and the full-model modes end to end on a tiny StreamVGGT.

The timings themselves need a GPU and StreamVGGT (``benchmarks/run_gpu.sh``); what is checked here is what a
CPU can show: the refusal names the missing device, a run cut by its time limit still yields its results, and
the full-* modes (fvkv's ``stream()``, StreamVGGT's own loop) run, count anchors and compare outputs.
"""

import csv
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_stream.py"
SRC = Path(os.environ.get("STREAMVGGT_SRC", ROOT / ".third_party" / "src"))
HAS_STREAMVGGT = (SRC / "streamvggt").is_dir() or importlib.util.find_spec("streamvggt") is not None
needs_streamvggt = pytest.mark.skipif(
    not HAS_STREAMVGGT,
    reason="StreamVGGT's source is not here (github.com/wzzheng/StreamVGGT src/ at .third_party/src or "
    "STREAMVGGT_SRC): the full-* modes run its own classes; the refusal and --combine tests cover the CLI",
)
TINY = [
    "--model-size",
    "tiny",
    "--device",
    "cpu",
    "--frames",
    "10",
    "--mid-capacity",
    "3",
    "--steady-from",
    "3",
    "--check-frames",
    "6",
]


def _run(*args):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "STREAMVGGT_SRC": str(SRC)}
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300, env=env)


def _bench():
    sys.path.insert(0, str(SCRIPT.parent))
    import bench_stream

    return bench_stream


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal is what a machine without CUDA gets")
def test_without_cuda_the_benchmark_refuses_and_names_the_device(tmp_path):
    done = _run("--all", "--modes", "fifo", "--out-dir", str(tmp_path))
    assert done.returncode == 2
    assert "needs a CUDA device" in done.stderr
    assert not list(tmp_path.iterdir())  # nothing written


def test_combine_merges_the_part_files_a_cut_run_left(tmp_path):
    series = {
        "lat_ms": [400.0, 30.0, 31.0],
        "mem_gib": [1.0, 2.0, 2.0],
        "at": {"1": {"ms": 400.0, "mem_gib": 1.0}},
        "gpu": "test-card",
        "torch": "t",
        "triton": "tr",
        "cuda": "c",
        "date": "2026-12-13",
        "M": 2,
        "gpu_ms_steady": 20.0,
        "peak_gib": 2.5,
    }
    for mode in ("fvkv-graph", "fifo"):
        (tmp_path / f"stream_{mode}.part.json").write_text(json.dumps({"mode": mode, **series}))
    done = _run("--all", "--combine", "--plot", "--out-dir", str(tmp_path))
    assert done.returncode == 0, done.stderr[-2000:]
    [merged] = tmp_path.glob("stream_test-card_*.json")
    assert [r["mode"] for r in json.loads(merged.read_text())] == ["fifo", "fvkv-graph"]
    [table] = tmp_path.glob("stream_test-card_*.csv")
    rows = list(csv.DictReader(table.open()))
    assert {(r["mode"], r["frame"], r["gpu"]) for r in rows} == {
        ("fifo", "1", "test-card"),
        ("fvkv-graph", "1", "test-card"),
    }
    assert list(tmp_path.glob("stream_test-card_*.png"))


def test_tiny_model_only_runs_the_full_modes_and_bad_options_are_named(tmp_path, capsys):
    bench = _bench()
    out = ["--out-dir", str(tmp_path)]
    for argv, message in (
        (["--all", "--modes", "full-fvkv,fvkv-graph", "--model-size", "tiny"], "runs the full-* modes only"),
        (["--all", "--modes", "full-fvkv,warp", "--model-size", "tiny"], "unknown mode(s) ['warp']"),
        (["--mode", "full-fvkv", "--model-size", "tiny", "--mid-capacity", "0"], "--mid-capacity: must be >= 1"),
        # One spelling per knob: the old ones are gone, not read with another meaning.
        (["--mode", "full-fvkv", "--model-size", "tiny", "--user-M", "3"], "unrecognized arguments: --user-M"),
        (["--mode", "soak", "--M", "24"], "unrecognized arguments: --M"),
        (["--mode", "full-fvkv", "--model-size", "tiny", "--recent", "1"], "unrecognized arguments: --recent"),
        (["--mode", "full-fvkv", "--model-size", "tiny", "--check-frames", "-1"], "--check-frames must be >= 0"),
    ):
        with pytest.raises(SystemExit) as exit_:
            bench.main([*argv, *out])
        assert exit_.value.code == 2 and message in capsys.readouterr().err, argv
    assert not list(tmp_path.iterdir())


@needs_streamvggt
def test_full_fvkv_with_anchors_counts_the_tier_and_matches_the_eager_stream():
    bench = _bench()
    # Every frame reliable and novel at gap 1: the tier fills within the run, so the count is exercised.
    args = bench.build_parser().parse_args(
        [
            "--mode",
            "full-fvkv-anchors",
            *TINY,
            "--anchors",
            "2",
            "--anchor-gap",
            "1",
            "--tau-conf",
            "0",
            "--tau-novel",
            "0",
        ]
    )
    r = bench.run_mode(args)
    assert r["frames"] == 10 and len(r["lat_ms"]) == 10 and r["frame2_ms"] > 0 and r["steady_ms"] > 0
    held = r["anchors_held_by_frame"]
    assert all(a <= b <= 2 for a, b in zip(held, held[1:]))  # the tier only grows, never past num_anchors
    assert r["anchors_held_end"] == 2 and r["anchors_held_end_by_layer"] == [2] * 2  # the tiny model: 2 layers
    assert r["anchor_tier_full_at"] == held.index(2) + 1
    assert r["slots"] == 1 + 2 + 3 + 1 and r["frames_seen"] == 10
    check = r["vs_eager"]
    assert check["frames"] == 6 and set(check["by_output"]) == set(bench.FULL_OUTPUTS)
    assert check["within"] and check["worst_rel_l2"] == 0.0  # the CPU run is the eager path twice


@needs_streamvggt
def test_streamvggt_own_loop_grows_unbounded_and_fifo_keeps_M_frames():
    bench = _bench()
    out = {}
    for mode in ("full-unbounded", "full-fifo"):
        out[mode] = bench.run_mode(bench.build_parser().parse_args(["--mode", mode, *TINY]))
    assert out["full-unbounded"]["kv_frames_end"] == 10 and out["full-fifo"]["kv_frames_end"] == 3
    for r in out.values():
        assert r["frames"] == 10 and r["oom_at"] is None and r["steady_from_frame"] == 3


@needs_streamvggt
def test_all_full_modes_in_subprocesses_write_the_user_table(tmp_path):
    done = _run("--all", "--modes", "full-fvkv,full-unbounded", *TINY, "--out-dir", str(tmp_path), "--plot")
    assert done.returncode == 0, done.stderr[-3000:]
    [merged] = [f for f in tmp_path.glob("stream_*.json") if not f.name.endswith(".part.json")]
    results = json.loads(merged.read_text())
    assert [r["mode"] for r in results] == ["full-fvkv", "full-unbounded"]
    assert all("error" not in r and r["frames"] == 10 for r in results)
    [table] = tmp_path.glob("stream_*_user.md")
    lines = table.read_text().splitlines()
    assert any(line.startswith("| full-fvkv | all heads | 10 |") for line in lines)
    assert any(line.startswith("| full-unbounded | all heads | 10 |") for line in lines)
    assert not list(tmp_path.glob("*.part.json"))  # merged, then removed


def test_a_mode_past_its_time_limit_keeps_its_frames_and_the_next_mode_runs(tmp_path, monkeypatch):
    bench = _bench()
    series = {"lat_ms": [50.0, 20.0], "mem_gib": [None, None], "frames": 2, "steady_ms": 20.0}
    series |= {"gpu": "cpu", "torch": "t", "date": "2026-12-16"}

    def child(args, mode, out):  # stand-ins for the mode subprocesses: one hangs after 2 frames, one finishes
        part = json.dumps({"mode": mode, **series, **({"cut": True} if mode == "full-fvkv" else {})})
        script = f"import pathlib, time; pathlib.Path({str(out)!r}).write_text({part!r}); "
        return [sys.executable, "-c", script + ("time.sleep(60)" if mode == "full-fvkv" else "")]

    monkeypatch.setattr(bench, "_child_command", child)
    argv = ["--all", "--modes", "full-fvkv,full-fifo", "--model-size", "tiny", "--mode-timeout", "2"]
    assert bench.main([*argv, "--out-dir", str(tmp_path)]) == 0
    [merged] = [f for f in tmp_path.glob("stream_*.json") if not f.name.endswith(".part.json")]
    cut, fifo = json.loads(merged.read_text())
    assert cut["mode"] == "full-fvkv" and cut["error"] == "cut at --mode-timeout 2 s" and cut["frames"] == 2
    assert fifo["mode"] == "full-fifo" and "error" not in fifo
    [table] = tmp_path.glob("stream_*_user.md")
    assert "cut at --mode-timeout 2 s; cut |" in table.read_text()


@needs_streamvggt
def test_uncompiled_mode_streams_with_compile_off_and_matches_its_eager_stream():
    bench = _bench()
    r = bench.run_mode(bench.build_parser().parse_args(["--mode", "full-fvkv-uncompiled", *TINY]))
    assert r["compile"]["enabled"] is False and r["compile"]["graphs"] == 0 and r["num_anchors"] == 0
    assert r["vs_eager"]["within"] and r["vs_eager"]["worst_rel_l2"] == 0.0
