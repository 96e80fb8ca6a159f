"""The end-to-end benchmark's command line on a CPU-only machine: a clear refusal, and ``--combine`` of part files.

The timings themselves need a GPU and StreamVGGT (``benchmarks/run_gpu.sh``); what is checked here is what a
CPU can show: the refusal names the missing device, and a run cut by its time limit still yields its results.
"""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_stream.py"


def _run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)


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
