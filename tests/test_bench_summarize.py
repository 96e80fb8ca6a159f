"""The results summariser computes the targets from what the files say (synthetic results, no GPU)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import summarize  # noqa: E402


def _fvkv(mode, steady_ms, warm_ms, frames=1000, M=24):
    lat = [500.0] + [warm_ms] * M + [steady_ms] * (frames - M - 1)
    mem = [1.0] * M + [2.0] * (frames - M)
    at = {str(f): {"ms": lat[f - 1], "mem_gib": mem[f - 1]} for f in summarize.FRAMES if f <= frames}
    return {
        "mode": mode,
        "M": M,
        "lat_ms": lat,
        "mem_gib": mem,
        "at": at,
        "frames": frames,
        "gpu_ms_steady": 25.0,
        "peak_gib": 3.0,
        "peak_gib_at_100": 3.0,
    }


def test_stream_targets_read_the_ratios_from_the_results():
    results = [
        _fvkv("fvkv-graph", 30.0, 40.0, frames=2000),
        {"mode": "fifo", "at": {"100": {"ms": 120.0, "mem_gib": 9}}, "gpu_ms_steady": 60.0},
        {"mode": "unbounded", "at": {"100": {"ms": 290.0, "mem_gib": 9}}},
        {"mode": "nocache", "at": {"100": {"ms": 100.0, "mem_gib": 1}}, "gpu_ms_steady": 20.0},
        {"mode": "sdpa", "ms_median": 4.0},
    ]
    t = summarize.stream_targets(results)
    assert t["fvkv-graph_f1000_over_f100"]["met"] and t["fvkv-graph_memory_constant_once_full"]["met"]
    assert t["fvkv-graph_warmup_over_steady"]["value"]["max"] == round(40 / 30, 2)
    assert t["graph_speedup_vs_fifo_f100"] == {"value": 4.0, "target": ">= 3", "met": True}
    assert not t["graph_speedup_vs_unbounded_f100"]["met"]  # 290 / 30 < 10
    assert t["graph_gpu_ms_vs_floor"]["met"]  # 25 <= 20 + 4 + 2
    assert t["fvkv-graph_peak_2000_equals_peak_100"]["met"]
    assert "fifo" in "\n".join(summarize.stream_table(results))


def test_warmup_check_includes_the_phase_switch_into_the_full_pool():
    run = _fvkv("fvkv-graph", 30.0, 40.0)
    run["lat_ms"][25] = 120.0  # the first frame of the full pool (M = 24), e.g. a capture
    t = summarize.stream_targets([run])
    assert t["fvkv-graph_warmup_over_steady"]["value"]["max"] == 4.0
    assert not t["fvkv-graph_warmup_over_steady"]["met"]


def test_kernel_targets_compare_against_the_same_runs_rows():
    rows = [
        {"op": "copy", "provider": "torch", "gbps": "2000"},
        {"op": "end_frame", "provider": "torch", "median_us": "900"},
        {"op": "end_frame", "provider": "torch.compile", "median_us": "100"},
        {"op": "end_frame", "provider": "triton", "median_us": "75"},
        {"op": "end_frame", "provider": "torch-graph", "median_us": "500"},
        {"op": "end_frame", "provider": "triton-graph", "median_us": "61"},
        {"op": "paged_gather", "provider": "triton", "median_us": "50", "frac_of_copy": "0.85"},
    ]
    t = summarize.kernel_targets(rows)
    # The 60 us GPU-time target is judged on the graph replay (no launch gaps), not on the eager call.
    assert "met" not in t["end_frame_triton_us"] and t["end_frame_triton_gpu_us"]["met"] is False
    assert t["end_frame_speedup_vs_torch"]["met"] is True and t["end_frame_gpu_speedup_vs_torch"]["met"] is False
    assert t["end_frame_speedup_vs_torch.compile"]["met"] is False and t["paged_gather_frac_of_copy"]["met"]


def test_the_profiled_frame_is_left_out_of_the_warmup_and_steady_windows():
    run = _fvkv("fvkv-graph", 30.0, 40.0)
    run["lat_ms"][10] = 7000.0  # frame 11 ran under the profiler: its start-up is not the stream's latency
    run["profiled_frame"] = 11
    assert summarize.stream_targets([run])["fvkv-graph_warmup_over_steady"]["value"]["max"] == round(40 / 30, 2)
    del run["profiled_frame"]  # an unmarked slow frame still counts
    assert not summarize.stream_targets([run])["fvkv-graph_warmup_over_steady"]["met"]


def test_checkpoint_latency_leaves_out_the_profiled_frame():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import bench_stream

    lat = [30.0] * 120
    lat[98] = 9000.0  # frame 99 profiled, inside frame 100's window
    at = bench_stream._record(lat, [1.0] * 120, profiled=98)
    assert at[100]["ms"] == 30.0
    lat[97] = lat[96] = lat[95] = 500.0  # three slow plain frames of four: they show
    assert bench_stream._record(lat, [1.0] * 120, profiled=98)[100]["ms"] == 500.0


def test_auto_pool_kernel_flag_sets_the_adapters_rule_and_tags_the_results(monkeypatch):
    import argparse

    from _common import add_pool_kernel_flag, apply_pool_kernel_flag

    from fvkv.integrations.streamvggt import patch as streamvggt_patch

    monkeypatch.setattr(streamvggt_patch, "AUTO_USES_POOL_KERNEL", False)
    p = argparse.ArgumentParser()
    add_pool_kernel_flag(p)
    assert apply_pool_kernel_flag(p.parse_args([])) == {"auto_pool_kernel": False}
    assert streamvggt_patch.AUTO_USES_POOL_KERNEL is False
    assert apply_pool_kernel_flag(p.parse_args(["--auto-pool-kernel"])) == {"auto_pool_kernel": True}
    assert streamvggt_patch.AUTO_USES_POOL_KERNEL is True
