"""``fvkv demo``: stream a simulated long sequence through FrameKVCache and compare with FIFO.

No model, no download: the stream is :mod:`fvkv.synthetic`'s embedded route (a camera that moves,
pauses and revisits places). Prints the constant memory, the per-frame cost and how many distinct
places the retained frames cover under each policy, and writes a CSV, a JSON summary and a PNG plot.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fvkv.cli._out import check_writable
from fvkv.cli.options import add_device_argument, add_retention_arguments, resolve_device, retention_from_args


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fvkv demo``."""
    from fvkv.policies import FRAME_POLICIES

    p = subparsers.add_parser(
        "demo",
        help="simulated long stream: constant memory, per-frame cost, coverage vs FIFO",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--frames", type=int, default=800, help="stream length")
    add_retention_arguments(
        p,
        which=("mid_capacity", "recent", "policy", "seed", "backend"),
        frame_policies_only=True,
        helps={
            "policy": "mid-term policy of the main cache",
            "seed": "seed of the simulated stream and of the random policy",
        },
    )
    p.add_argument(
        "--compare", default="fifo", choices=FRAME_POLICIES, help="policy of the comparison cache (same budget)"
    )
    p.add_argument("--layers", type=int, default=4, help="layers of the simulated model")
    p.add_argument("--heads", type=int, default=4, help="attention heads")
    p.add_argument("--tokens", type=int, default=64, help="tokens per frame")
    p.add_argument("--head-dim", type=int, default=32, help="head dimension")
    p.add_argument("--places", type=int, default=12, help="distinct places on the simulated route")
    add_device_argument(p)
    p.add_argument("--out", type=Path, default=Path("fvkv-demo"), help="output folder")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plot")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``fvkv demo`` for parsed arguments; returns the exit status."""
    import torch

    from fvkv.synthetic import SyntheticStreamSpec, compare_policies, write_comparison

    retention = retention_from_args(args, command="demo")
    device = resolve_device(args.device, command="demo")
    for option in ("frames", "layers", "heads", "tokens", "head_dim", "places"):
        if getattr(args, option) < 1:
            raise SystemExit(f"fvkv demo: --{option.replace('_', '-')} must be >= 1, got {getattr(args, option)}")
    check_writable(args.out, command="demo")  # before the run, not after it
    if device.type == "cpu":
        # The cache's ops are tiny; intra-op threads only add wake-up latency (and stall when the cores are
        # shared), so the CPU demo runs them on one thread.
        torch.set_num_threads(1)
    spec = SyntheticStreamSpec(
        frames=args.frames,
        num_layers=args.layers,
        num_heads=args.heads,
        tokens_per_frame=args.tokens,
        head_dim=args.head_dim,
        num_places=args.places,
        seed=retention.seed,
    )
    result = compare_policies(spec, retention, compare=args.compare, device=device, progress=not args.no_progress)
    written = write_comparison(result, args.out, plot=not args.no_plot)

    s, policy, compare = result.summary, result.policy, result.compare
    print(
        f"memory: {s['cache_bytes'] / 2**20:.2f} MiB of K/V for {s['budget_frames']} frames, constant over "
        f"{s['frames']} frames (an unbounded cache would hold {s['unbounded_bytes_at_end'] / 2**20:.1f} MiB)"
    )
    print(
        f"cost:   {s['median_ms_per_frame']:.3f} ms per frame (median, {args.layers} layers, "
        f"{s['device']}, backend {s['backend']})"
    )
    print(
        f"memory covers {s[f'places_{policy}']} of {s['places_seen']} places with {policy}, "
        f"{s[f'places_{compare}']} with {compare} (same budget; mean over the stream "
        f"{s['mean_places'][policy]:.1f} vs {s['mean_places'][compare]:.1f})"
    )
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
