"""End-to-end streaming benchmark: StreamVGGT (installed source, random weights) with and without fvkv.

Modes (each runs in its own process so that memory readings do not mix):
  unbounded    StreamVGGT's own cache, growing by one frame per step (until OOM or --unbounded-cap)
  fifo         StreamVGGT's cache sliced to the last M frames after every step (torch.cat + slice)
  nocache      the floor: each frame attends only to itself
  fvkv-torch   fvkv adapter, torch backend (eager frame step)
  fvkv-triton  fvkv adapter, Triton kernels (eager frame step)
  fvkv-graph   fvkv adapter, Triton kernels, the frame step replayed as a CUDA graph once the pool is full
  fvkv-graph-torch  the same CUDA graph over the torch backend (what the graph saves without the kernels)
  soak         the cache alone on synthetic K/V for --soak-frames frames (memory must not grow)
  sdpa         SDPA over P*N retained keys, 24 layers, timed alone (the attention a bounded cache must pay)

The full model as users run it (camera, depth and point heads in fp32 with convolutions on TF32, aggregator
under bf16 autocast, as StreamVGGT's own inference runs; random weights; a smooth synthetic camera sweep, the
pan over a texture of ``fvkv drift``); every mode sees the same frames:
  full-fvkv-anchors  ``fvkv.integrations.streamvggt.stream()`` with the README's options (mid_capacity=16,
                     num_anchors=4, cuda_graph=True), outputs checked against the eager stream (--check-frames)
  full-fvkv          the same with num_anchors=0
  full-fvkv-uncompiled full-fvkv with stream(..., compile=False): the blocks uncompiled, in the same run
  full-unbounded     StreamVGGT's own inference loop: its past_key_values grow by one frame per step
  full-fifo          the same loop, its cache sliced to the last --mid-capacity frames after every step
``--model-size tiny`` runs these five on a 2-block StreamVGGT (70x56 frames), on the CPU when there is no GPU:
the smoke test of the benchmark itself, not a timing.

Usage: STREAMVGGT_SRC=.third_party/src python benchmarks/bench_stream.py --all --frames 1000
       (what users run: bash benchmarks/run_gpu.sh user, or --all --modes with the full-* modes and fvkv-graph)
Writes benchmarks/results/stream_<gpu>_<date>.csv (+ .json, + .png with --plot; + _user.md, a table of the
full-* modes: frame-2 ms, steady ms/frame, ms at frame 100, anchors held, peak memory at frame 100 and last).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS_DIR,
    add_compile_heads_flag,
    add_pool_kernel_flag,
    add_retention_flags,
    apply_compile_heads_flag,
    apply_pool_kernel_flag,
    environment,
    results_path,
    retention_of,
    write_csv,
)
from bench_stream_full import (  # noqa: E402
    CHECKPOINTS,  # noqa: F401 (bench_stream.CHECKPOINTS, as before the full modes moved)
    FULL_OUTPUTS,  # noqa: F401 (read by tests as bench_stream.FULL_OUTPUTS)
    _record,
    _src_on_path,
    _steady,
    run_full_fvkv,
    run_full_streamvggt,
)

from fvkv.cli.options import retention_argv  # noqa: E402

#: The retention flags this benchmark takes (the other fields are RetentionOptions()'s).
RETENTION_FLAGS = ("mid_capacity", "anchors", "anchor_gap", "tau_conf", "tau_novel")
ALL_MODES = (
    "unbounded",
    "fifo",
    "nocache",
    "fvkv-torch",
    "fvkv-triton",
    "fvkv-graph",
    "fvkv-graph-torch",
    "sdpa",
    "soak",
    "full-fvkv-anchors",
    "full-fvkv",
    "full-fvkv-uncompiled",
    "full-unbounded",
    "full-fifo",
)
#: The full model as a user runs it (fvkv's stream(), StreamVGGT's own loop); the only modes --model-size tiny runs.
FULL_MODES = ("full-fvkv-anchors", "full-fvkv", "full-fvkv-uncompiled", "full-unbounded", "full-fifo")


def build_model(heads: bool):
    """Aggregator + camera head (+ depth head) of StreamVGGT at full size, random weights, on the GPU."""
    _src_on_path()
    from streamvggt.heads.camera_head import CameraHead
    from streamvggt.models.aggregator import Aggregator

    torch.manual_seed(0)
    model = torch.nn.Module()
    with torch.device("cuda"):
        model.aggregator = Aggregator()
        model.camera_head = CameraHead(dim_in=2048)
        if heads:
            from streamvggt.heads.dpt_head import DPTHead

            model.depth_head = DPTHead(dim_in=2048, output_dim=2, activation="exp", conf_activation="expp1")
    return model.eval()


def _gpu_ms_of(fn) -> float:
    """GPU time (ms) of the kernels one call of ``fn`` launches, from the profiler."""
    from torch.profiler import ProfilerActivity, profile

    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        fn()
        torch.cuda.synchronize()
    total = 0.0
    for event in prof.key_averages():
        total += getattr(event, "self_device_time_total", getattr(event, "self_cuda_time_total", 0.0))
    return total / 1e3


def run_streamvggt(mode: str, frames: int, M: int, heads: bool, profile_at: int) -> dict:
    model = build_model(heads)
    agg, cam = model.aggregator, model.camera_head
    img = torch.rand(1, 1, 3, 392, 518, device="cuda")
    past, past_cam = [None] * agg.depth, [None] * cam.trunk_depth
    lat, mem, gpu_ms, oom = [], [], None, None

    def step(t):
        nonlocal past, past_cam
        with torch.autocast("cuda", dtype=torch.bfloat16):
            if mode == "nocache":
                tokens, start = agg(img)
            else:
                tokens, start, past = agg(img, past_key_values=past, use_cache=True, past_frame_idx=t)
        with torch.autocast("cuda", enabled=False):
            if mode == "nocache":
                cam(tokens)
            else:
                _, past_cam = cam(tokens, past_key_values_camera=past_cam, use_cache=True)
            if heads:
                model.depth_head(tokens, images=img, patch_start_idx=start)
        if mode == "fifo":
            past = [(k[:, :, -M:], v[:, :, -M:]) for k, v in past]
            past_cam = [(k[:, :, -4 * M :], v[:, :, -4 * M :]) for k, v in past_cam]

    with torch.no_grad():
        for t in range(frames):
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            try:
                if t == profile_at:
                    gpu_ms = _gpu_ms_of(lambda t=t: step(t))
                else:
                    step(t)
                torch.cuda.synchronize()
            except torch.OutOfMemoryError:
                oom = t
                break
            lat.append((time.perf_counter() - t0) * 1e3)
            mem.append(torch.cuda.memory_allocated() / 2**30)
    return {
        "at": _record(lat, mem, profile_at),
        "frames": len(lat),
        "oom_at": oom,
        "gpu_ms_steady": gpu_ms,
        "profiled_frame": profile_at + 1,
        "peak_gib": round(torch.cuda.max_memory_allocated() / 2**30, 3),
        "lat_ms": [round(x, 3) for x in lat],
        "mem_gib": [round(x, 4) for x in mem],
    }


def run_fvkv(mode: str, frames: int, M: int, heads: bool, profile_at: int) -> dict:
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt
    from fvkv.integrations.streamvggt.graph import GraphedFrameStep
    from fvkv.integrations.streamvggt.step import FrameStep

    model = build_model(heads)
    backend = "torch" if mode in ("fvkv-torch", "fvkv-graph-torch") else "triton"
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=M, backend=backend)
    image = torch.rand(1, 3, 392, 518, device="cuda")
    step = FrameStep(
        model, handle, tuple(image.shape), torch.device("cuda"), torch.bfloat16, {"depth"} if heads else set()
    )
    step.new_stream()
    runner = GraphedFrameStep(step) if mode.startswith("fvkv-graph") else step
    lat, mem, gpu_ms = [], [], None
    peak_at_100 = None
    with torch.no_grad():
        for t in range(frames):
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            if t == profile_at:
                gpu_ms = _gpu_ms_of(lambda: runner(image))
            else:
                runner(image)
            torch.cuda.synchronize()
            lat.append((time.perf_counter() - t0) * 1e3)
            mem.append(torch.cuda.memory_allocated() / 2**30)
            if t + 1 == 100:
                peak_at_100 = torch.cuda.max_memory_allocated() / 2**30
    cache = handle.cache
    return {
        "at": _record(lat, mem, profile_at),
        "frames": len(lat),
        "gpu_ms_steady": gpu_ms,
        "profiled_frame": profile_at + 1,
        "backend": cache.backend,
        "cache_gib": round(cache.nbytes() / 2**30, 3),
        "peak_gib": round(torch.cuda.max_memory_allocated() / 2**30, 3),
        "peak_gib_at_100": None if peak_at_100 is None else round(peak_at_100, 3),
        "frames_seen": cache.frames_seen,
        "retained_layer0": cache.frame_ids(0)[0].tolist(),
        "lat_ms": [round(x, 3) for x in lat],
        "mem_gib": [round(x, 4) for x in mem],
    }


def run_sdpa(M: int) -> dict:
    """24 layers of SDPA of one frame's queries over P*N retained keys (bf16), timed alone.

    ``ms_*`` is PyTorch's default choice (what the patched model runs); ``by_backend`` times each SDPA
    backend that takes these inputs, eagerly and as a CUDA-graph replay (None: it refused them).
    """
    import triton
    from torch.nn.attention import SDPBackend, sdpa_kernel

    P, N, H, D, L = 1 + M + 1, 1041, 16, 64, 24
    q = torch.randn(1, H, N, D, device="cuda", dtype=torch.bfloat16)
    k = torch.randn(1, H, P * N, D, device="cuda", dtype=torch.bfloat16)
    v = torch.randn_like(k)

    def layers():
        for _ in range(L):
            torch.nn.functional.scaled_dot_product_attention(q, k, v)

    ms = triton.testing.do_bench(layers, quantiles=[0.5, 0.2, 0.8])
    by_backend = {}
    for backend in (SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION, SDPBackend.CUDNN_ATTENTION):
        try:
            with sdpa_kernel([backend]):
                layers()
                eager = triton.testing.do_bench(layers, quantiles=[0.5])
                graph = torch.cuda.CUDAGraph()
                with torch.cuda.graph(graph):
                    layers()
            replay = triton.testing.do_bench(graph.replay, quantiles=[0.5])
            by_backend[backend.name] = {"eager_ms": eager, "graph_ms": replay}
        except RuntimeError as err:  # a backend that cannot take these inputs (or capture) says why
            by_backend[backend.name] = {"error": str(err).splitlines()[0][:200]}
            # A failed capture leaves its side stream current: later backends must run on the default one.
            torch.cuda.set_stream(torch.cuda.default_stream())
            torch.cuda.synchronize()
    return {"ms_median": ms[0], "ms_p20": ms[1], "ms_p80": ms[2], "slots": P, "by_backend": by_backend}


def run_soak(frames: int, M: int) -> dict:
    """The cache alone, 24 layers at StreamVGGT shapes, synthetic K/V, Triton backend."""
    from fvkv import FrameKVCache, FrameKVConfig

    cache = FrameKVCache(
        FrameKVConfig(
            num_layers=24, num_heads=16, head_dim=64, tokens_per_frame=1041, mid_capacity=M, backend="triton"
        ),
        device="cuda",
    )
    keys = [torch.randn(1, 16, 1041, 64, device="cuda", dtype=torch.bfloat16) for _ in range(8)]
    mem, lat = [], []
    t0 = time.perf_counter()
    for t in range(frames):
        k = keys[t % 8]
        for l in range(24):
            cache.update(k, k, l)
        cache.end_frame()
        if (t + 1) % 500 == 0:
            torch.cuda.synchronize()
            lat.append((time.perf_counter() - t0) * 1e3 / 500)
            mem.append(torch.cuda.memory_allocated())
            t0 = time.perf_counter()
    return {
        "frames": frames,
        "mem_bytes_every_500": mem,
        "ms_per_frame_every_500": [round(x, 4) for x in lat],
        "memory_constant": len(set(mem[1:])) <= 1,
        "cache_bytes": cache.nbytes(),
        "frames_seen": cache.frames_seen,
        "retained_layer0": cache.frame_ids(0)[0].tolist(),
    }


def run_mode(args) -> dict:
    torch.backends.cuda.matmul.allow_tf32 = False
    if args.mode in FULL_MODES:
        # As StreamVGGT runs its heads: fp32 products in full precision, convolutions on TF32 (PyTorch's
        # defaults, which neither StreamVGGT's inference nor its evaluation scripts change).
        torch.backends.cudnn.allow_tf32 = True
        if args.mode.startswith("full-fvkv"):
            attention = apply_pool_kernel_flag(args)
            anchors = 0 if args.mode in ("full-fvkv", "full-fvkv-uncompiled") else retention_of(args).num_anchors
            out = {**attention, **run_full_fvkv(args, anchors=anchors, compile=args.mode != "full-fvkv-uncompiled")}
        else:
            out = run_full_streamvggt(args, fifo=args.mode == "full-fifo")
        return {"mode": args.mode, **environment(), **out}
    M = retention_of(args).mid_capacity
    if args.mode in ("unbounded", "fifo", "nocache"):
        frames = min(args.frames, args.unbounded_cap) if args.mode == "unbounded" else args.frames
        frames = min(frames, args.fifo_cap) if args.mode in ("fifo", "nocache") else frames
        out = run_streamvggt(args.mode, frames, M, args.heads, args.profile_at)
    elif args.mode.startswith("fvkv"):
        caps = {"fvkv-torch": args.torch_cap, "fvkv-triton": args.triton_cap, "fvkv-graph-torch": args.graph_torch_cap}
        frames = min(args.frames, caps.get(args.mode, args.frames))
        out = run_fvkv(args.mode, frames, M, args.heads, args.profile_at)
    elif args.mode == "sdpa":
        out = run_sdpa(M)
    else:
        out = run_soak(args.soak_frames, M)
    return {"mode": args.mode, "M": M, "heads": args.heads, **environment(), **out}


def build_parser() -> argparse.ArgumentParser:
    """The command line (``build_parser().parse_args([...])`` gives what :func:`run_mode` takes)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mode", choices=ALL_MODES)
    p.add_argument("--all", action="store_true", help="run every mode in --modes, each in a subprocess")
    p.add_argument("--modes", default=",".join(ALL_MODES))
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--unbounded-cap", type=int, default=150, help="frames of the unbounded mode at most")
    p.add_argument("--fifo-cap", type=int, default=300, help="frames of the fifo and nocache modes at most")
    p.add_argument("--torch-cap", type=int, default=300, help="frames of the fvkv torch-backend mode at most")
    p.add_argument("--triton-cap", type=int, default=1000, help="frames of the eager fvkv Triton mode at most")
    p.add_argument("--graph-torch-cap", type=int, default=1000, help="frames of the fvkv-graph-torch mode at most")
    p.add_argument("--soak-frames", type=int, default=10000)
    p.add_argument(
        "--model-size",
        choices=("full", "tiny"),
        default="full",
        help="full-* modes: StreamVGGT's architecture at 518x392, or a 2-block model at 70x56 (runs on a CPU)",
    )
    p.add_argument("--device", choices=("cuda", "cpu"), default=None, help="full-* modes (default: cuda if present)")
    add_retention_flags(
        p,
        RETENTION_FLAGS,
        helps={
            "mid_capacity": "M of every mode (the fifo modes keep M frames; run_gpu.sh's stream part passes 24, "
            "the peers' M)",
            "anchors": "B_A, anchor slots of the full-fvkv-anchors mode (the other modes run none)",
        },
    )
    add_pool_kernel_flag(p)
    p.add_argument("--full-cap", type=int, default=None, help="frames of the full-fvkv* modes at most")
    p.add_argument("--steady-from", type=int, default=50, help="first frame (1-based) of the steady-state median")
    p.add_argument(
        "--check-frames", type=int, default=30, help="full-fvkv*: frames compared with the eager stream (0: none)"
    )
    p.add_argument(
        "--tolerance", type=float, default=1e-3, help="full-fvkv*: largest ||graph - eager|| / ||eager|| per output"
    )
    p.add_argument(
        "--mode-timeout",
        type=float,
        default=None,
        help="with --all: seconds one mode may run (its frames so far are kept)",
    )
    p.add_argument("--heads", action="store_true", help="also run the depth head")
    add_compile_heads_flag(p)
    p.add_argument("--profile-at", type=int, default=60, help="frame whose GPU time the profiler reads")
    p.add_argument("--out", type=Path, default=None, help="JSON of one mode (with --mode)")
    p.add_argument("--out-dir", type=Path, default=RESULTS_DIR, help="results directory (with --all)")
    p.add_argument("--plot", action="store_true")
    p.add_argument(
        "--combine",
        action="store_true",
        help="only merge the stream_*.part.json that a killed --all run left in --out-dir",
    )
    p.add_argument("--plot-from", type=Path, default=None, help="only re-plot a results JSON written earlier")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.plot_from is not None:
        _plot(args.plot_from.with_suffix(".png"), json.loads(args.plot_from.read_text()))
        return 0
    modes = [args.mode] if not args.all else args.modes.split(",")
    unknown = sorted(set(modes) - set(ALL_MODES) - {None})
    if unknown:
        p.error(f"--modes: unknown mode(s) {unknown}; choose from {list(ALL_MODES)}")
    if args.model_size == "tiny" and not args.combine and not set(modes) <= set(FULL_MODES):
        p.error(f"--model-size tiny runs the full-* modes only ({', '.join(FULL_MODES)}), got {modes}")
    for name in ("frames", "steady_from"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    retention_of(args)  # contradicting retention flags stop here, not in a child
    for name in ("check_frames",):
        if getattr(args, name) < 0:
            p.error(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if args.device == "cpu" and args.model_size != "tiny" and not args.combine:
        p.error("--device cpu runs the tiny model only (--model-size tiny)")
    if not args.combine and not torch.cuda.is_available() and args.model_size != "tiny":
        # Every mode runs StreamVGGT at 518x392 in bf16 and reads CUDA memory and profiler time.
        p.error(
            "the stream benchmark needs a CUDA device (torch.cuda.is_available() is False); "
            "--combine, --plot-from and --model-size tiny work without one"
        )
    if not args.all:
        heads_tag = apply_compile_heads_flag(args)
        result = {**run_mode(args), **heads_tag}
        text = json.dumps(result)
        if args.out:
            args.out.write_text(text)
        summary = {k: v for k, v in result.items() if k not in ("lat_ms", "mem_gib")}
        print(json.dumps(summary), flush=True)
        return 0
    args.out_dir.mkdir(parents=True, exist_ok=True)
    if args.combine:
        parts = sorted(args.out_dir.glob("stream_*.part.json"))
        _write_results([json.loads(p.read_text()) for p in parts], args.out_dir, args.plot)
        return 0
    results = []
    for mode in args.modes.split(","):
        tmp = args.out_dir / f"stream_{mode}.part.json"
        tmp.unlink(missing_ok=True)  # never read an older run's part as this one's
        cmd = _child_command(args, mode, tmp)
        try:
            done = subprocess.run(cmd, check=False, timeout=args.mode_timeout)
            error = None if done.returncode == 0 else f"exit {done.returncode}"
        except subprocess.TimeoutExpired:
            error = f"cut at --mode-timeout {args.mode_timeout:g} s"
        if tmp.exists():  # a cut full-* mode leaves the frames it ran (marked "cut")
            results.append({**json.loads(tmp.read_text()), **({"error": error} if error else {})})
        else:
            results.append({"mode": mode, "error": error or "no result written"})
    _write_results(results, args.out_dir, args.plot)
    # The part files stay until the results are written: a run killed before then keeps them for --combine.
    for part in args.out_dir.glob("stream_*.part.json"):
        part.unlink()
    return 0


def _child_command(args, mode: str, out: Path) -> list[str]:
    """The command line of one mode's subprocess: this run's options, less those of --all itself."""
    own = {"all", "modes", "out_dir", "plot", "combine", "plot_from", "mode", "out", "mode_timeout"}
    cmd = [sys.executable, __file__, "--mode", mode, "--out", str(out)]
    for key, value in vars(args).items():
        if key in own or key.startswith(("retention_", "_retention")) or value is None or value is False:
            continue
        flag = "--" + key.replace("_", "-")
        cmd += [flag] if value is True else [flag, str(value)]
    return cmd + retention_argv(retention_of(args), RETENTION_FLAGS)


def _write_results(results: list[dict], out_dir: Path, plot: bool) -> None:
    """The run's JSON (every mode, with per-frame series), CSV (checkpoint frames) and optional PNG."""
    env = next((r for r in results if "gpu" in r), environment())
    results_path("stream", env, ".json", out_dir).write_text(json.dumps(results, indent=1))
    rows = [
        {
            "mode": r["mode"],
            "frame": frame,
            "ms": point["ms"],
            "mem_gib": point["mem_gib"],
            "gpu_ms_steady": r.get("gpu_ms_steady"),
            "peak_gib": r.get("peak_gib"),
            "M": r.get("M"),
            **{k: r.get(k) for k in ("gpu", "torch", "triton", "cuda", "date")},
        }
        for r in results
        for frame, point in (r.get("at") or {}).items()
    ]
    write_csv(results_path("stream", env, directory=out_dir), rows)
    table = user_table(results)
    if table:
        results_path("stream", env, "_user.md", out_dir).write_text("\n".join(table) + "\n")
        print("\n".join(table), flush=True)
    if plot:
        _plot(results_path("stream", env, ".png", out_dir), results)


def _cell(value, fmt: str = "{:.1f}") -> str:
    return "-" if value is None else fmt.format(value)


def _table_row(r: dict, steady_from: int) -> dict:
    """The table's fields of one result; a mode other than full-* gets them from its per-frame series."""
    if r.get("mode") in FULL_MODES or "steady_ms" in r:
        return {**r, "model": "all heads"}
    lat = r["lat_ms"]
    steady, start = _steady(lat, steady_from, (r.get("profiled_frame") or 0) - 1)
    at = r.get("at") or {}
    return {
        **r,
        "model": "aggregator + camera" + (" + depth" if r.get("heads") else "") + f", M = {r.get('M')}",
        "frames": len(lat),
        "frame2_ms": lat[1] if len(lat) > 1 else None,
        "steady_ms": steady,
        "steady_from_frame": start,
        "ms_at_100": (at.get("100") or at.get(100) or {}).get("ms"),
    }


def user_table(results: list[dict]) -> list[str]:
    """Markdown rows of the full-* modes, and beside them the run's other modes that kept per-frame times."""
    full = [r for r in results if r.get("mode") in FULL_MODES or "steady_ms" in r]
    if not full:
        return []
    steady_from = next((r["steady_from_frame"] for r in full if r.get("steady_from_frame")), 50)
    rows = [_table_row(r, steady_from) for r in results if r in full or r.get("lat_ms")]
    out = [
        f"StreamVGGT, random weights, {full[0].get('gpu', '?')}, torch {full[0].get('torch', '?')}, "
        f"model size {full[0].get('model_size', '?')}",
        "",
        "| mode | model | frames | frame 2 ms | steady ms/frame (from frame) | ms at frame 100 | frames/s "
        "| anchors held at end | peak GiB at 100 | peak GiB at end | vs eager (worst rel L2) | note |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        steady, anchors, check = r.get("steady_ms"), r.get("num_anchors"), r.get("vs_eager")
        held = "-" if not anchors else f"{r.get('anchors_held_end')} of {anchors}"
        if check:
            verdict = "ok" if check["within"] else "over"
            check = f"{check['worst_rel_l2']:.2e} ({verdict} {check['tolerance_rel_l2']:g})"
        notes = (r.get("error"), "cut" if r.get("cut") else None, r.get("oom_at") and f"OOM at frame {r['oom_at'] + 1}")
        out.append(
            f"| {r['mode']} | {r['model']} | {r.get('frames', '-')} | {_cell(r.get('frame2_ms'))} | {_cell(steady)} "
            f"({r.get('steady_from_frame', '-')}) | {_cell(r.get('ms_at_100'))} | {_cell(steady and 1e3 / steady)} "
            f"| {held} | {_cell(r.get('peak_gib_at_100'), '{:.3f}')} | {_cell(r.get('peak_gib'), '{:.3f}')} "
            f"| {check or '-'} | {'; '.join(x for x in notes if x)} |"
        )
    by_mode = {r["mode"]: r for r in rows}
    reference = (by_mode.get("full-unbounded") or {}).get("ms_at_100")
    out.append("")
    for mode in ("full-fvkv-anchors", "full-fvkv", "full-fvkv-uncompiled"):
        steady = (by_mode.get(mode) or {}).get("steady_ms")
        if steady and reference:
            out.append(f"- {mode}: steady frame {reference / steady:.1f}x faster than full-unbounded at frame 100")
    return out


def _plot(path: Path, results: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 8), constrained_layout=True)
    profiled = set()
    for r in results:
        if "lat_ms" in r:
            frames = range(1, len(r["lat_ms"]) + 1)
            # The profiled frame's wall time is the profiler's start-up, not the stream's: not drawn.
            lat = [float("nan") if f == r.get("profiled_frame") else x for f, x in zip(frames, r["lat_ms"])]
            profiled.add(r.get("profiled_frame"))
            a.plot(frames, lat, lw=1, label=r["mode"])
            mem = [float("nan") if m is None else m for m in r["mem_gib"]]  # None: a CPU run reads no memory
            b.plot(frames, mem, lw=1.5, label=r["mode"])
    skipped = ", ".join(str(f) for f in sorted(profiled - {None}))
    a.set(
        yscale="log",
        xlabel="frame",
        ylabel="ms per frame (wall)",
        title=f"StreamVGGT 518x392 bf16, {results[0].get('gpu')}"
        + (f" (frame {skipped}: profiled, not drawn)" if skipped else ""),
    )
    b.set(xlabel="frame", ylabel="GiB allocated")
    if any("lat_ms" in r for r in results):  # a run whose every mode failed has nothing to label
        a.legend()
        b.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
