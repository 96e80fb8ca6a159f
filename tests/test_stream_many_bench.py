"""stream_many on the real StreamVGGT classes at a tiny size (CPU), and the lanes benchmark's smoke run.

Both need StreamVGGT's public source; the protocol test model covers the same paths in test_stream_many.py.
"""

from __future__ import annotations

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
SCRIPT = ROOT / "benchmarks" / "bench_lanes.py"
SRC = Path(os.environ.get("STREAMVGGT_SRC", ROOT / ".third_party" / "src"))
HAVE_SRC = importlib.util.find_spec("streamvggt") is not None or (SRC / "streamvggt").is_dir()
needs_streamvggt = pytest.mark.skipif(
    not HAVE_SRC,
    reason="StreamVGGT's source is absent (put github.com/wzzheng/StreamVGGT's src/ on PYTHONPATH or in "
    "STREAMVGGT_SRC); tests/test_stream_many.py covers the same path with the protocol test model",
)


@pytest.fixture
def tiny_streamvggt(monkeypatch):
    if importlib.util.find_spec("streamvggt") is None:
        monkeypatch.syspath_prepend(str(SRC))
    from fvkv.diagnostics.stand_ins import random_streamvggt, synthetic_video

    return random_streamvggt("tiny", device="cpu", seed=0), synthetic_video(40, 56, 70, seed=0)


@needs_streamvggt
@pytest.mark.parametrize("num_anchors", [0, 2])
def test_tiny_streamvggt_lanes_equal_solo_runs(tiny_streamvggt, num_anchors):
    from fvkv.integrations.streamvggt import stream, stream_many

    model, video = tiny_streamvggt
    sources = [video[s : s + n] for s, n in ((0, 9), (5, 3), (11, 6), (20, 2), (2, 5))]
    outputs = ("pose_enc", "depth", "depth_conf", "world_points")
    options = dict(mid_capacity=3, num_anchors=num_anchors)
    got = {i: [] for i in range(len(sources))}
    for index, _, out in stream_many(model, sources, lanes=2, outputs=outputs, progress=False, **options):
        got[index].append(out)
    for i, source in enumerate(sources):
        solo = list(stream(model, source, outputs=outputs, progress=False, **options))
        assert len(solo) == len(got[i]) == len(source)
        for t, (a, b) in enumerate(zip(solo, got[i])):
            for key in outputs:
                torch.testing.assert_close(b[key], a[key], rtol=1e-5, atol=1e-5, msg=f"{key}: source {i} frame {t}")


@needs_streamvggt
def test_bench_lanes_tiny_run_writes_tagged_rows(tmp_path):
    env = {**os.environ, "STREAMVGGT_SRC": str(SRC), "OMP_NUM_THREADS": "1"}  # as the suite runs (conftest)
    done = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--model-size",
            "tiny",
            "--frames",
            "4",
            "--lanes",
            "1,2",
            "--skip-steps",
            "1",
            "--churn-steps",
            "12",
            "--churn-lanes",
            "2",
            "--churn-sources",
            "5",
            "--churn-lengths",
            "2,6",
            "--check-sources",
            "2",
            "--check-frames",
            "3",
            "--out-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    [table] = tmp_path.glob("lanes_*.csv")
    rows = list(csv.DictReader(table.open()))
    assert [(r["mode"], r["lanes"]) for r in rows] == [("stream", "1"), ("lanes", "1"), ("lanes", "2"), ("churn", "2")]
    assert all(r["gpu"] and r["torch"] and r["date"] for r in rows)
    lanes = {r["lanes"]: r for r in rows if r["mode"] == "lanes"}
    assert int(lanes["2"]["cache_bytes"]) == 2 * int(lanes["1"]["cache_bytes"])  # lanes x one stream's pool
    [series] = tmp_path.glob("lanes_*.json")
    churn = json.loads(series.read_text())[-1]
    assert churn["frames"] == sum(churn["lengths"]) and churn["joins"] == 3
    assert churn["vs_solo_worst"] < 1e-5  # fp32 on the CPU


def test_bench_lanes_refuses_the_full_model_without_cuda(tmp_path):
    if torch.cuda.is_available():
        pytest.skip("the refusal is what a machine without CUDA gets (the GPU run is the lead's command)")
    done = subprocess.run([sys.executable, str(SCRIPT), "--out-dir", str(tmp_path)], capture_output=True, text=True)
    assert done.returncode == 2 and "needs a CUDA device" in done.stderr
    assert not list(tmp_path.iterdir())
