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
    # As the suite runs (conftest), and on the CPU even where a GPU is (the checks below are fp32's: on CUDA the
    # benchmark runs bf16, as the 2026-12-21 H200 run of this test showed).
    env = {**os.environ, "STREAMVGGT_SRC": str(SRC), "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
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


FULL_OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


@pytest.mark.gpu
@pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="needs a CUDA device (CPU sibling: test_tiny_streamvggt_lanes_equal_solo_runs)",
)
@needs_streamvggt
def test_full_streamvggt_fp32_lanes_equal_solo_runs_on_the_gpu(monkeypatch):
    """In fp32 (TF32 off), four CUDA-graph lanes equal each source's solo ``stream()`` within 1e-5 relative L2.

    A lane is the solo run's math on 4 rows: other GEMM kernels for M = 4 x 1041 (and the camera head's 4 rows
    against 1), the pool kernel's split count by batch. Under bf16 that is about one bf16 ulp in the aggregator's
    tokens, which the camera head carries to pose_enc unaveraged (7.3e-3 on the 2026-12-21 H200 churn run, depth
    6e-6: with random weights the depth head barely depends on its input); in fp32 it is ~1e-7. 1e-5 per frame
    (the README's CPU promise) leaves 100x margin and still fails a lane reading another lane's rows, a stale
    camera-cache row or a wrong mask by orders of magnitude.
    """
    if importlib.util.find_spec("streamvggt") is None:
        monkeypatch.syspath_prepend(str(SRC))
    from fvkv.diagnostics.stand_ins import VIDEO_SIZES, random_streamvggt, synthetic_video
    from fvkv.integrations._precision import strict_fp32
    from fvkv.integrations.streamvggt import stream, stream_many

    model = random_streamvggt("full", device="cuda", seed=0)
    video = synthetic_video(24, *VIDEO_SIZES["full"], seed=0).cuda()
    # Six sources through four lanes: two join mid-run; the 9-frame one evicts (M=3) while others warm up.
    sources = [video[s : s + n] for s, n in ((0, 9), (5, 3), (11, 6), (2, 2), (14, 5), (7, 4))]
    options = dict(mid_capacity=3, num_anchors=2, anchor_gap=2, tau_conf=0.0, tau_novel=0.0)
    # Uncompiled: what is compared is the lanes' batching, not inductor's kernels for two batch sizes.
    run = dict(outputs=FULL_OUTPUTS, cuda_graph=True, dtype=torch.float32, progress=False, compile=False)
    got = {i: [] for i in range(len(sources))}
    worst = {}
    with torch.no_grad(), strict_fp32():
        for index, _, out in stream_many(model, sources, lanes=4, **run, **options):
            got[index].append(out)
        for i, source in enumerate(sources):
            solo = list(stream(model, source, **run, **options))
            assert len(solo) == len(got[i]) == len(source), f"source {i}"
            for t, (a, b) in enumerate(zip(solo, got[i])):
                for key in FULL_OUTPUTS:
                    assert b[key].shape == a[key].shape, f"{key}: source {i} frame {t}"
                    rel = float((b[key] - a[key]).norm() / a[key].norm().clamp_min(1e-30))
                    worst[key] = max(worst.get(key, 0.0), rel)
    assert max(worst.values()) <= 1e-5, worst
