"""Host-memory soak of a FrameKVCache fed inputs that require grad (no ``torch.no_grad()``), on the CPU.

A small "model" (linear maps with trainable weights) makes each frame's keys, values, query and frame
statistics, so every tensor the cache receives carries an autograd graph, as in a training-mode forward.
The cache must store values only (``update`` detaches on write): its pool never gets a ``grad_fn`` and no
frame's graph outlives the frame, so host memory stays flat. The script samples the process's resident
set size (psutil, else ``/proc/self/statm``, else ``resource``'s peak) at frame 1 and every
``--sample-every`` frames, and reports the growth between ``--baseline-frame`` (default 1,000) and the last
frame (default 10,000); the target is within 5%.

Usage: python benchmarks/soak_grad.py [--frames 10000] [--sample-every 1000] [--out benchmarks/results]
Writes ``soak_grad_<gpu>_<date>.json`` (configuration, machine tags, samples, growth, verdict) and a ``.csv`` of the
samples. Exit status 0 also when the target is missed (pass ``--strict`` to make it 1); 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, add_retention_flags, environment, results_path, retention_of, write_csv  # noqa: E402

from fvkv.options import RetentionOptions  # noqa: E402

#: A small pool that fills and evicts within a short CPU run, with anchors promoted often.
SOAK_RETENTION = RetentionOptions(
    mid_capacity=4, num_anchors=2, anchor_gap=5, tau_conf=0.1, tau_novel=0.01, anchor_window=16, backend="torch"
)

TARGET_GROWTH = 0.05


def rss_reader():
    """``(name, read)``: how this process's resident set size is read, and a function returning it in bytes."""
    try:
        import psutil

        process = psutil.Process()
        return "psutil", lambda: int(process.memory_info().rss)
    except ImportError:
        pass
    statm = Path("/proc/self/statm")
    if statm.exists():
        page = os.sysconf("SC_PAGE_SIZE")
        return "/proc/self/statm", lambda: int(statm.read_text().split()[1]) * page
    scale = 1 if sys.platform == "darwin" else 1024  # ru_maxrss is bytes on macOS, KiB on Linux
    return "resource.ru_maxrss (peak)", lambda: int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * scale


def machine_tags() -> dict[str, object]:
    """The CPU this ran on (the results' ``gpu`` tag is ``cpu`` for a CPU run)."""
    model = platform.processor()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {
        "machine": platform.machine(),
        "cpu_model": model or "unknown",
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "torch_threads": torch.get_num_threads(),
    }


class TinyModel(torch.nn.Module):
    """Trainable maps from a frame's input to its per-layer q/k/v and its statistics (all requiring grad)."""

    def __init__(self, layers: int, heads: int, head_dim: int, image: int):
        super().__init__()
        self.layers, self.heads, self.head_dim, self.image = layers, heads, head_dim, image
        width = heads * head_dim
        self.qkv = torch.nn.ModuleList(torch.nn.Linear(width, 3 * width) for _ in range(layers))
        self.conf = torch.nn.Linear(width, 1)
        self.pix = torch.nn.Linear(width, 3)
        self.pose = torch.nn.Linear(width, 9)

    def stats(self, x: torch.Tensor):
        from fvkv import FrameStats

        B, N, _ = x.shape
        side = self.image
        feat = x.mean(dim=1)  # [B, width]
        conf = 1 + F.softplus(self.conf(x)).view(B, N).repeat(1, side * side // N + 1)[:, : side * side]
        image = torch.sigmoid(self.pix(x)).mean(dim=1)[:, :, None, None] * torch.rand(B, 3, side, side)
        return FrameStats(confidence=conf.view(B, side, side), image=image, pose_enc=self.pose(feat))


def run(args) -> dict:
    from fvkv import FrameKVCache, FrameKVConfig

    torch.set_num_threads(args.threads)
    torch.manual_seed(retention_of(args).seed)
    L, B, H, N, D = args.layers, args.batch, args.heads, args.tokens, args.head_dim
    cfg = FrameKVConfig(
        num_layers=L,
        num_heads=H,
        head_dim=D,
        tokens_per_frame=N,
        batch_size=B,
        dtype=torch.float32,
        retention=retention_of(args),
    )
    cache = FrameKVCache(cfg)
    model = TinyModel(L, H, D, image=16)
    source, read_rss = rss_reader()
    marks = {1, args.baseline_frame, args.frames} | set(range(args.sample_every, args.frames + 1, args.sample_every))
    samples = []
    out_norm = 0.0
    started = time.perf_counter()
    for frame in range(1, args.frames + 1):
        x = torch.randn(B, N, H * D)
        for l in range(L):
            q, k, v = model.qkv[l](x).view(B, N, 3, H, D).permute(2, 0, 3, 1, 4).unbind(0)  # [B, H, N, D] each
            k_all, v_all = cache.update(k, v, l)
            mask = cache.attn_mask()
            out = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=mask)
            out_norm = float(out.detach().norm())  # the output carries the query's graph, never the cache's
        cache.end_frame(model.stats(x))
        del x, q, k, v, k_all, v_all, out
        if frame in marks:
            gc.collect()
            samples.append(
                {
                    "frame": frame,
                    "rss_bytes": read_rss(),
                    "gc_objects": len(gc.get_objects()),
                    "pool_bytes": cache.nbytes(),
                    "pool_has_grad_fn": cache.k_pool.grad_fn is not None,
                    "anchors_held": int(sum(len(a) for a in cache.tiers(0)["anchors"])),
                    "seconds": round(time.perf_counter() - started, 3),
                }
            )
            if args.verbose:
                s = samples[-1]
                print(
                    f"frame {frame:>6}: rss {s['rss_bytes'] / 2**20:8.2f} MiB, {s['gc_objects']} objects, "
                    f"{s['seconds']:.1f} s",
                    flush=True,
                )
    by_frame = {s["frame"]: s for s in samples}
    base, last = by_frame[args.baseline_frame], by_frame[args.frames]
    growth = (last["rss_bytes"] - base["rss_bytes"]) / base["rss_bytes"]
    return {
        "benchmark": "soak_grad",
        "config": {**cfg.to_dict(), "frames": args.frames, "inputs_require_grad": True, "no_grad": False},
        "env": {**environment(), **machine_tags()},
        "rss_source": source,
        "samples": samples,
        "baseline_frame": args.baseline_frame,
        "last_frame": args.frames,
        "rss_growth_bytes": last["rss_bytes"] - base["rss_bytes"],
        "rss_growth_fraction": growth,
        "gc_objects_growth": last["gc_objects"] - base["gc_objects"],
        "target_growth_fraction": TARGET_GROWTH,
        "within_target": abs(growth) <= TARGET_GROWTH and not any(s["pool_has_grad_fn"] for s in samples),
        "last_output_norm": out_norm,
        "seconds": round(time.perf_counter() - started, 3),
    }


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=10_000)
    p.add_argument("--sample-every", type=int, default=1000)
    p.add_argument("--baseline-frame", type=int, default=1000, help="the frame growth is measured from")
    p.add_argument("--layers", type=int, default=2)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--heads", type=int, default=2)
    p.add_argument("--tokens", type=int, default=8)
    p.add_argument("--head-dim", type=int, default=16)
    add_retention_flags(
        p,
        ("mid_capacity", "anchors", "anchor_gap", "seed"),
        defaults=SOAK_RETENTION,
        helps={"seed": "seed of the synthetic keys and values (and of the random policy)"},
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=RESULTS_DIR, help="directory of the result files")
    p.add_argument("--tag", default="", help="inserted in the file names (soak_grad<_tag>_cpu_<date>)")
    p.add_argument("--strict", action="store_true", help="exit 1 when the growth is over the target")
    p.add_argument("--verbose", action="store_true", help="print every sample")
    args = p.parse_args(argv)
    for name in (
        "frames",
        "sample_every",
        "baseline_frame",
        "layers",
        "batch",
        "heads",
        "tokens",
        "head_dim",
        "threads",
    ):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.baseline_frame > args.frames:
        p.error(f"--baseline-frame ({args.baseline_frame}) must be <= --frames ({args.frames})")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    result = run(args)
    prefix = "soak_grad" + (f"_{args.tag}" if args.tag else "")
    json_path = results_path(prefix, result["env"], ".json", args.out)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(result, indent=2) + "\n")
    csv_path = write_csv(
        results_path(prefix, result["env"], ".csv", args.out),
        [
            {**s, "torch": result["env"]["torch"], "machine": result["env"]["cpu_model"], "date": result["env"]["date"]}
            for s in result["samples"]
        ],
    )
    base = next(s for s in result["samples"] if s["frame"] == args.baseline_frame)
    last = result["samples"][-1]
    print(
        f"soak_grad: {args.frames} frames, inputs requiring grad, torch {result['env']['torch']}, "
        f"{result['env']['cpu_model']}, {result['env']['date']}"
    )
    print(
        f"  RSS ({result['rss_source']}) at frame {args.baseline_frame}: {base['rss_bytes'] / 2**20:.2f} MiB; "
        f"at frame {last['frame']}: {last['rss_bytes'] / 2**20:.2f} MiB; growth "
        f"{result['rss_growth_bytes'] / 2**20:+.2f} MiB ({100 * result['rss_growth_fraction']:+.2f}%, target "
        f"within {100 * TARGET_GROWTH:.0f}%): {'OK' if result['within_target'] else 'OVER TARGET'}"
    )
    print(
        f"  gc objects {base['gc_objects']} -> {last['gc_objects']}; pool {last['pool_bytes']} bytes; "
        f"pool grad_fn: {last['pool_has_grad_fn']}; {result['seconds']:.1f} s"
    )
    print(f"  wrote {json_path} and {csv_path}")
    return 1 if args.strict and not result["within_target"] else 0


if __name__ == "__main__":
    sys.exit(main())
