"""What benchmarks/bench_attention.py can do without a GPU: parse its arguments, count FLOPs, refuse at once.

The timings themselves need CUDA (every provider is replayed as a CUDA graph); the script refuses without
it, naming the reason, before it touches triton or fvkv.kernels.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_attention.py"
sys.path.insert(0, str(SCRIPT.parent))

import bench_attention  # noqa: E402


def test_defaults_are_streamvggt_shapes():
    args = bench_attention.parse_args([])
    assert args.batch == [1, 2, 4, 8]
    assert (args.slots, args.tokens, args.heads, args.head_dim, args.layers) == (26, 1041, 16, 64, 24)
    assert args.dtype == "bf16" and args.providers == ["sdpa", "sdpa-masked", "triton"]
    assert args.backends == ["cudnn", "flash", "efficient", "math"] and not args.sweep


def test_parses_lists_and_rejects_unknown_names(capsys):
    args = bench_attention.parse_args(
        ["--batch", "2,4", "--providers", "triton", "--backends", "cudnn,flash", "--sweep", "--out", "/tmp/x"]
    )
    assert args.batch == [2, 4] and args.providers == ["triton"] and args.backends == ["cudnn", "flash"]
    assert args.sweep and args.out == Path("/tmp/x") and args.sweep_tiles is None
    assert bench_attention.parse_args(["--sweep", "--sweep-tiles", "1"]).sweep_tiles == 1
    wide = len(bench_attention.WIDE_SWEEP_CONFIGS)
    args = bench_attention.parse_args(
        ["--sweep", "--sweep-grid", "wide", "--sweep-splits", "auto", "--sweep-tiles", str(wide)]
    )
    assert (args.sweep_grid, args.sweep_splits, args.sweep_tiles) == ("wide", "auto", wide)
    for bad in (
        ["--sweep-tiles", "0"],
        ["--sweep-tiles", str(len(bench_attention.SWEEP_CONFIGS) + 1)],
        ["--sweep-grid", "wide", "--sweep-tiles", str(len(bench_attention.WIDE_SWEEP_CONFIGS) + 1)],
        ["--sweep-splits", "some"],
        ["--backends", "xformers"],
        ["--batch", "0"],
        ["--batch", "a"],
        ["--slots", "0"],
        ["--providers", "torch"],
    ):
        with pytest.raises(SystemExit):
            bench_attention.parse_args(bad)
    assert "unknown ['torch']" in capsys.readouterr().err  # argparse names what it rejected


def test_wide_grid_holds_the_fitted_configs_and_no_duplicate():
    wide = bench_attention.WIDE_SWEEP_CONFIGS
    assert len(set(wide)) == len(wide)
    assert set(bench_attention.SWEEP_CONFIGS) <= set(wide)
    assert bench_attention.sweep_configs("short") == bench_attention.SWEEP_CONFIGS
    assert bench_attention.sweep_configs("wide") == wide


def test_flop_count():
    # 4 * B * H * Nq * T * D: QK^T and PV, a multiply-add (2 FLOPs) per element each.
    assert bench_attention.flops(1, 1, 1, 1, 1) == 4
    B, H, N, P, D = 1, 16, 1041, 26, 64
    assert bench_attention.flops(B, H, N, P * N, D) == 4 * 16 * 1041 * 27066 * 64 == 115_407_691_776
    assert bench_attention.flops(2, H, N, 13 * N, D) == bench_attention.flops(1, H, N, P * N, D)


def test_half_valid_is_the_warm_up_mask():
    valid = bench_attention.half_valid(3, 26)
    assert valid.shape == (3, 26) and valid.dtype == torch.bool
    assert valid.sum(1).tolist() == [13, 13, 13] and valid[:, :13].all() and not valid[:, 13:].any()


def test_refuses_without_cuda():
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="")
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--batch", "1"], capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    assert bench_attention.NO_CUDA in done.stderr
    assert "needs a CUDA device" in done.stderr
