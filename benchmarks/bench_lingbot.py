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
              ``stream(..., cuda_graph=True)`` runs); skipped without a CUDA device

Full size: 518x378 frames, bf16 autocast, 3-D RoPE, 8 scale frames, a 64-frame window, camera head with 4
iterations (LingBot-Map's defaults; in sdpa and flashinfer its camera head keeps its own, growing cache). ``--tiny``
runs every mode on a tiny GCTStream (28x42 frames, fp32, on the CPU when there is no GPU): the smoke test of the
benchmark itself, not a timing.

Usage: python benchmarks/bench_lingbot.py --frames 2000            (GPU, full size)
       python benchmarks/bench_lingbot.py --tiny                    (anywhere)
Writes benchmarks/results/lingbot_<gpu>_<date>.csv (one row per mode and frame: ms, allocated and peak MiB)
and .json (per mode: steady ms/frame, ms at checkpoints, peak memory, fvkv's memory bytes, or why it skipped).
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
from _common import RESULTS_DIR, environment, package_version, results_path, write_csv  # noqa: E402

MODES = ("sdpa", "flashinfer", "fvkv", "fvkv-fifo", "fvkv-graph")
CHECKPOINTS = (1, 10, 50, 100, 500, 1000, 2000, 5000, 10000)
_CHECKOUT = Path(__file__).resolve().parents[1] / ".third_party" / "lingbot-map"


def _import_gct():
    if str(_CHECKOUT) not in sys.path and _CHECKOUT.is_dir():
        sys.path.append(str(_CHECKOUT))  # an installed lingbot_map wins
    from lingbot_map.models.gct_stream import GCTStream

    return GCTStream


def build_model(mode: str, args, device: torch.device):
    """GCTStream with random weights for ``mode`` (SDPA blocks unless ``flashinfer``), eval, on ``device``."""
    GCTStream = _import_gct()
    torch.manual_seed(0)
    common = dict(
        kv_cache_sliding_window=args.window,
        kv_cache_scale_frames=args.scale_frames,
        use_sdpa=mode != "flashinfer",
        camera_num_iterations=args.camera_iterations,
        use_gradient_checkpoint=False,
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

        policy = "fifo" if mode == "fvkv-fifo" else args.policy
        apply_fvkv_to_lingbot_map(
            model, mid_capacity=args.window - 1, keep_first=False, policy=policy,
            special_capacity=args.special_capacity, camera=args.fvkv_camera,
        )  # fmt: skip
    if args.compile:
        _compile(model, mode)
    return model


def _compile(model, mode: str) -> None:
    """torch.compile (reduce-overhead) the per-frame modules no mode patches, and FlashInfer's block pieces."""
    agg = model.aggregator
    for blocks in (agg.frame_blocks, getattr(agg.patch_embed, "blocks", [])):
        for i, block in enumerate(blocks):
            blocks[i] = torch.compile(block, mode="reduce-overhead")
    if mode == "flashinfer":
        for block in agg.global_blocks:
            for name in ("attn_pre", "ffn_residual"):
                setattr(block, name, torch.compile(getattr(block, name), mode="reduce-overhead"))


def frame(i: int, hw: tuple[int, int], device: torch.device) -> torch.Tensor:
    """Frame ``i`` of the synthetic stream: [1, 1, 3, H, W] in [0, 1], the same in every mode."""
    g = torch.Generator(device="cpu").manual_seed(i)
    return torch.rand(1, 1, 3, *hw, generator=g).to(device)


class Clock:
    """Per-frame wall time: CUDA events with a sync per frame on the GPU, perf_counter on the CPU."""

    def __init__(self, device: torch.device):
        self.cuda = device.type == "cuda"
        if self.cuda:
            self.start, self.end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)

    @contextlib.contextmanager
    def time(self, out: list):
        if self.cuda:
            self.start.record()
            yield
            self.end.record()
            torch.cuda.synchronize()
            out.append(self.start.elapsed_time(self.end))
        else:
            t = time.perf_counter()
            yield
            out.append((time.perf_counter() - t) * 1e3)


def _frame_runner(model, mode: str, scale: int):
    """``(forward, step)``: ``forward(image [1, 1, 3, H, W])`` streams one frame of ``mode``; ``step`` is the
    :class:`GraphedLingBotStep` that replays it in fvkv-graph (None in the other modes)."""

    def forward(image: torch.Tensor):
        return model.forward(image, num_frame_for_scale=scale, num_frame_per_block=1, causal_inference=True)

    if mode != "fvkv-graph":
        return forward, None
    from fvkv.integrations.lingbot_map_graph import GraphedLingBotStep

    handle = model._fvkv_lingbot_handle

    def run_frame(image: torch.Tensor, keyframe: bool) -> dict:
        pred = forward(image[:, None])
        handle.end_frame(None)
        return pred

    step = GraphedLingBotStep(model, handle, run_frame, keep=("pose_enc", "depth"))
    return (lambda image: step(image[:, 0], True)), step


def run_mode(mode: str, args) -> dict:
    """Stream ``args.frames`` frames in ``mode``; per-frame ms and memory, and a summary."""
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if mode == "flashinfer":
        try:
            import flashinfer  # noqa: F401
        except Exception as err:  # an installed wheel that fails to load is a skip too
            return {"mode": mode, "skipped": f"flashinfer does not import: {err}"}
        if device.type != "cuda":
            return {"mode": mode, "skipped": "flashinfer needs a CUDA device"}
    if mode == "fvkv-graph" and device.type != "cuda":
        return {"mode": mode, "skipped": "CUDA graphs need a CUDA device"}
    model = build_model(mode, args, device)
    hw = (28, 42) if args.tiny else (378, 518)
    # No autocast cache: a captured graph must not read weight casts made (and freed) around its capture.
    amp = (
        torch.autocast("cuda", dtype=torch.bfloat16, cache_enabled=False)
        if device.type == "cuda" and not args.tiny
        else None
    )
    scale = args.scale_frames
    forward, step = _frame_runner(model, mode, scale)
    clock, ms, rows = Clock(device), [], []
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    model.clean_kv_cache()
    with torch.no_grad(), amp or contextlib.nullcontext():
        first = torch.cat([frame(i, hw, device) for i in range(scale)], dim=1)
        with clock.time(ms):
            model.forward(first, num_frame_for_scale=scale, num_frame_per_block=scale, causal_inference=True)
        for i in range(scale, args.frames):
            image = frame(i, hw, device)
            with clock.time(ms):
                forward(image)
            row = {"mode": mode, "frame": i, "ms": round(ms[-1], 4)}
            if device.type == "cuda":
                row["allocated_mib"] = round(torch.cuda.memory_allocated() / 2**20, 1)
                row["peak_mib"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
            rows.append(row)
    steady = ms[1 + min(args.warmup, max(len(ms) - 2, 0)) :] or ms[1:]
    summary = {
        "mode": mode,
        "frames": args.frames,
        "scale_phase_ms": round(ms[0], 3),
        "steady_ms_median": round(statistics.median(steady), 3) if steady else None,
        "ms_at": {str(c): rows[c - 1]["ms"] for c in CHECKPOINTS if c <= len(rows)},
        "peak_mib": rows[-1].get("peak_mib") if rows else None,
        "peak_mib_at": {str(c): rows[c - 1].get("peak_mib") for c in CHECKPOINTS if c <= len(rows)},
    }
    handle = getattr(model, "_fvkv_lingbot_handle", None)
    if handle is not None:
        summary["fvkv_bytes"] = handle.nbytes()
    if step is not None:
        summary["replays"], summary["eager_frames"] = sum(step.replays.values()), step.eager_steps
    return {"mode": mode, "summary": summary, "rows": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--modes", default=",".join(MODES), help=f"comma-separated, from {MODES}")
    p.add_argument("--frames", type=int, default=None, help="frames per stream (default 1000; --tiny: 12)")
    p.add_argument("--window", type=int, default=None, help="LingBot-Map's window (default 64; --tiny: 3)")
    p.add_argument("--scale-frames", type=int, default=None, help="scale frames (default 8; --tiny: 2)")
    p.add_argument("--camera-iterations", type=int, default=4)
    p.add_argument("--special-capacity", type=int, default=256, help="fvkv: evicted frames whose specials are kept")
    p.add_argument("--fvkv-camera", default="bounded", choices=("bounded", "host"), help="fvkv modes' camera head")
    p.add_argument("--policy", default="kcenter", help="fvkv mode's policy (fvkv-fifo is always fifo)")
    p.add_argument("--warmup", type=int, default=10, help="streamed frames left out of the steady median")
    p.add_argument("--compile", action="store_true", help="torch.compile what no mode patches (see _compile)")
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
    if args.one:
        print(json.dumps(run_mode(args.one, args)))
        return 0
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        p.error(f"unknown modes {unknown}; known: {MODES}")
    env = {**environment(), "flashinfer": package_version("flashinfer-python"), "lingbot_map": _lingbot_version()}
    results, rows = [], []
    for mode in modes:
        cmd = [sys.executable, str(Path(__file__).resolve()), *_child_argv(args), "--one", mode]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
        if proc.returncode != 0:
            results.append({"mode": mode, "failed": proc.stderr.strip().splitlines()[-1:] or ["?"]})
            print(f"{mode}: FAILED\n{proc.stderr[-2000:]}", file=sys.stderr)
            continue
        result = json.loads(proc.stdout.strip().splitlines()[-1])
        rows += [{**row, **env} for row in result.pop("rows", [])]
        results.append(result)
        print(f"{mode}: {result.get('summary') or result.get('skipped')}")
    stem = "lingbot_tiny" if tiny else "lingbot"
    csv_path = write_csv(results_path(stem, env, directory=args.out_dir), rows)
    json_path = results_path(stem, env, ".json", directory=args.out_dir)
    json_path.write_text(json.dumps({"env": env, "config": _config(args), "results": results}, indent=2))
    print(f"wrote {csv_path} and {json_path}")
    return 0 if all("failed" not in r for r in results) else 1


def _child_argv(args) -> list[str]:
    """The options a mode's own process needs (everything but --modes and --out-dir)."""
    argv = ["--frames", str(args.frames), "--window", str(args.window), "--scale-frames", str(args.scale_frames)]
    argv += ["--camera-iterations", str(args.camera_iterations), "--special-capacity", str(args.special_capacity)]
    argv += ["--policy", args.policy, "--warmup", str(args.warmup), "--fvkv-camera", args.fvkv_camera]
    return argv + (["--compile"] if args.compile else []) + (["--tiny"] if args.tiny else [])


def _config(args) -> dict:
    keys = ("frames", "window", "scale_frames", "camera_iterations", "special_capacity", "policy", "fvkv_camera")
    keys += ("compile", "tiny")
    return {k: getattr(args, k) for k in keys}


def _lingbot_version() -> str:
    installed = package_version("lingbot-map")
    if installed != "absent":
        return installed
    return "checkout" if _CHECKOUT.is_dir() else "absent"


if __name__ == "__main__":
    sys.exit(main())
