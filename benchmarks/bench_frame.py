"""One StreamVGGT frame by part, its numerics against the model's own bf16 error, and frame 1's compile time.

Three measurements of what ``stream()`` runs by default (bf16 autocast, compiled blocks, the pool kernel,
CUDA-graph replay), each a section of one JSON file ``frame_<gpu>_<date>.json`` (and a CSV of the parts):

``parts``     A stream with the README's options (``mid_capacity=16, num_anchors=4``) runs ``--warm`` frames,
              then ``--timed`` frames with each part between CUDA events: patch embed, frame blocks, global blocks
              (their dense work), global attention (cache write + attention), camera head, depth head, point
              head and the cache's ``end_frame``. A long ``torch.cuda._sleep`` ahead of each timed frame lets
              the host queue the whole frame first, so the events see GPU time, not launch gaps. The parts run
              compiled but unfused (one compiled function per part): their sum is compared with the fused
              replay's time, measured in the same run. FLOPs: the linear layers' and attentions' counts from the
              modules' shapes (blocks, patch embed), ``torch.utils.flop_counter`` for the heads; TFLOP/s against
              a bf16 matrix product measured in the same run.
``numerics``  ``--check-frames`` frames through StreamVGGT's own loop in fp32 (TF32 off; the reference), its own
              loop under bf16 autocast, and ``stream()`` with its defaults and a capacity that evicts nothing;
              per output the relative L2 error against the reference, and the ratio fast / own (the issue's
              bound: <= 1.25).
``compile``   Frame 1's wall time (the eager first frame, compiling, capturing) in a fresh process with an empty
              inductor cache (cold) and again with the cache it left (warm).

Usage: ``python benchmarks/bench_frame.py --sections parts,numerics,compile --out-dir DIR`` (CUDA; ``--size tiny``
runs the tiny random model, on the CPU too, for a smoke test).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from _common import (
    add_compile_heads_flag,
    add_retention_flags,
    apply_compile_heads_flag,
    environment,
    results_path,
    retention_of,
    streamvggt_on_path,
    write_csv,
)

PARTS = (
    "embed",
    "frame_blocks",
    "global_blocks",
    "attention",
    "camera_head",
    "depth_head",
    "point_head",
    "end_frame",
)
HEAD_PARTS = ("camera_head", "depth_head", "point_head")
OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def _device(args) -> torch.device:
    return torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))


def _model_and_video(args, device, frames: int):
    from fvkv.diagnostics.stand_ins import VIDEO_SIZES, random_streamvggt, synthetic_video

    model = random_streamvggt(args.size, device=device, seed=0)
    video = synthetic_video(frames, *VIDEO_SIZES[args.size], seed=0).to(device)
    return model, video


def _sync(device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_peak_tflops(device, dtype: torch.dtype = torch.bfloat16) -> float | None:
    """8192^3 matrix products of ``dtype`` on random data, TFLOP/s (median of 10 after 3 warm-ups); None off CUDA.

    float32 runs in full fp32 (TF32 off): the peak of the heads' default precision.
    """
    if device.type != "cuda":
        return None
    from fvkv.integrations._precision import strict_fp32

    a, b = (torch.randn(8192, 8192, device=device, dtype=dtype) for _ in range(2))
    with strict_fp32():
        for _ in range(3):
            a @ b
        times = []
        for _ in range(10):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            a @ b
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 1e3)
    return 2 * 8192**3 / statistics.median(times) / 1e12


def _linear_flops(module, tokens: int) -> int:
    return sum(2 * tokens * m.in_features * m.out_features for m in module.modules() if isinstance(m, torch.nn.Linear))


def block_flops(model, batch: int, tokens: int, valid_slots: list[int]) -> dict[str, int]:
    """FLOPs of the patch embed, frame blocks, global blocks' dense work and global attention, from shapes."""
    agg = model.aggregator
    C = agg.global_blocks[0].attn.num_heads * agg.global_blocks[0].attn.head_dim
    flops = {"frame_blocks": 0, "global_blocks": 0, "attention": 0}
    for block in agg.frame_blocks:
        flops["frame_blocks"] += batch * (_linear_flops(block, tokens) + 4 * tokens * tokens * C)
    for block, slots in zip(agg.global_blocks, valid_slots):
        flops["global_blocks"] += batch * _linear_flops(block, tokens)
        flops["attention"] += batch * 4 * tokens * slots * tokens * C
    embed = agg.patch_embed
    patches = tokens - agg.patch_start_idx
    embed_tokens = patches + 1 + getattr(embed, "num_register_tokens", 0)  # DINOv2: its class and register tokens
    e = _linear_flops(embed, embed_tokens)
    for block in getattr(embed, "blocks", []):
        attn = block.attn
        e += 4 * embed_tokens * embed_tokens * attn.num_heads * (attn.qkv.in_features // attn.num_heads)
    conv = [m for m in embed.modules() if isinstance(m, torch.nn.Conv2d)]
    e += sum(2 * patches * m.out_channels * m.in_channels * m.kernel_size[0] * m.kernel_size[1] for m in conv)
    flops["embed"] = batch * e
    return flops


class PartTimer:
    """``part(name)`` context managers that record CUDA events (or host time off CUDA) around each part."""

    def __init__(self, device):
        self.device = device
        self.marks: list[tuple[str, object, object]] = []

    @contextlib.contextmanager
    def __call__(self, name: str):
        if self.device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            yield
            end.record()
        else:
            start = time.perf_counter()
            yield
            end = time.perf_counter()
        self.marks.append((name, start, end))

    def totals_ms(self) -> dict[str, float]:
        _sync(self.device)
        totals = dict.fromkeys(PARTS, 0.0)
        for name, start, end in self.marks:
            ms = start.elapsed_time(end) if self.device.type == "cuda" else (end - start) * 1e3
            totals[name] = totals.get(name, 0.0) + ms
        self.marks = []
        return totals


def _layer_flops(module, inputs, output) -> int:
    """Multiply-adds x 2 of one linear or convolution call (the heads' arithmetic)."""
    if isinstance(module, torch.nn.Linear):
        return 2 * output.numel() * module.in_features
    if isinstance(module, torch.nn.ConvTranspose2d):
        kh, kw = module.kernel_size
        return 2 * inputs[0].numel() * module.out_channels * kh * kw // module.groups
    kh, kw = module.kernel_size
    return 2 * output.numel() * module.in_channels * kh * kw // module.groups


def head_flops(model, step, image) -> dict[str, int]:
    """FLOPs of the camera, depth and point heads of one frame, from forward hooks on their layers (a rehearsal)."""
    counts = {}
    layers = (torch.nn.Linear, torch.nn.Conv2d, torch.nn.ConvTranspose2d)
    hooks = []
    for part, name in (("camera_head", "camera_head"), ("depth_head", "depth_head"), ("point_head", "point_head")):
        counts[part] = 0
        for module in getattr(model, name).modules():
            if isinstance(module, layers):

                def hook(module, inputs, output, part=part):
                    counts[part] += _layer_flops(module, inputs, output)

                hooks.append(module.register_forward_hook(hook))
    try:
        with step.rehearsal(), torch.no_grad():
            step(image)
    finally:
        for h in hooks:
            h.remove()
    return counts


def _lanes(video: torch.Tensor, t: int, lanes: int) -> torch.Tensor:
    """Frame ``t`` of ``video`` in every one of ``lanes`` lanes: [lanes, 3, H, W] (the same work in each row)."""
    return video[t][None].expand(lanes, *video.shape[1:]).contiguous()


def section_parts(args, device) -> dict:
    from fvkv._spec import Tier
    from fvkv.integrations._compile import compile_enabled
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt
    from fvkv.integrations.streamvggt.graph import GraphedFrameStep
    from fvkv.integrations.streamvggt.step import FrameStep
    from fvkv.integrations.streamvggt.stream_setup import frame_setup

    frames = args.warm + args.timed + args.replays
    model, video = _model_and_video(args, device, frames)
    # check_finite="never": an eager update checks new keys until the pool is full (a host sync per layer), and with
    # anchors it may never fill; the timed frames must not wait on the host (replays never check).
    handle = apply_fvkv_to_streamvggt(model, retention=retention_of(args).replace(check_finite="never"))
    outputs = OUTPUTS
    cuda = device.type == "cuda"
    _, amp, heads = frame_setup(model, handle, outputs, device, cuda, None)
    heads_dtype = torch.bfloat16 if args.heads_dtype == "bf16" else None
    B = args.batch
    step = FrameStep(
        model, handle, (B, *video.shape[1:]), device, amp, heads,
        compile=compile_enabled(args.compile, device), heads_dtype=heads_dtype,
    )  # fmt: skip
    step.new_stream()
    runner = GraphedFrameStep(step) if cuda else step
    timer = PartTimer(device)
    per_frame, replay_ms = [], []
    t = 0
    with torch.no_grad():
        for t in range(args.warm):
            runner(_lanes(video, t, B))
        for t in range(args.warm, args.warm + args.timed):
            step.part = timer
            if cuda:
                torch.cuda._sleep(int(args.sleep_cycles))  # the host queues the whole frame while the GPU sleeps
            step(_lanes(video, t, B))
            step.part = None
            per_frame.append(timer.totals_ms())
        for t in range(args.warm + args.timed, frames):  # the fused frame as stream() replays it
            if cuda:
                start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
                runner(_lanes(video, t, B))
                end.record()
                end.synchronize()
                replay_ms.append(start.elapsed_time(end))
            else:
                begin = time.perf_counter()
                runner(_lanes(video, t, B))
                replay_ms.append((time.perf_counter() - begin) * 1e3)
        cache = handle.cache
        valid = [int((cache.frame_ids(layer)[0] >= 0).sum()) + 1 for layer in range(cache.cfg.num_layers)]
        counted = head_flops(model, step, _lanes(video, t, B))
    ms = {name: statistics.median(f[name] for f in per_frame) for name in PARTS}
    tokens = cache.cfg.tokens_per_frame
    flops = {**block_flops(model, B, tokens, valid), **counted, "end_frame": 0}
    peak = matmul_peak_tflops(device)
    # The heads run in fp32 by default: their own ceiling is the fp32 peak, not the bf16 one.
    fp32_peak = matmul_peak_tflops(device, torch.float32) if heads_dtype is None else None
    rows = []
    for name in PARTS:
        tflops = flops.get(name, 0) / (ms[name] / 1e3) / 1e12 if ms[name] > 0 else None
        own_fp32 = name in HEAD_PARTS and fp32_peak is not None and tflops is not None
        rows.append(
            {
                "part": name,
                "ms": round(ms[name], 3),
                "gflop": round(flops.get(name, 0) / 1e9, 2),
                "tflops": None if tflops is None else round(tflops, 1),
                "of_bf16_peak": None if tflops is None or peak is None else round(tflops / peak, 3),
                "of_fp32_peak": round(tflops / fp32_peak, 3) if own_fp32 else None,
            }
        )
    replay = statistics.median(replay_ms) if replay_ms else None
    return {
        "options": {
            "mid_capacity": retention_of(args).mid_capacity,
            "num_anchors": retention_of(args).num_anchors,
            "heads_dtype": args.heads_dtype,
        },
        "lanes": B,
        "compile": compile_enabled(args.compile, device),
        "attention": handle.attention,
        "valid_slots_per_layer": valid,
        "bf16_matmul_peak_tflops": None if peak is None else round(peak, 1),
        "fp32_matmul_peak_tflops": None if fp32_peak is None else round(fp32_peak, 1),
        "parts": rows,
        "parts_sum_ms": round(sum(ms.values()), 3),
        "fused_replay_ms": None if replay is None else round(replay, 3),
        "lane_frames_per_s": None if not replay else round(B * 1e3 / replay, 1),
        "total_gflop": round(sum(flops.values()) / 1e9, 1),
        "anchors_held": int((cache.slot_tiers(0) == Tier.ANCHOR).sum()),
    }


def _timeline(trace: Path) -> dict:
    """Busy and idle GPU time of one profiled replay from its chrome trace: span, kernel time, largest gaps."""
    events = json.loads(trace.read_text())["traceEvents"]
    kernels = sorted(
        (e["ts"], e["ts"] + e["dur"], e["name"]) for e in events if e.get("cat") == "kernel" and "dur" in e
    )
    if not kernels:
        return {}
    gaps, end = [], kernels[0][1]
    for (start, stop, name), (_, _, before) in zip(kernels[1:], kernels[:-1]):
        if start > end:
            gaps.append((start - end, before[:60], name[:60]))
        end = max(end, stop)
    busy = sum(stop - start for start, stop, _ in kernels)
    gaps.sort(reverse=True)
    by_name: dict[str, list[float]] = {}
    for start, stop, name in kernels:
        by_name.setdefault(name, []).append(stop - start)
    top = sorted(by_name.items(), key=lambda item: -sum(item[1]))[:30]
    return {
        "kernels": len(kernels),
        "span_ms": round((end - kernels[0][0]) / 1e3, 3),
        "kernel_ms": round(busy / 1e3, 3),
        "idle_ms": round(sum(g for g, _, _ in gaps) / 1e3, 3),
        "gaps_over_5us": sum(1 for g, _, _ in gaps if g > 5),
        "largest_gaps_us": [[round(g, 1), a, b] for g, a, b in gaps[:8]],
        # Which kernels the frame's time goes to (names tell the precision: tf32, bf16, f32 FFMA ...).
        "top_kernels": [
            {"name": name[:160], "calls": len(durs), "ms": round(sum(durs) / 1e3, 3)} for name, durs in top
        ],
    }


def section_replay(args, device) -> dict:
    """Host and GPU time of replayed frames, warm-up and steady program, and the GPU timeline of one of each."""
    from torch.profiler import ProfilerActivity, profile

    from fvkv.integrations.streamvggt import stream

    frames = args.warm + 30
    model, video = _model_and_video(args, device, frames)
    M = retention_of(args).mid_capacity
    gen = stream(model, video, outputs=OUTPUTS, cuda_graph=True, progress=False, mid_capacity=M)
    result = {"num_anchors": 0, "mid_capacity": M}
    traces = Path(tempfile.mkdtemp(prefix="fvkv-trace-"))
    with torch.no_grad():
        next(gen)
        for t in range(1, frames):
            phase = "steady" if t > M + 2 else "warmup"
            profiled = t in (5, frames - 5)
            _sync(device)
            host = time.perf_counter()
            if profiled:
                with profile(activities=[ProfilerActivity.CUDA]) as prof:
                    next(gen)
                    _sync(device)
                prof.export_chrome_trace(str(traces / f"{phase}.json"))
                result[f"{phase}_timeline"] = _timeline(traces / f"{phase}.json")
                continue
            next(gen)
            issued = time.perf_counter()
            _sync(device)
            done = time.perf_counter()
            result.setdefault(f"{phase}_host_ms", []).append(round((issued - host) * 1e3, 3))
            result.setdefault(f"{phase}_wall_ms", []).append(round((done - host) * 1e3, 3))
        # Throughput without a sync between frames: the host may run ahead of the device.
        list(gen)
    for key in [k for k in result if k.endswith("_ms") and isinstance(result[k], list)]:
        result[key] = round(statistics.median(result[key]), 3)
    return result


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    a, b = a.double(), b.double()
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def _own_loop(model, video, device, amp: bool) -> list[dict]:
    """StreamVGGT's own streaming loop (its ``inference`` calls), every head in fp32; amp: aggregator in bf16."""
    agg, cam = model.aggregator, model.camera_head
    past, past_cam = [None] * agg.depth, [None] * cam.trunk_depth
    results = []
    for i in range(video.shape[0]):
        images = video[i][None, None]
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            tokens, start, past = agg(images, past_key_values=past, use_cache=True, past_frame_idx=i)
            with torch.autocast(device.type, enabled=False):
                poses, past_cam = cam(tokens, past_key_values_camera=past_cam, use_cache=True)
                depth, depth_conf = model.depth_head(tokens, images=images, patch_start_idx=start)
                points, points_conf = model.point_head(tokens, images=images, patch_start_idx=start)
        results.append(
            {
                "pose_enc": poses[-1][:, 0].float(),
                "depth": depth[:, 0, ..., 0].float(),
                "depth_conf": depth_conf[:, 0].float(),
                "world_points": points[:, 0].float(),
                "world_points_conf": points_conf[:, 0].float(),
            }
        )
    return results


def section_numerics(args, device) -> dict:
    from fvkv.integrations._precision import strict_fp32
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream

    n = args.check_frames
    model, video = _model_and_video(args, device, n)
    cuda = device.type == "cuda"
    with torch.no_grad():
        with strict_fp32():
            reference = _own_loop(model, video, device, amp=False)
        own = _own_loop(model, video, device, amp=cuda)
        variants = {}
        for name, attention, options in (
            ("fvkv_default", "auto", {}),
            ("fvkv_uncompiled", "auto", {"compile": False}),
            ("fvkv_sdpa", "sdpa", {}),
            ("fvkv_heads_bf16", "auto", {"heads_dtype": torch.bfloat16}),
        ):
            handle = apply_fvkv_to_streamvggt(model, mid_capacity=n)  # nothing is evicted
            handle.attention = attention
            variants[name] = list(stream(model, video, outputs=OUTPUTS, cuda_graph=cuda, progress=False, **options))
            revert_fvkv(model)
    errors = {"own_bf16": {}}
    for key in OUTPUTS:
        ref = torch.cat([r[key] for r in reference])
        errors["own_bf16"][key] = _rel(torch.cat([r[key] for r in own]), ref)
        for name, runs in variants.items():
            errors.setdefault(name, {})[key] = _rel(torch.cat([r[key].float() for r in runs]), ref)
    ratios = {  # None where the model's own bf16 run has no error (on the CPU: no autocast)
        name: {
            key: round(errors[name][key] / own, 3) if (own := errors["own_bf16"][key]) > 0 else None for key in OUTPUTS
        }
        for name in variants
    }
    return {
        "frames": n,
        "reference": "StreamVGGT's own loop in fp32, TF32 off",
        "rel_l2": {name: {k: float(f"{v:.3e}") for k, v in e.items()} for name, e in errors.items()},
        "ratio_to_own_bf16": ratios,
        "bound": 1.25,
    }


def first_frame_seconds(args, device) -> float:
    """Wall seconds of frame 1 of ``stream()`` with its defaults (a child process's measurement)."""
    from fvkv.integrations.streamvggt import stream

    model, video = _model_and_video(args, device, 3)
    gen = stream(model, video, outputs=OUTPUTS, cuda_graph=device.type == "cuda", progress=False)
    _sync(device)
    begin = time.perf_counter()
    with torch.no_grad():
        next(gen)
        _sync(device)
        seconds = time.perf_counter() - begin
        list(gen)
    return seconds


def section_compile(args, device) -> dict:
    cache_dir = tempfile.mkdtemp(prefix="fvkv-inductor-")
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache_dir, "TRITON_CACHE_DIR": os.path.join(cache_dir, "triton")}
    result = {}
    for run in ("cold", "warm"):
        command = [sys.executable, __file__, "--first-frame", "--size", args.size]
        if args.device:
            command += ["--device", args.device]
        out = subprocess.run(command, env=env, capture_output=True, text=True, timeout=args.compile_timeout)
        if out.returncode != 0:
            result[run] = {"error": out.stderr.strip().splitlines()[-1:]}
            continue
        result[run] = {"frame1_s": round(float(out.stdout.strip().splitlines()[-1]), 2)}
    result["inductor_cache"] = "a fresh TORCHINDUCTOR_CACHE_DIR (and TRITON_CACHE_DIR) for cold, the same for warm"
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sections", default="parts,numerics,compile")
    p.add_argument("--size", choices=("full", "tiny"), default="full")
    p.add_argument("--device", default=None)
    add_retention_flags(p, ("mid_capacity", "anchors"))
    p.add_argument("--warm", type=int, default=24, help="frames before the timed ones (the pool fills)")
    p.add_argument("--timed", type=int, default=5)
    p.add_argument("--batch", type=int, default=1, help="parts: lanes of the batched step (one frame in each)")
    p.add_argument("--replays", type=int, default=10)
    p.add_argument("--sleep-cycles", type=float, default=4e8)
    p.add_argument("--compile", default="true", choices=("true", "false", "always"))
    p.add_argument("--heads-dtype", choices=("fp32", "bf16"), default="fp32")
    add_compile_heads_flag(p)
    p.add_argument("--check-frames", type=int, default=8)
    p.add_argument("--compile-timeout", type=int, default=240)
    p.add_argument("--first-frame", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out-dir", type=Path, default=None)
    args = p.parse_args(argv)
    args.compile = {"true": True, "false": False}.get(args.compile, args.compile)
    heads_tag = apply_compile_heads_flag(args)
    streamvggt_on_path()
    device = _device(args)
    if args.first_frame:
        print(first_frame_seconds(args, device))
        return 0
    env = environment()
    result = {**env, "size": args.size, **heads_tag}
    sections = {
        "parts": section_parts,
        "numerics": section_numerics,
        "compile": section_compile,
        "replay": section_replay,
    }
    for name in args.sections.split(","):
        begin = time.perf_counter()
        result[name] = sections[name](args, device)
        result[name]["wall_s"] = round(time.perf_counter() - begin, 1)
        print(name, json.dumps(result[name]), flush=True)
        if args.out_dir is not None:
            args.out_dir.mkdir(parents=True, exist_ok=True)
            results_path("frame", env, ".json", args.out_dir).write_text(json.dumps(result, indent=1))
            if name == "parts":
                rows = [{**row, **env} for row in result["parts"]["parts"]]
                write_csv(results_path("frame-parts", env, ".csv", args.out_dir), rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
