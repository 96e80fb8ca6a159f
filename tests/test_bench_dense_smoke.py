"""What benchmarks/bench_dense.py can show on a CPU: its blocks are StreamVGGT's, every variant runs at ``--tiny``.

The timings need a GPU (CUDA graphs, inductor's Triton kernels; ``bash benchmarks/run_gpu.sh dense``). Here the
compiled variants trace with the ``aot_eager`` backend, which runs dynamo and AOTAutograd without inductor's
C++ build: enough to prove the blocks compile in one graph (fullgraph) that all blocks share.
"""

import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "bench_dense.py"
SRC = Path(os.environ.get("STREAMVGGT_SRC", ROOT / ".third_party" / "src"))
needs_streamvggt = pytest.mark.skipif(
    not ((SRC / "streamvggt").is_dir() or importlib.util.find_spec("streamvggt") is not None),
    reason="StreamVGGT's source is not here (github.com/wzzheng/StreamVGGT src/ at .third_party/src or "
    "STREAMVGGT_SRC): the benchmark builds StreamVGGT's own Block class; the refusal and FLOP tests still run",
)
sys.path.insert(0, str(SCRIPT.parent))

import bench_dense  # noqa: E402


def test_flops_are_the_linear_layers_and_attention():
    dense, attention = bench_dense.flops("full", 1)
    # 48 blocks x 1041 tokens x 24 d^2 (qkv 3d^2, proj d^2, MLP 8d^2; a multiply-add is 2 FLOPs).
    assert dense == 48 * 1041 * 24 * 1024**2 and round(dense / 1e12, 2) == 1.26
    assert attention == 48 * 4 * 1041**2 * 1024
    assert bench_dense.flops("full", 8) == (8 * dense, 8 * attention)


@pytest.mark.skipif(torch.cuda.is_available(), reason="the refusal is what a machine without CUDA gets")
def test_full_size_without_cuda_refuses_and_bad_names_are_named(tmp_path, capsys):
    for argv, message in (
        (["--all"], "needs a CUDA device"),
        (["--all", "--tiny", "--variants", "eager,turbo"], "unknown ['turbo']"),
        (["--all", "--tiny", "--streams", "0"], "--streams must be >= 1"),
        (["--tiny"], "give --variant NAME, or --all"),
    ):
        with pytest.raises(SystemExit) as exit_:
            bench_dense.main([*argv, "--out-dir", str(tmp_path)])
        assert exit_.value.code == 2 and message in capsys.readouterr().err, argv
    assert not list(tmp_path.iterdir())


@needs_streamvggt
def test_static_rope_equals_streamvggt_rope():
    blocks, pos = bench_dense.build_blocks("tiny", torch.device("cpu"))
    static = blocks[0].attn.rope
    tokens = torch.randn(2, 4, pos.shape[1], 16)
    positions = pos.expand(2, -1, -1)
    torch.testing.assert_close(static(tokens, positions), static.rope(tokens, positions), rtol=0, atol=0)
    assert all(b.attn.rope is static for b in blocks)  # one RoPE, as the aggregator shares its own


@needs_streamvggt
@pytest.mark.parametrize(
    "variant, streams", [("eager", [1, 2]), ("eager-bf16w", [1, 2]), ("default", [1, 2]), ("default-stack", [1])]
)
def test_every_variant_runs_tiny_and_equals_the_eager_blocks(variant, streams, tmp_path):
    result = bench_dense.run_variant(variant, "tiny", streams, "aot_eager", tmp_path, tmp_path / "part.json", "cpu")
    rows = result["rows"]
    assert [r["streams"] for r in rows] == streams and all(r["blocks"] == 4 and r["tokens"] == 25 for r in rows)
    # bf16 Linear weights are what autocast casts them to: the same products, the same outputs.
    assert all(r["rel_l2_vs_eager_fp32w"] == 0.0 for r in rows)
    assert all(r["ms"] > 0 and r["ms_per_stream"] == pytest.approx(r["ms"] / r["streams"], abs=1e-3) for r in rows)
    if variant.startswith("default"):
        # One graph per stream count: the 4 blocks share one compiled forward (scope "block"), or the stack is one.
        assert [r["graphs_compiled"] for r in rows] == [1] * len(streams)
    assert json.loads((tmp_path / "part.json").read_text())["rows"] == json.loads(json.dumps(rows))


@needs_streamvggt
def test_all_writes_the_table_and_merges_parts(tmp_path):
    argv = ["--all", "--tiny", "--device", "cpu", "--compile-backend", "aot_eager", "--variants", "eager,default"]
    argv += ["--streams", "1"]
    assert bench_dense.main([*argv, "--out-dir", str(tmp_path)]) == 0  # each variant in its own subprocess
    [table] = tmp_path.glob("dense_*_dense.md")
    lines = table.read_text().splitlines()
    assert any(line.startswith("| eager | 1 |") and "1.00x" in line for line in lines)
    assert any(line.startswith("| default | 1 |") for line in lines)
    [merged] = [f for f in tmp_path.glob("dense_*.json") if not f.name.endswith(".part.json")]
    assert [p["variant"] for p in json.loads(merged.read_text())] == ["eager", "default"]
    assert not list(tmp_path.glob("*.part.json"))
