"""``fvkv demo``: stream a simulated long sequence through FrameKVCache and compare with FIFO.

No model, no download: the stream is :mod:`fvkv.synthetic`'s embedded route (a camera that moves,
pauses and revisits places). Prints the constant memory, the per-frame cost and how many distinct
places the retained frames cover under each policy, and writes a CSV, a JSON summary and a PNG plot.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from fvkv.cache import FrameKVCache
from fvkv.config import FRAME_POLICIES, FrameKVConfig
from fvkv.synthetic import SyntheticStream, SyntheticStreamSpec


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="simulated long stream: constant memory, per-frame cost, coverage vs FIFO",
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--frames", type=int, default=800, help="stream length")
    p.add_argument("--mid-capacity", type=int, default=16, help="M, frames in the mid-term bank")
    p.add_argument("--recent", type=int, default=0, help="K newest frames always kept")
    p.add_argument("--policy", default="kcenter", choices=FRAME_POLICIES,
                   help="mid-term policy of the main cache")
    p.add_argument("--compare", default="fifo", choices=FRAME_POLICIES,
                   help="policy of the comparison cache (same budget)")
    p.add_argument("--layers", type=int, default=4, help="layers of the simulated model")
    p.add_argument("--heads", type=int, default=4, help="attention heads")
    p.add_argument("--tokens", type=int, default=64, help="tokens per frame")
    p.add_argument("--head-dim", type=int, default=32, help="head dimension")
    p.add_argument("--places", type=int, default=12, help="distinct places on the simulated route")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated stream")
    p.add_argument("--device", default="auto", help="'auto' (CUDA if available), 'cpu' or 'cuda'")
    p.add_argument("--backend", default="auto", choices=["auto", "triton", "torch"], help="op backend")
    p.add_argument("--out", type=Path, default=Path("fvkv-demo"), help="output folder")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plot")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def _coverage(cache: FrameKVCache, places: list[int], layer: int = 0) -> int:
    ids = cache.frame_ids(layer)[0].tolist()
    return len({places[f] for f in ids if f >= 0})


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    device = torch.device("cuda" if (args.device == "auto" and torch.cuda.is_available()) else
                          ("cpu" if args.device == "auto" else args.device))
    spec = SyntheticStreamSpec(frames=args.frames, num_layers=args.layers, num_heads=args.heads,
                               tokens_per_frame=args.tokens, head_dim=args.head_dim, num_places=args.places,
                               seed=args.seed)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    if device.type == "cpu":
        # The cache's ops are tiny; intra-op threads only add wake-up latency (and stall badly when
        # the cores are shared), so the CPU demo runs them on one thread.
        torch.set_num_threads(1)
    base = FrameKVConfig(num_layers=args.layers, num_heads=args.heads, head_dim=args.head_dim,
                         tokens_per_frame=args.tokens, mid_capacity=args.mid_capacity, recent=args.recent,
                         dtype=dtype, backend=args.backend)
    main = FrameKVCache(base.replace(policy=args.policy), device=device)
    other = FrameKVCache(base.replace(policy=args.compare), device=device)
    stream = SyntheticStream(spec, device=device, dtype=dtype)
    frame_bytes = 2 * args.layers * args.heads * args.tokens * args.head_dim * dtype.itemsize

    rows, places, timeline = [], [], []
    for t, keys, values, place in tqdm(stream, total=len(stream), desc="fvkv demo", unit="frame",
                                       disable=args.no_progress):
        places.append(place)
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        for l in range(args.layers):
            main.update(keys[l], values[l], l)
        main.end_frame()
        if device.type == "cuda":
            torch.cuda.synchronize()
        ms = (time.perf_counter() - start) * 1e3
        for l in range(args.layers):
            other.update(keys[l], values[l], l)
        other.end_frame()
        retained = main.frame_ids(0)[0].tolist()
        timeline.append(retained)
        rows.append({
            "frame": t, "place": place, "ms": round(ms, 4), "cache_bytes": main.nbytes(),
            "unbounded_bytes": (t + 1) * frame_bytes,
            "places_seen": len(set(places)),
            f"places_{args.policy}": _coverage(main, places), f"places_{args.compare}": _coverage(other, places),
            "retained": " ".join(map(str, retained)),
        })

    args.out.mkdir(parents=True, exist_ok=True)
    _write_csv(args.out / "demo.csv", rows)
    steady = [r["ms"] for r in rows[main.cfg.num_slots:]] or [r["ms"] for r in rows]
    last = rows[-1]
    summary = {
        "device": str(device) if device.type == "cpu" else torch.cuda.get_device_name(device),
        "backend": main.backend, "frames": args.frames, "budget_frames": main.cfg.budget_frames,
        "cache_bytes": main.nbytes(), "cache_bytes_constant": len({r["cache_bytes"] for r in rows}) == 1,
        "unbounded_bytes_at_end": last["unbounded_bytes"], "median_ms_per_frame": statistics.median(steady),
        "places_seen": last["places_seen"], f"places_{args.policy}": last[f"places_{args.policy}"],
        f"places_{args.compare}": last[f"places_{args.compare}"],
        "mean_places": {p: statistics.mean(r[f"places_{p}"] for r in rows) for p in (args.policy, args.compare)},
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    if not args.no_plot:
        from fvkv.plots import plot_demo

        plot_demo(args.out / "demo.png", rows, timeline, args.policy, args.compare)
    print(f"memory: {main.nbytes() / 2**20:.2f} MiB of K/V for {main.cfg.budget_frames} frames, constant over "
          f"{args.frames} frames (an unbounded cache would hold {last['unbounded_bytes'] / 2**20:.1f} MiB)")
    print(f"cost:   {summary['median_ms_per_frame']:.3f} ms per frame (median, {args.layers} layers, "
          f"{summary['device']}, backend {main.backend})")
    print(f"memory covers {last[f'places_{args.policy}']} of {last['places_seen']} places with {args.policy}, "
          f"{last[f'places_{args.compare}']} with {args.compare} (same budget; mean over the stream "
          f"{summary['mean_places'][args.policy]:.1f} vs {summary['mean_places'][args.compare]:.1f})")
    print(f"wrote {args.out / 'demo.csv'}, {args.out / 'summary.json'}"
          + ("" if args.no_plot else f", {args.out / 'demo.png'}"))
    return 0


def _write_csv(path: Path, rows: list[dict]) -> None:
    import csv

    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
