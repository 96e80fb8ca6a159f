"""The full StreamVGGT in bench_stream's full-* modes: fvkv's ``stream()`` as ``fvkv stream`` runs it, and
StreamVGGT's own inference loop.

Every head runs (camera, depth and point heads in fp32 with convolutions on TF32, the aggregator under bf16
autocast, as StreamVGGT's own inference runs), with random weights, on the smooth synthetic camera sweep of
``fvkv drift``; every mode sees the same frames. Measured per frame: wall ms, allocated memory, peak memory at
frame 100 and at the end, the GPU time and costliest kernels of one profiled frame (CUDA only), the anchors the
cache holds (fvkv) or the frames StreamVGGT's cache holds (its own loop), and for fvkv the outputs of the CUDA-graph
(and optionally compiled) stream against the eager stream.

  run_full_fvkv        ``fvkv.integrations.streamvggt.stream()`` with the README's options (full-fvkv-anchors,
                       full-fvkv) or with its blocks uncompiled (full-fvkv-uncompiled)
  run_full_streamvggt  StreamVGGT's own loop, its cache unbounded (full-unbounded) or sliced to M frames (full-fifo)

Also here, since bench_stream's other modes share them: the checkpoint medians (``_record``), the steady-state
median (``_steady``); StreamVGGT's source goes on ``sys.path`` through ``_common``. The command line, the mode
dispatch and the results are bench_stream's (``python benchmarks/bench_stream.py --mode full-fvkv ...``).
"""

from __future__ import annotations

import json
import statistics
import time

import torch
from _common import dynamo_stats, retention_of
from _common import gib as _gib
from _common import streamvggt_on_path as _src_on_path
from _common import sync as _sync

CHECKPOINTS = (1, 10, 50, 100, 500, 1000, 2000)
FULL_OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def _record(lat: list[float], mem: list[float], profiled: int) -> dict:
    """Median wall ms of the five frames up to each checkpoint, and memory there.

    ``profiled`` (0-based) is the frame run under the profiler, whose start-up costs seconds: it is left
    out of every window, so a checkpoint's latency is a plain frame's.
    """
    at = {}
    for c in CHECKPOINTS:
        if c <= len(lat):
            first = max(0, c - 5)
            window = [x for i, x in enumerate(lat[first:c], first) if i != profiled] or lat[c - 1 : c]
            at[c] = {
                "ms": round(statistics.median(window), 2),
                "mem_gib": None if mem[c - 1] is None else round(mem[c - 1], 3),
            }
    return at


def _device_of(args) -> torch.device:
    """``--device``, else CUDA when present; the CPU only for the tiny model (main() refuses the full one there)."""
    if args.device is not None:
        return torch.device(args.device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _profile_top(fn, rows: int = 15) -> tuple[object, float, list[dict]]:
    """Run ``fn`` under the profiler: (its return value, GPU ms of its kernels, the ``rows`` costliest kernels)."""
    from torch.profiler import ProfilerActivity, profile

    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        value = fn()
        torch.cuda.synchronize()
    events = []
    for event in prof.key_averages():
        us = getattr(event, "self_device_time_total", getattr(event, "self_cuda_time_total", 0.0))
        if us > 0:
            events.append({"kernel": event.key[:120], "ms": round(us / 1e3, 3), "calls": event.count})
    events.sort(key=lambda e: -e["ms"])
    return value, round(sum(e["ms"] for e in events), 3), events[:rows]


def _steady(lat: list[float], steady_from: int, profiled: int) -> tuple[float | None, int]:
    """Median ms over frames ``steady_from``.. (1-based; at most the second half of the run), and where it starts."""
    start = max(1, min(steady_from, len(lat) // 2 + 1))
    window = [x for i, x in enumerate(lat[start - 1 :], start - 1) if i != profiled]
    return (round(statistics.median(window), 3) if window else None), start


class _Timeline:
    """Per-frame wall ms, allocated memory and peak memory of one mode; the common fields of its result."""

    def __init__(self, device: torch.device, profile_at: int):
        self.device, self.profile_at = device, profile_at
        self.lat: list[float] = []
        self.mem: list[float | None] = []
        self.peak_at_100: float | None = None
        self.gpu_ms: float | None = None
        self.top_kernels: list[dict] = []

    def frame(self, t: int, fn):
        """Time ``fn()`` as frame ``t`` (0-based; profiled at ``profile_at`` on CUDA) and return its value."""
        _sync(self.device)
        t0 = time.perf_counter()
        if t == self.profile_at and self.device.type == "cuda":
            value, self.gpu_ms, self.top_kernels = _profile_top(fn)
        else:
            value = fn()
        _sync(self.device)
        self.lat.append((time.perf_counter() - t0) * 1e3)
        cuda = self.device.type == "cuda"
        self.mem.append(_gib(torch.cuda.memory_allocated(self.device)) if cuda else None)
        if t + 1 == 100 and cuda:
            self.peak_at_100 = _gib(torch.cuda.max_memory_allocated(self.device))
        return value

    def result(self, steady_from: int) -> dict:
        cuda = self.device.type == "cuda"
        steady, start = _steady(self.lat, steady_from, self.profile_at)
        at = _record(self.lat, self.mem, self.profile_at)
        return {
            "device": str(self.device),
            "frames": len(self.lat),
            "frame1_ms": round(self.lat[0], 3) if self.lat else None,
            "frame2_ms": round(self.lat[1], 3) if len(self.lat) > 1 else None,
            "steady_ms": steady,
            "steady_from_frame": start,
            "ms_at_100": at.get(100, {}).get("ms"),
            "at": at,
            "gpu_ms_steady": self.gpu_ms,
            "profiled_frame": self.profile_at + 1 if cuda and self.profile_at < len(self.lat) else None,
            "top_kernels": self.top_kernels,
            "peak_gib_at_100": self.peak_at_100,
            "peak_gib": _gib(torch.cuda.max_memory_allocated(self.device)) if cuda else None,
            "lat_ms": [round(x, 3) for x in self.lat],
            "mem_gib": self.mem,
        }


def _full_inputs(args, device: torch.device):
    """StreamVGGT with random weights (every head ``stream()`` runs) and the synthetic sweep, frames [T, 3, H, W].

    The sweep is made for ``--frames`` frames whatever a mode's cap, so every mode sees the same first frames.
    """
    _src_on_path()
    from fvkv.diagnostics.stand_ins import VIDEO_SIZES, random_streamvggt, synthetic_video

    model = random_streamvggt(args.model_size, device=device, seed=0)
    return model, synthetic_video(args.frames, *VIDEO_SIZES[args.model_size], seed=0)


def _relative_errors(got: list[dict], want: list[dict]) -> dict:
    """Per output: the largest ``||got - want|| / ||want||`` over frames and the largest absolute difference."""
    out = {}
    for name in want[0]:
        rel = max(float((g[name] - w[name]).norm() / w[name].norm().clamp_min(1e-30)) for g, w in zip(got, want))
        diff = max(float((g[name] - w[name]).abs().max()) for g, w in zip(got, want))
        out[name] = {"max_rel_l2": rel, "max_abs": diff}
    return out


def run_full_fvkv(args, anchors: int, compile: bool = True) -> dict:
    """fvkv's ``stream()`` as a user calls it (the README's options), timed per frame, checked against eager.

    ``compile=False``: the same stream with its blocks uncompiled (``stream(..., compile=False)``), for the
    compile's share of the frame in the same run.
    """
    from fvkv._spec import Tier
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream

    device = _device_of(args)
    model, video = _full_inputs(args, device)
    frames = min(args.frames, args.full_cap or args.frames)
    # Patched here (not by stream()) so that the handle, and so the cache's tiers, can be read afterwards.
    handle = apply_fvkv_to_streamvggt(model, retention=retention_of(args).replace(num_anchors=anchors))
    compiled_before = dynamo_stats()
    graph = device.type == "cuda"  # cuda_graph=True needs CUDA; the tiny CPU run is the eager path
    results = stream(model, video[:frames], outputs=FULL_OUTPUTS, cuda_graph=graph, progress=False, compile=compile)
    timeline = _Timeline(device, args.profile_at)
    held: list[int] = []
    kept: list[dict] = []
    with torch.no_grad():
        for t in range(frames):
            r = timeline.frame(t, lambda: next(results))
            # Read between frames, outside the timed window (the tier codes are a device tensor).
            held.append(int((handle.cache.slot_tiers(0) == Tier.ANCHOR).sum()))
            if t < args.check_frames:
                kept.append({k: r[k].float().cpu() for k in FULL_OUTPUTS})
            if args.out is not None and (t + 1) % 100 == 0:  # a mode cut by its time limit keeps its frames
                partial = {**_full_header(args, anchors, graph, handle), **timeline.result(args.steady_from)}
                args.out.write_text(json.dumps({"mode": args.mode, "cut": True, **partial}))
        results.close()
    out = {**_full_header(args, anchors, graph, handle), **timeline.result(args.steady_from)}
    tiers = [handle.cache.slot_tiers(layer) for layer in range(handle.cache.cfg.num_layers)]
    out["anchors_held_by_frame"] = held
    out["anchors_held_end"] = held[-1] if held else None
    out["anchors_held_end_by_layer"] = [int((x == Tier.ANCHOR).sum()) for x in tiers]
    out["anchor_tier_full_at"] = next((i + 1 for i, n in enumerate(held) if n >= anchors), None) if anchors else None
    out["cache_gib"] = _gib(handle.cache.nbytes())
    # The first frame compiled what it needed (its wall time is frame1_ms): this stream's own counts.
    out["compile"] = {"enabled": compile, **{name: n - compiled_before[name] for name, n in dynamo_stats().items()}}
    if kept:
        # The same stream eagerly (no graph; compiled as the stream was): what the replays must reproduce.
        eager = [
            {k: r[k].float().cpu() for k in FULL_OUTPUTS}
            for r in stream(
                model, video[: len(kept)], outputs=FULL_OUTPUTS, cuda_graph=False, progress=False, compile=compile
            )
        ]
        errors = _relative_errors(kept, eager)
        worst = max(e["max_rel_l2"] for e in errors.values())
        out["vs_eager"] = {
            "frames": len(kept),
            "tolerance_rel_l2": args.tolerance,
            "within": worst <= args.tolerance,
            "worst_rel_l2": worst,
            "by_output": errors,
        }
    revert_fvkv(model)
    return out


def _full_header(args, anchors: int, graph: bool, handle) -> dict:
    return {
        "model_size": args.model_size,
        "mid_capacity": handle.retention.mid_capacity,
        "num_anchors": anchors,
        "cuda_graph": graph,
        "anchor_options": {k: getattr(handle.retention, k) for k in ("anchor_gap", "tau_conf", "tau_novel")},
        "slots": handle.cache.cfg.num_slots,
        "frames_seen": handle.cache.frames_seen,
    }


def run_full_streamvggt(args, fifo: bool) -> dict:
    """StreamVGGT's own inference loop (``StreamVGGT.inference``'s calls, one frame at a time), every head.

    Unbounded: its ``past_key_values`` grow by one frame per step; ``fifo``: sliced to the last ``--mid-capacity``
    frames after each step. The aggregator runs under bf16 autocast and the heads in fp32, as StreamVGGT's
    evaluation scripts call ``inference``; the predictions are dropped after each frame (a user moves them out).
    """
    device = _device_of(args)
    model, video = _full_inputs(args, device)
    cap = args.fifo_cap if fifo else args.unbounded_cap
    frames = min(args.frames, cap)
    agg, cam, M = model.aggregator, model.camera_head, retention_of(args).mid_capacity
    past, past_cam = [None] * agg.depth, [None] * cam.trunk_depth
    cuda = device.type == "cuda"

    def step(i: int) -> None:
        nonlocal past, past_cam
        images = video[i].to(device)[None, None]  # [B=1, S=1, 3, H, W], as inference's frame["img"].unsqueeze(0)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cuda):
            tokens, start, past = agg(images, past_key_values=past, use_cache=True, past_frame_idx=i)
            with torch.autocast(device.type, enabled=False):
                _, past_cam = cam(tokens, past_key_values_camera=past_cam, use_cache=True)
                model.depth_head(tokens, images=images, patch_start_idx=start)
                model.point_head(tokens, images=images, patch_start_idx=start)
        if fifo:
            # The camera head's cache holds one entry per refinement iteration (4) per frame.
            past = [(k[:, :, -M:], v[:, :, -M:]) for k, v in past]
            past_cam = [(k[:, :, -4 * M :], v[:, :, -4 * M :]) for k, v in past_cam]

    timeline = _Timeline(device, args.profile_at)
    oom = None
    with torch.no_grad():
        for t in range(frames):
            try:
                timeline.frame(t, lambda t=t: step(t))
            except torch.OutOfMemoryError:
                oom = t
                break
            if args.out is not None and (t + 1) % 50 == 0:
                partial = {"model_size": args.model_size, "fifo_M": M if fifo else None, "oom_at": None}
                args.out.write_text(
                    json.dumps({"mode": args.mode, "cut": True, **partial, **timeline.result(args.steady_from)})
                )
    return {
        "model_size": args.model_size,
        "fifo_M": M if fifo else None,
        "oom_at": oom,
        # Frames the aggregator's cache holds at the end (dim 2 of its keys [B, H, frames, N, D]).
        "kv_frames_end": int(past[0][0].shape[2]) if past[0] is not None else 0,
        **timeline.result(args.steady_from),
    }
