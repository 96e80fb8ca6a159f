"""Many streams on one GPU: aggregate throughput of ``stream_many`` with 1, 2, 4, 8 lanes.

The full model as users run it (StreamVGGT with random weights, every head; aggregator under bf16 autocast,
heads in fp32), the README's options (``mid_capacity=16, num_anchors=4``), the batched step replayed as CUDA
graphs, the same kernels and compile settings for every lane count. Each lane gets its own stream (a
window of the synthetic camera sweep of ``fvkv drift``, one frame offset per lane) of ``--frames`` frames,
so all lanes run side by side for the whole run. Per lane count: the median step time (= each lane's frame
latency), aggregate frames/s (lanes x 1000 / step ms) and its ratio to one lane, the K/V pool bytes and
the peak memory. A ``stream`` row times the one-stream ``stream()`` beside ``lanes=1``.

``--churn-steps N`` adds the join-and-leave run: ``--churn-sources`` (16) sources of random lengths
(``--churn-lengths``) through ``--churn-lanes`` lanes for at most N steps, the allocated memory sampled every
50 steps (it must stay flat), and the first ``--check-frames`` frames of ``--check-sources`` sources compared
with their solo ``stream()`` run (largest relative L2 error per output, bf16 on the GPU).

``--model-size tiny`` runs everything on a 2-block StreamVGGT (70x56 frames), on the CPU when there is no
GPU (eager, no graphs): the smoke test of the benchmark itself, not a timing.

Usage: STREAMVGGT_SRC=.third_party/src python benchmarks/bench_lanes.py --lanes 1,2,4,8 --frames 200
       STREAMVGGT_SRC=.third_party/src python benchmarks/bench_lanes.py --model-size tiny --frames 8 --lanes 1,2
Writes benchmarks/results/lanes_<gpu>_<date>.csv and .json (rows tagged with GPU, versions and date).
"""

from __future__ import annotations

import argparse
import gc
import json
import random
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402
from _common import RESULTS_DIR, add_retention_flags, environment, results_path, retention_of, write_csv  # noqa: E402
from _common import gib as _gib
from _common import streamvggt_on_path as _src_on_path
from _common import sync as _sync

OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def _fresh(device: torch.device) -> None:
    """Free what the previous run left (its graphs and pools) so each run's peak memory is its own."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


#: How far the bytes the churn run's live tensors requested may move between samples and still count as flat:
#: far below anything that leaks (one lane frame's outputs are 4.9 MB at 518x392, one frame slot of K/V ~100 MB)
#: and above the lane masks LaneRunner makes once per join pattern (at most 2**lanes of 512 B).
FLAT_TOLERANCE_BYTES = 1 << 20


def memory_flat(samples: list[dict]) -> bool | None:
    """Whether a churn run's memory is flat: it does not grow with steps or joins.

    ``samples`` are taken at the same point of a step (its first result), after the first one (captures, first
    joins). Flat: the bytes the live tensors requested stay within ``FLAT_TOLERANCE_BYTES`` of each other and the
    allocator reserves no new segment. ``memory_allocated`` is not compared: it counts whole cached blocks (a
    block over 1 MiB is reused without a split when less than 1 MiB would be left), so the same live tensors read
    up to about 1 MiB apart per large block depending on where they landed (the 2026-12-21 churn run's 1.6 MB).
    None without two samples (the CPU).
    """
    if len(samples) < 2:
        return None
    requested = [m["requested_bytes"] for m in samples]
    reserved = [m["reserved_bytes"] for m in samples]
    return max(requested) - min(requested) <= FLAT_TOLERANCE_BYTES and max(reserved) <= reserved[0]


def _options(args) -> dict:
    retention = retention_of(args)
    return {"mid_capacity": retention.mid_capacity, "num_anchors": retention.num_anchors}


def time_lanes(model, video, lanes: int, args, device) -> dict:
    """``stream_many`` over ``lanes`` streams of ``args.frames`` frames: per-step wall ms and memory."""
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv
    from fvkv.integrations.streamvggt.lanes import LaneRunner

    _fresh(device)
    handle = apply_fvkv_to_streamvggt(model, **_options(args))
    sources = [video[i : i + args.frames] for i in range(lanes)]
    graph = device.type == "cuda" and not args.no_cuda_graph
    runner = LaneRunner(model, handle, sources, lanes=lanes, outputs=OUTPUTS, device=device, cuda_graph=graph)
    steps_ms, seen = [], 0
    _sync(device)
    t0 = time.perf_counter()
    for _ in runner:  # every lane runs for the whole run: a step is `lanes` consecutive results
        seen += 1
        if seen % lanes == 0:
            _sync(device)
            now = time.perf_counter()
            steps_ms.append((now - t0) * 1e3)
            t0 = now
    timed = steps_ms[args.skip_steps :] or steps_ms[-1:]
    step_ms = statistics.median(timed)
    out = {
        "mode": "lanes",
        "lanes": lanes,
        "steps": len(steps_ms),
        "steps_timed": len(timed),
        "step_ms": round(step_ms, 3),
        "lane_frame_ms": round(step_ms, 3),
        "frames_per_s": round(lanes * 1e3 / step_ms, 2),
        "first_step_ms": round(steps_ms[0], 3),
        "cache_bytes": handle.cache.nbytes(),
        "cache_bytes_per_lane": handle.cache.nbytes() // lanes,
        "camera_cache_bytes": handle.camera.nbytes() if handle.camera is not None else None,
        "peak_gib": _gib(torch.cuda.max_memory_allocated(device)) if device.type == "cuda" else None,
        "cuda_graph": graph,
        "replays": dict(runner.graphed.replays) if runner.graphed else None,
        "eager_steps": runner.graphed.eager_steps if runner.graphed else len(steps_ms),
        "step_ms_series": [round(x, 3) for x in steps_ms],
    }
    del runner
    revert_fvkv(model)
    return out


def time_stream(model, video, args, device) -> dict:
    """The one-stream ``stream()`` on lane 0's frames, timed the same way (the baseline beside lanes=1)."""
    from fvkv.integrations.streamvggt import stream

    _fresh(device)
    graph = device.type == "cuda" and not args.no_cuda_graph
    results = stream(model, video[: args.frames], outputs=OUTPUTS, cuda_graph=graph, progress=False, **_options(args))
    frames_ms = []
    _sync(device)
    t0 = time.perf_counter()
    for _ in results:
        _sync(device)
        now = time.perf_counter()
        frames_ms.append((now - t0) * 1e3)
        t0 = now
    timed = frames_ms[args.skip_steps :] or frames_ms[-1:]
    step_ms = statistics.median(timed)
    return {
        "mode": "stream",
        "lanes": 1,
        "steps": len(frames_ms),
        "steps_timed": len(timed),
        "step_ms": round(step_ms, 3),
        "lane_frame_ms": round(step_ms, 3),
        "frames_per_s": round(1e3 / step_ms, 2),
        "first_step_ms": round(frames_ms[0], 3),
        "peak_gib": _gib(torch.cuda.max_memory_allocated(device)) if device.type == "cuda" else None,
        "cuda_graph": graph,
        "step_ms_series": [round(x, 3) for x in frames_ms],
    }


def churn(model, video, args, device) -> dict:
    """Sources of random lengths through a few lanes: memory over the run, sampled outputs vs solo runs."""
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream
    from fvkv.integrations.streamvggt.lanes import LaneRunner

    _fresh(device)
    rng = random.Random(19)
    low, high = (int(x) for x in args.churn_lengths.split(","))
    lengths = [rng.randint(low, high) for _ in range(args.churn_sources)]
    starts = [rng.randint(0, len(video) - n) for n in lengths]
    sources = [video[s : s + n] for s, n in zip(starts, lengths)]
    handle = apply_fvkv_to_streamvggt(model, **_options(args))
    graph = device.type == "cuda" and not args.no_cuda_graph
    runner = LaneRunner(
        model, handle, sources, lanes=args.churn_lanes, outputs=OUTPUTS, device=device, cuda_graph=graph
    )
    check = set(range(args.check_sources))
    kept = {i: [] for i in check}
    memory, last_step = [], -1
    t0 = time.perf_counter()
    for index, frame, out in runner:
        if index in check and frame < args.check_frames:
            kept[index].append({k: out[k].float().cpu() for k in OUTPUTS})
        if runner.steps != last_step and runner.steps % 50 == 0 and device.type == "cuda":
            stats = torch.cuda.memory_stats(device)
            memory.append(
                {
                    "step": runner.steps,
                    "allocated_gib": _gib(stats["allocated_bytes.all.current"]),
                    "requested_bytes": stats["requested_bytes.all.current"],
                    "reserved_bytes": stats["reserved_bytes.all.current"],
                }
            )
        last_step = runner.steps
        if runner.steps >= args.churn_steps:
            break
    _sync(device)
    wall = time.perf_counter() - t0
    result = {
        "mode": "churn",
        "lanes": args.churn_lanes,
        "steps": runner.steps,
        "frames": runner.frames,
        "joins": runner.joins,
        "lengths": lengths,
        "frames_per_s": round(runner.frames / wall, 2),
        "cuda_graph": graph,
        "replays": dict(runner.graphed.replays) if runner.graphed else None,
        "eager_steps": runner.graphed.eager_steps if runner.graphed else runner.steps,
        "memory": memory,
        "memory_flat": memory_flat(memory[1:]),
        "requested_spread_bytes": (
            max(m["requested_bytes"] for m in memory[1:]) - min(m["requested_bytes"] for m in memory[1:])
            if len(memory) > 1
            else None
        ),
        "peak_gib": _gib(torch.cuda.max_memory_allocated(device)) if device.type == "cuda" else None,
    }
    del runner
    revert_fvkv(model)
    errors = {}
    for i in sorted(check):
        if not kept[i]:
            continue
        solo = stream(
            model, sources[i][: len(kept[i])], outputs=OUTPUTS, cuda_graph=graph, progress=False, **_options(args)
        )
        worst = {}
        for got, r in zip(kept[i], solo):
            for k in OUTPUTS:
                want = r[k].float().cpu()
                rel = float((got[k] - want).norm() / want.norm().clamp_min(1e-30))
                worst[k] = max(worst.get(k, 0.0), rel)
        errors[str(i)] = worst
    result["vs_solo_max_rel_l2"] = errors
    result["vs_solo_worst"] = max((v for e in errors.values() for v in e.values()), default=None)
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--lanes", default="1,2,4,8", help="lane counts to time, comma-separated")
    p.add_argument("--frames", type=int, default=200, help="frames per lane (steps of each run)")
    p.add_argument("--skip-steps", type=int, default=40, help="first steps left out of the median (warm-up, capture)")
    p.add_argument("--model-size", choices=("full", "tiny"), default="full")
    add_retention_flags(p, ("mid_capacity", "anchors"))
    p.add_argument("--no-cuda-graph", action="store_true", help="eager steps (the CPU always runs eagerly)")
    p.add_argument("--no-stream-baseline", action="store_true", help="skip the one-stream stream() row")
    p.add_argument("--churn-steps", type=int, default=0, help="steps of the join-and-leave run (0: none)")
    p.add_argument("--churn-lanes", type=int, default=4)
    p.add_argument("--churn-sources", type=int, default=16, help="sources of the churn run")
    p.add_argument("--churn-lengths", default="10,300", help="min,max frames of each churn source")
    p.add_argument("--check-sources", type=int, default=3, help="churn sources compared with their solo run")
    p.add_argument("--check-frames", type=int, default=30, help="frames of each compared source")
    _common.add_pool_kernel_flag(p)
    p.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    args = p.parse_args(argv)
    lane_counts = [int(x) for x in args.lanes.split(",") if x.strip()]
    if not lane_counts or min(lane_counts) < 1:
        p.error(f"--lanes must list lane counts >= 1, got {args.lanes!r}")
    if args.frames < 1:
        p.error(f"--frames must be >= 1, got {args.frames}")
    if not torch.cuda.is_available() and args.model_size != "tiny":
        print("bench_lanes: the full model needs a CUDA device; --model-size tiny runs on the CPU", file=sys.stderr)
        return 2
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True  # the heads' fp32 matmuls and convolutions, as StreamVGGT runs
        torch.backends.cudnn.allow_tf32 = True
    _src_on_path()
    from fvkv.diagnostics.stand_ins import VIDEO_SIZES, random_streamvggt, synthetic_video

    model = random_streamvggt(args.model_size, device=device, seed=0)
    length = max(args.frames + max(lane_counts), 1)
    if args.churn_steps:
        length = max(length, int(args.churn_lengths.split(",")[1]))
    video = synthetic_video(length, *VIDEO_SIZES[args.model_size], seed=0).to(device)
    env = environment()
    head = {"model_size": args.model_size, **_options(args)}
    head.update(_common.apply_pool_kernel_flag(args))
    rows = []
    with torch.no_grad():
        if not args.no_stream_baseline:
            rows.append({**head, **time_stream(model, video, args, device)})
        for lanes in lane_counts:
            rows.append({**head, **time_lanes(model, video, lanes, args, device)})
            print(
                f"bench_lanes: {lanes} lane(s): {rows[-1]['frames_per_s']} frames/s, "
                f"{rows[-1]['lane_frame_ms']} ms per lane frame",
                flush=True,
            )
        one = next((r["frames_per_s"] for r in rows if r["mode"] == "lanes" and r["lanes"] == 1), None)
        for r in rows:
            r["speedup_vs_1_lane"] = round(r["frames_per_s"] / one, 3) if one else None
        if args.churn_steps:
            rows.append({**head, **churn(model, video, args, device)})
    rows = [{**r, **env} for r in rows]
    json_path = results_path("lanes", env, ".json", args.out_dir)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(rows, indent=1))
    flat = [{k: v for k, v in r.items() if not isinstance(v, (list, dict))} for r in rows]
    csv_path = write_csv(results_path("lanes", env, ".csv", args.out_dir), flat)
    for r in flat:
        print(json.dumps(r))
    print(f"bench_lanes: wrote {csv_path} and {json_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
