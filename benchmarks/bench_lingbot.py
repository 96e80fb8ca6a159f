"""Streaming benchmark: LingBot-Map (installed or .third_party/lingbot-map, random weights), its caches and fvkv.

Modes (each runs in its own process so that memory readings do not mix), all at the same budget (the scale
frames plus a window of ``--window`` frames) and through LingBot-Map's own streaming loop (the scale frames as
one call, then one call per frame, as its ``inference_streaming`` and ``gct_profile.py`` run it):
  sdpa        LingBot-Map's SDPA blocks and dict cache (``use_sdpa=True``): torch.cat per layer per frame,
              the special tokens of every evicted frame kept (growing)
  flashinfer  LingBot-Map's FlashInfer blocks and paged cache; skipped (and said so in the JSON) when
              ``flashinfer`` does not import
  fvkv        the SDPA model patched by ``apply_fvkv_to_lingbot_map`` (mid_capacity = window - 1, k-center, the
              special tokens of the last ``--special-capacity`` evicted frames, the camera head bounded to
              the retained frames unless ``--fvkv-camera host``)
  fvkv-fifo   the same with ``policy="fifo"`` (LingBot-Map's own window, in fvkv's static pool)
  fvkv-graph  fvkv with each single-frame step replayed as a CUDA graph (``GraphedLingBotStep``, what
              ``stream(..., cuda_graph=True, compile=False)`` runs); skipped without a CUDA device
  fvkv-graph-compiled
              the same with the per-frame blocks compiled inside the replayed step and their linear weights cast
              to bf16 once (``CompiledBlocks``, what ``stream(..., cuda_graph=True)`` runs on CUDA by default);
              on the CPU (``--tiny``) it runs eagerly with the blocks traced by ``aot_eager``
  sdpa-compiled, flashinfer-compiled
              LingBot-Map's own ``--compile`` (``gct_profile.py``'s ``compile_model``: frame blocks and
              patch-embedding blocks whole, the global blocks' ``attn_pre``, ``ffn_residual`` and ``attn.proj``,
              each ``torch.compile(mode="reduce-overhead")``), warmed as ``gct_profile.py`` does (an eager
              scale phase + 10 frames, then three compiled passes), ``cudagraph_mark_step_begin()`` before each
              frame; GPU only

Full size: 518x378 frames (``--height``/``--width``; ``gct_profile.py`` measures 378x504), bf16 autocast,
3-D RoPE, 8 scale frames, a 64-frame window, camera head with 4 iterations, point head unless
``--no-point-head`` (LingBot-Map's defaults; in its own modes its camera head keeps its own, growing cache).
``--tiny`` runs every mode on a tiny GCTStream (28x42 frames, fp32, on the CPU when there is no GPU): the smoke
test of the benchmark itself, not a timing.

Usage: python benchmarks/bench_lingbot.py --frames 2000            (GPU, full size)
       python benchmarks/bench_lingbot.py --tiny                    (anywhere)
Writes benchmarks/results/lingbot_<gpu>_<date>.csv (one row per mode and frame: GPU ms, wall ms, allocated and
peak MiB) and .json (per mode: steady ms/frame over the first 150 frames and over the last 100, ms and memory at
checkpoints, the allocated range after warm-up, fvkv's memory bytes, the first frames' wall time (compiles
included), or why it skipped), rewritten after every mode so that a run cut short keeps what it finished.
``--time-budget-s`` stops a mode's stream when it has run that long (the summary says at which frame).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    RESULTS_DIR,
    add_retention_flags,
    environment,
    package_version,
    results_path,
    retention_of,
    write_csv,
)

from fvkv.cli.options import retention_argv  # noqa: E402
from fvkv.options import RetentionOptions  # noqa: E402

MODES = (
    "sdpa", "flashinfer", "fvkv", "fvkv-fifo", "fvkv-graph", "fvkv-graph-compiled", "sdpa-compiled",
    "flashinfer-compiled",
)  # fmt: skip
CHECKPOINTS = (1, 10, 50, 100, 150, 500, 1000, 2000, 5000, 10000)
#: The modes that run LingBot-Map's own --compile.
OWN_COMPILED = ("sdpa-compiled", "flashinfer-compiled")
#: Streamed frames whose wall time is reported apart: where a compiled mode compiles (graph captures included).
FIRST_FRAMES = 3
_CHECKOUT = Path(__file__).resolve().parents[1] / ".third_party" / "lingbot-map"


def _import_gct():
    if str(_CHECKOUT) not in sys.path and _CHECKOUT.is_dir():
        sys.path.append(str(_CHECKOUT))  # an installed lingbot_map wins
    from lingbot_map.models.gct_stream import GCTStream

    return GCTStream


def _own(mode: str) -> str:
    """The host path a mode builds on: ``"flashinfer"`` for the FlashInfer modes, ``"sdpa"`` for the others."""
    return "flashinfer" if mode.startswith("flashinfer") else "sdpa"


def build_model(mode: str, args, device: torch.device):
    """GCTStream with random weights for ``mode`` (SDPA blocks unless a FlashInfer mode), eval, on ``device``."""
    GCTStream = _import_gct()
    torch.manual_seed(0)
    common = dict(
        kv_cache_sliding_window=args.window,
        kv_cache_scale_frames=args.scale_frames,
        use_sdpa=_own(mode) == "sdpa",
        camera_num_iterations=args.camera_iterations,
        use_gradient_checkpoint=False,
        enable_point=args.point_head,
    )
    if args.tiny:
        from lingbot_map.heads.dpt_head import DPTHead

        model = GCTStream(img_size=56, patch_size=14, embed_dim=128, patch_embed="conv", **common)
        model.depth_head = DPTHead(
            dim_in=256, patch_size=14, output_dim=2, activation="exp", conf_activation="expp1",
            features=16, out_channels=[8, 16, 32, 32],
        )  # fmt: skip
    else:
        with torch.device(device):  # random init on the device: minutes less than on the host for 1B weights
            model = GCTStream(
                img_size=518, patch_size=14, enable_3d_rope=True, max_frame_num=args.frames + 16, **common
            )
    model = model.to(device).eval()
    if mode.startswith("fvkv"):
        from fvkv.integrations.lingbot_map import apply_fvkv_to_lingbot_map

        policy = "fifo" if mode == "fvkv-fifo" else retention_of(args).policy
        apply_fvkv_to_lingbot_map(
            model, mid_capacity=args.window - 1, keep_first=False, policy=policy,
            special_capacity=args.special_capacity, camera=args.fvkv_camera,
        )  # fmt: skip
    return model


def own_compile(model) -> None:
    """LingBot-Map's ``--compile``, as its ``gct_profile.py`` applies it (its fastest path), on the same targets.

    ``torch.compile(mode="reduce-overhead")`` (inductor with CUDA graphs of its own) of every frame block and
    patch-embedding block, and of each global block's ``attn_pre``, ``ffn_residual`` (FlashInfer blocks) and
    ``attn.proj``. (Its script also drops the point head; here ``--point-head`` decides that for every mode.)
    """
    agg = model.aggregator
    for blocks in (agg.frame_blocks, getattr(agg.patch_embed, "blocks", None) or []):
        for i, block in enumerate(blocks):
            blocks[i] = torch.compile(block, mode="reduce-overhead")
    for block in agg.global_blocks:
        for name in ("attn_pre", "ffn_residual"):
            if hasattr(block, name):
                setattr(block, name, torch.compile(getattr(block, name), mode="reduce-overhead"))
        block.attn.proj = torch.compile(block.attn.proj, mode="reduce-overhead")


def frame(i: int, hw: tuple[int, int], device: torch.device) -> torch.Tensor:
    """Frame ``i`` of the synthetic stream: [1, 1, 3, H, W] in [0, 1], the same in every mode."""
    g = torch.Generator(device="cpu").manual_seed(i)
    return torch.rand(1, 1, 3, *hw, generator=g).to(device)


class Clock:
    """Per-frame GPU time (CUDA events, a sync per frame) and wall time; perf_counter alone on the CPU.

    The GPU time of a frame counts from its first queued kernel to its last, host stalls between them included
    (a compile inside the frame, too); the wall time adds what the host does before the first kernel.
    """

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        if self.cuda:
            self.start, self.end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        self.wall: list[float] = []

    @contextlib.contextmanager
    def time(self, out: list):
        t = time.perf_counter()
        if self.cuda:
            self.start.record()
            yield
            self.end.record()
            torch.cuda.synchronize()
            out.append(self.start.elapsed_time(self.end))
        else:
            yield
            out.append((time.perf_counter() - t) * 1e3)
        self.wall.append((time.perf_counter() - t) * 1e3)


def _frame_runner(model, mode: str, scale: int, device: torch.device, tiny: bool):
    """``(forward, step, compiled)`` for ``mode``: ``forward(image [1, 1, 3, H, W])`` streams one frame; ``step``
    is the :class:`GraphedLingBotStep` that replays it (fvkv-graph modes on CUDA, else None); ``compiled`` the
    :class:`CompiledBlocks` of fvkv-graph-compiled (else None)."""
    own_compiled = mode in OWN_COMPILED

    def forward(image: torch.Tensor):
        if own_compiled:
            torch.compiler.cudagraph_mark_step_begin()  # as gct_profile.py: a new step of its compiled graphs
        return model.forward(image, num_frame_for_scale=scale, num_frame_per_block=1, causal_inference=True)

    if not mode.startswith("fvkv-graph"):
        return forward, None, None
    from fvkv.integrations.lingbot_map.graph import GraphedLingBotStep

    handle = model._fvkv_lingbot_handle
    compiled = None
    if mode == "fvkv-graph-compiled":
        from fvkv.integrations.lingbot_map.compile import start

        # What stream() does on CUDA by default; on the CPU (--tiny) aot_eager traces the same segments.
        amp_dtype = None if tiny else torch.bfloat16
        compiled = start(handle, device, amp_dtype, True if device.type == "cuda" else "aot_eager")

    def run_frame(image: torch.Tensor, keyframe: bool) -> dict:
        pred = forward(image[:, None])
        handle.end_frame(None)
        return pred

    if device.type != "cuda":  # no CUDA graphs: the compiled blocks, eagerly between them
        return (lambda image: run_frame(image[:, 0], True)), None, compiled
    step = GraphedLingBotStep(model, handle, run_frame, keep=("pose_enc", "depth"))
    return (lambda image: step(image[:, 0], True)), step, compiled


def _warm_own_compile(model, forward, scale: int, hw, device, amp) -> None:
    """``gct_profile.py``'s warm-up around its compile: an eager pass, compile, three compiled passes (a pass: a
    new stream, the scale phase, 10 streamed frames), so that the measured stream replays settled graphs."""

    def passes(n: int, compiled: bool):
        for _ in range(n):
            model.clean_kv_cache()
            images = torch.cat([frame(i, hw, device) for i in range(scale)], dim=1)
            with torch.no_grad(), amp or contextlib.nullcontext():
                if compiled:
                    torch.compiler.cudagraph_mark_step_begin()
                model.forward(images, num_frame_for_scale=scale, num_frame_per_block=scale, causal_inference=True)
                for i in range(scale, scale + 10):
                    forward(frame(i, hw, device))
        torch.cuda.synchronize()

    passes(1, False)
    own_compile(model)
    passes(3, True)


def _median(values) -> float | None:
    return round(statistics.median(values), 3) if values else None


def run_mode(mode: str, args) -> dict:
    """Stream ``args.frames`` frames in ``mode``; per-frame ms and memory, and a summary.

    The stream stops early once the mode has run ``args.time_budget_s`` (model build and compiles included).
    """
    started = time.perf_counter()
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if _own(mode) == "flashinfer":
        try:
            import flashinfer  # noqa: F401
        except Exception as err:  # an installed wheel that fails to load is a skip too
            return {"mode": mode, "skipped": f"flashinfer does not import: {err}"}
        if device.type != "cuda":
            return {"mode": mode, "skipped": "flashinfer needs a CUDA device"}
    if mode == "fvkv-graph" and device.type != "cuda":
        return {"mode": mode, "skipped": "CUDA graphs need a CUDA device"}
    if mode == "sdpa-compiled" and device.type != "cuda":
        return {"mode": mode, "skipped": "LingBot-Map's compile (reduce-overhead) needs a CUDA device"}
    model = build_model(mode, args, device)
    hw = (28, 42) if args.tiny else (args.height, args.width)
    # No autocast cache: a captured graph must not read weight casts made (and freed) around its capture.
    amp = (
        torch.autocast("cuda", dtype=torch.bfloat16, cache_enabled=False)
        if device.type == "cuda" and not args.tiny
        else None
    )
    scale = args.scale_frames
    forward, step, compiled = _frame_runner(model, mode, scale, device, args.tiny)
    if mode in OWN_COMPILED:
        _warm_own_compile(model, forward, scale, hw, device, amp)
    clock, ms, rows = Clock(device), [], []
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    model.clean_kv_cache()
    stopped_at, poses = None, []
    with torch.no_grad(), amp or contextlib.nullcontext():
        first = torch.cat([frame(i, hw, device) for i in range(scale)], dim=1)
        with clock.time(ms):
            if mode in OWN_COMPILED:
                torch.compiler.cudagraph_mark_step_begin()
            model.forward(first, num_frame_for_scale=scale, num_frame_per_block=scale, causal_inference=True)
        if compiled is not None:
            compiled.active = True  # single-frame calls only, as stream() runs them
        for i in range(scale, args.frames):
            if args.time_budget_s and time.perf_counter() - started > args.time_budget_s:
                stopped_at = i
                break
            image = frame(i, hw, device)
            with clock.time(ms):
                pred = forward(image)
            poses.append(pred["pose_enc"][0, -1].float().cpu().tolist())  # after the frame's sync: no extra wait
            row = {"mode": mode, "frame": i, "ms": round(ms[-1], 4), "wall_ms": round(clock.wall[-1], 4)}
            if device.type == "cuda":
                row["allocated_mib"] = round(torch.cuda.memory_allocated() / 2**20, 1)
                row["peak_mib"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
            rows.append(row)
    streamed = ms[1:]
    warm = min(args.warmup, max(len(streamed) - 1, 0))
    steady = streamed[warm:] or streamed
    allocated = [r["allocated_mib"] for r in rows[warm:] if "allocated_mib" in r]
    summary = {
        "mode": mode,
        "frames": args.frames,
        "frames_streamed": len(rows),
        "stopped_at_frame": stopped_at,
        "scale_phase_ms": round(ms[0], 3),
        "first_frames_wall_s": [round(w / 1e3, 3) for w in clock.wall[1 : 1 + FIRST_FRAMES]],
        "steady_ms_median": _median(steady),
        "steady_ms_median_to_150": _median(streamed[warm : max(150 - scale, warm)]),
        "steady_ms_median_last_100": _median(streamed[-100:]) if len(streamed) > warm + 100 else None,
        "ms_at": {str(c): rows[c - 1]["ms"] for c in CHECKPOINTS if c <= len(rows)},
        "peak_mib": rows[-1].get("peak_mib") if rows else None,
        "peak_mib_at": {str(c): rows[c - 1].get("peak_mib") for c in CHECKPOINTS if c <= len(rows)},
        "allocated_mib_at": {str(c): rows[c - 1].get("allocated_mib") for c in CHECKPOINTS if c <= len(rows)},
        # Constant memory: the allocated range from the end of the warm-up to the last frame (min, max).
        "allocated_mib_range_after_warmup": [min(allocated), max(allocated)] if allocated else None,
    }
    handle = getattr(model, "_fvkv_lingbot_handle", None)
    if handle is not None:
        summary["fvkv_bytes"] = handle.nbytes()
    if step is not None:
        summary["replays"], summary["eager_frames"] = sum(step.replays.values()), step.eager_steps
    if compiled is not None:
        summary["compiled_blocks"], summary["compile_fallback"] = compiled.modules, compiled.fallback
        summary["graph"] = step is not None
    elif mode == "fvkv-graph-compiled":
        summary["compile_fallback"] = "no toolchain (see the warning)"
    return {"mode": mode, "summary": summary, "rows": rows, "poses": poses}


def pose_differences(results: list[dict], poses: dict[str, list]) -> None:
    """Add to each summary the rel L2 of its per-frame ``pose_enc`` against the same-path modes run before it.

    ``fvkv-graph-compiled`` against ``fvkv-graph`` says what compiling (and the weights cast once) changes;
    ``flashinfer-compiled`` against ``flashinfer``, what LingBot-Map's own compile changes. Frames both reached.
    """
    pairs = {"fvkv-graph-compiled": ("fvkv-graph", "fvkv"), "flashinfer-compiled": ("flashinfer",)}
    pairs["sdpa-compiled"] = ("sdpa",)
    for result in results:
        mode = result["mode"]
        for ref in pairs.get(mode, ()):
            if mode in poses and ref in poses:
                n = min(len(poses[mode]), len(poses[ref]))
                if n:
                    a, b = torch.tensor(poses[mode][:n]), torch.tensor(poses[ref][:n])
                    rel = ((a - b).norm() / b.norm().clamp_min(1e-30)).item()
                    result["summary"][f"pose_enc_rel_l2_vs_{ref}"] = float(f"{rel:.3e}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--modes", default=",".join(MODES), help=f"comma-separated, from {MODES}")
    p.add_argument("--frames", type=int, default=None, help="frames per stream (default 1000; --tiny: 12)")
    p.add_argument(
        "--window",
        type=int,
        default=None,
        help="LingBot-Map's kv_cache_sliding_window, frames including the current one (default 64; --tiny: 3); "
        "the fvkv modes keep the same budget: M = window - 1, no first-frame slot",
    )
    p.add_argument("--scale-frames", type=int, default=None, help="scale frames (default 8; --tiny: 2)")
    p.add_argument("--camera-iterations", type=int, default=4)
    p.add_argument("--special-capacity", type=int, default=256, help="fvkv: evicted frames whose specials are kept")
    p.add_argument("--fvkv-camera", default="bounded", choices=("bounded", "host"), help="fvkv modes' camera head")
    add_retention_flags(
        p, ("policy",), defaults=RetentionOptions(), frame_policies_only=True,
        helps={"policy": "fvkv mode's policy (fvkv-fifo is always fifo)"},
    )  # fmt: skip
    p.add_argument("--warmup", type=int, default=10, help="streamed frames left out of the steady median")
    p.add_argument("--height", type=int, default=378, help="frame height, a multiple of 14 (full size)")
    p.add_argument("--width", type=int, default=518, help="frame width, a multiple of 14 (gct_profile.py: 504)")
    p.add_argument(
        "--point-head", action=argparse.BooleanOptionalAction, default=True,
        help="build the point head in every mode (--no-point-head: as gct_profile.py measures)",
    )  # fmt: skip
    p.add_argument(
        "--time-budget-s", type=float, default=0.0,
        help="stop a mode's stream once the mode has run this long, build and compile included (0: no limit)",
    )  # fmt: skip
    p.add_argument(
        "--total-budget-s", type=float, default=0.0,
        help="the whole run's time: each mode gets what is left less 30 s for each later mode (0: no limit)",
    )  # fmt: skip
    p.add_argument("--tiny", action="store_true", help="tiny model, fp32: a smoke test that runs on the CPU")
    p.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    p.add_argument("--one", help=argparse.SUPPRESS)  # internal: run one mode, print its JSON
    args = p.parse_args(argv)
    tiny = args.tiny
    args.frames = args.frames or (12 if tiny else 1000)
    args.window = args.window or (3 if tiny else 64)
    args.scale_frames = args.scale_frames if args.scale_frames is not None else (2 if tiny else 8)
    if args.frames <= args.scale_frames + 1:
        p.error(f"--frames must exceed --scale-frames + 1 ({args.scale_frames + 1})")
    if args.window < 2:
        p.error("--window must be >= 2 (fvkv keeps window - 1 frames besides the current one)")
    if args.height % 14 or args.width % 14:
        p.error("--height and --width must be multiples of 14 (the patch size)")
    if args.one:
        print(json.dumps(run_mode(args.one, args)))
        return 0
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        p.error(f"unknown modes {unknown}; known: {MODES}")
    env = {**environment(), "flashinfer": package_version("flashinfer-python"), "lingbot_map": _lingbot_version()}
    results, rows, poses = [], [], {}
    stem = "lingbot_tiny" if tiny else "lingbot"
    csv_path = results_path(stem, env, directory=args.out_dir)
    json_path = results_path(stem, env, ".json", directory=args.out_dir)
    began = time.perf_counter()
    for n, mode in enumerate(modes):
        argv = _child_argv(args)
        if args.total_budget_s:
            # The later modes keep a share; a mode's own process stops its stream at its budget, so nothing
            # is killed mid-frame and every mode's summary is written.
            budget = args.total_budget_s - (time.perf_counter() - began) - 30 * (len(modes) - n - 1)
            if budget < 30:
                results.append({"mode": mode, "skipped": f"no time left of --total-budget-s {args.total_budget_s}"})
                print(f"{mode}: skipped, no time left", flush=True)
                continue
            if args.time_budget_s:
                budget = min(budget, args.time_budget_s)
            argv[argv.index("--time-budget-s") + 1] = f"{budget:.0f}"
        cmd = [sys.executable, str(Path(__file__).resolve()), *argv, "--one", mode]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
        if proc.returncode != 0:
            results.append({"mode": mode, "failed": proc.stderr.strip().splitlines()[-1:] or ["?"]})
            print(f"{mode}: FAILED\n{proc.stderr[-2000:]}", file=sys.stderr)
        else:
            result = json.loads(proc.stdout.strip().splitlines()[-1])
            rows += [{**row, **env} for row in result.pop("rows", [])]
            if "poses" in result:
                poses[mode] = result.pop("poses")
            results.append(result)
            pose_differences([result], poses)
            print(f"{mode}: {result.get('summary') or result.get('skipped')}", flush=True)
        # After every mode: a run cut by a time limit keeps the modes it finished.
        write_csv(csv_path, rows)
        json_path.write_text(json.dumps({"env": env, "config": _config(args), "results": results}, indent=2))
    print(f"wrote {csv_path} and {json_path}")
    return 0 if all("failed" not in r for r in results) else 1


def _child_argv(args) -> list[str]:
    """The options a mode's own process needs (everything but --modes and --out-dir)."""
    argv = ["--frames", str(args.frames), "--window", str(args.window), "--scale-frames", str(args.scale_frames)]
    argv += ["--camera-iterations", str(args.camera_iterations), "--special-capacity", str(args.special_capacity)]
    argv += [
        *retention_argv(retention_of(args), ("policy",)),
        "--warmup",
        str(args.warmup),
        "--fvkv-camera",
        args.fvkv_camera,
    ]
    argv += ["--height", str(args.height), "--width", str(args.width), "--time-budget-s", str(args.time_budget_s)]
    argv += ["--point-head" if args.point_head else "--no-point-head"]
    return argv + (["--tiny"] if args.tiny else [])


def _config(args) -> dict:
    keys = ("frames", "window", "scale_frames", "camera_iterations", "special_capacity", "fvkv_camera")
    keys += ("height", "width", "point_head", "time_budget_s", "total_budget_s", "warmup", "tiny")
    return {**{k: getattr(args, k) for k in keys}, "policy": retention_of(args).policy}


def _lingbot_version() -> str:
    installed = package_version("lingbot-map")
    if installed != "absent":
        return installed
    return "checkout" if _CHECKOUT.is_dir() else "absent"


if __name__ == "__main__":
    sys.exit(main())
