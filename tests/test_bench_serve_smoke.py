"""The serve load test's smoke run: both runs of benchmarks/bench_serve.py with the protocol model, on the CPU.

A timing it is not (a CPU, a stand-in model); the script's own command line with a tiny StreamVGGT runs where its
source is (the second test).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

pytest.importorskip("uvicorn", reason="fvkv[serve] is not installed (uvicorn)")

from tests.fake_streamvggt import FakeStreamVGGT  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_serve.py"
SRC = Path(os.environ.get("STREAMVGGT_SRC", ROOT / ".third_party" / "src"))
HAVE_SRC = importlib.util.find_spec("streamvggt") is not None or (SRC / "streamvggt").is_dir()


def _module():
    spec = importlib.util.spec_from_file_location("bench_serve", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_load_test_reports_sessions_frames_per_second_and_latency_beside_stream_many():
    bench = _module()
    torch.manual_seed(0)
    sources = [torch.rand(5, 3, 28, 42) for _ in range(3)]
    results = bench.bench(FakeStreamVGGT().eval(), sources, warm=1, timeout=120.0, mid_capacity=3)
    served, inproc = results["served"], results["in_process"]
    assert served["sessions"] == 3 and served["frames"] == inproc["frames"] == 15
    assert served["frames_per_s"] > 0 and inproc["frames_per_s"] > 0
    assert set(served["latency_ms"]) == {"p50", "p90", "p99"} and served["latency_ms"]["p50"] > 0
    assert served["dropped"] == [{"queue": 0, "rate": 0}] * 3 and served["server"]["errors_total"] == 0
    assert results["overhead"] == pytest.approx(inproc["frames_per_s"] / served["frames_per_s"] - 1, abs=1e-3)


@pytest.mark.skipif(
    not HAVE_SRC,
    reason="StreamVGGT's source is absent (put its src/ on PYTHONPATH or in STREAMVGGT_SRC); the test above runs "
    "the same load test with the protocol model",
)
def test_the_script_runs_a_tiny_streamvggt_and_writes_its_json(tmp_path):
    out = tmp_path / "serve.json"
    env = {**os.environ, "STREAMVGGT_SRC": str(SRC)}
    flags = "--tiny --sessions 2 --frames 3 --warm 1 --device cpu --mid-capacity 2 --anchors 0 --timeout 300"
    command = [sys.executable, str(SCRIPT), *flags.split(), "--out", str(out)]
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    record = json.loads(out.read_text())
    assert record["sessions"] == 2 and record["served"]["frames"] == 6 and "overhead" in record
