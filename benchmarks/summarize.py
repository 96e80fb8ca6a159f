"""Markdown tables and target checks from one run's results (the README's benchmark section is built from them).

Usage: python benchmarks/summarize.py KERNELS_CSV STREAM_JSON [--targets-out targets.json]
Either path may be "-" to skip it. Every number printed is read from the files; nothing is assumed.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
from pathlib import Path

FRAMES = (1, 10, 50, 100, 500, 1000, 2000)


def _num(x):
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def kernel_table(rows: list[dict]) -> list[str]:
    """One line per op and provider: median (p20-p80) us, GB/s and fraction of the copy ceiling."""
    out = ["| op | provider | median us (p20-p80) | GB/s | of copy |", "|---|---|---|---|---|"]
    for r in rows[1:]:
        if _num(r.get("median_us")) is None:
            out.append(f"| {r['op']} | {r['provider']} | {r.get('note') or 'not timed'} | | |")
            continue
        frac = _num(r.get("frac_of_copy"))
        out.append(
            f"| {r['op']} | {r['provider']} | {float(r['median_us']):.1f} ({float(r['p20_us']):.1f}-"
            f"{float(r['p80_us']):.1f}) | {r.get('gbps') or ''} | {'' if frac is None else f'{frac:.0%}'} |"
        )
    return out


def kernel_targets(rows: list[dict]) -> dict:
    t = {(r["op"], r["provider"]): r for r in rows}
    med = {k: _num(r.get("median_us")) for k, r in t.items()}
    checks = {}
    ef = med.get(("end_frame", "triton"))
    if ef:
        # Eager: one call's time between events, host launch gaps included (not the GPU time when host-bound).
        checks["end_frame_triton_us"] = {"value": ef, "target": "(eager, launch gaps included)"}
        for other, need in (("torch", 10), ("torch.compile", 2)):
            if med.get(("end_frame", other)):
                ratio = med[("end_frame", other)] / ef
                checks[f"end_frame_speedup_vs_{other}"] = {
                    "value": round(ratio, 2),
                    "target": f">= {need}",
                    "met": ratio >= need,
                }
    efg = med.get(("end_frame", "triton-graph"))
    if efg:  # the target's "GPU time": the same call replayed as a CUDA graph, kernels back to back
        checks["end_frame_triton_gpu_us"] = {"value": efg, "target": "<= 60", "met": efg <= 60}
        if med.get(("end_frame", "torch-graph")):
            ratio = med[("end_frame", "torch-graph")] / efg
            checks["end_frame_gpu_speedup_vs_torch"] = {"value": round(ratio, 2), "target": ">= 10", "met": ratio >= 10}
    for provider in ("triton", "triton-graph"):
        up = t.get(("update", provider))
        if up and _num(up.get("copy_gbps")):
            copy_us = float(up["bytes_moved"]) / (float(up["copy_gbps"]) * 1e9) * 1e6
            name = "update_triton_us_vs_copy_us" + ("" if provider == "triton" else "_graph")
            checks[name] = {"value": [med[("update", provider)], round(copy_us, 2)], "target": "copy + launch latency"}
    pg = t.get(("paged_gather", "triton"))
    if pg and _num(pg.get("frac_of_copy")):
        checks["paged_gather_frac_of_copy"] = {
            "value": float(pg["frac_of_copy"]),
            "target": ">= 0.8",
            "met": float(pg["frac_of_copy"]) >= 0.8,
        }
    return checks


def stream_table(results: list[dict]) -> list[str]:
    """ms per frame (wall, median of 5) and GiB allocated at the checkpoint frames, GPU ms of one steady frame."""
    head = "| mode | " + " | ".join(f"f{f} ms / GiB" for f in FRAMES) + " | GPU ms (steady) | peak GiB |"
    out = [head, "|---" * (len(FRAMES) + 3) + "|"]
    for r in results:
        if "at" not in r:
            extra = r.get("error") or (f"{r['ms_median']:.2f} ms" if "ms_median" in r else "")
            out.append(f"| {r['mode']} | {extra} |" + " |" * (len(FRAMES) + 1))
            continue
        cells = []
        for f in FRAMES:
            p = _point(r, f)
            cells.append(f"{p['ms']:.1f} / {p['mem_gib']:.2f}" if p else "")
        gpu = r.get("gpu_ms_steady")
        out.append(
            f"| {r['mode']}{' (OOM at ' + str(r['oom_at']) + ')' if r.get('oom_at') else ''} | "
            + " | ".join(cells)
            + f" | {'' if gpu is None else f'{gpu:.1f}'} | {r.get('peak_gib', '')} |"
        )
    return out


def _point(r: dict, f: int) -> dict | None:
    """The checkpoint entry of frame ``f`` (JSON keys are strings, in-memory results ints), or None."""
    at = r.get("at") or {}
    return at.get(str(f)) or at.get(f)


def _at(r: dict, f: int):
    p = _point(r, f)
    return None if p is None else p["ms"]


def stream_targets(results: list[dict]) -> dict:
    by = {r["mode"]: r for r in results}
    checks = {}
    M = next((r.get("M") for r in results if r.get("M")), 24)
    full_at = M + 1  # frames 0..M fill first frame + M (no anchors); frame M+1 is the first steady one
    for mode in ("fvkv-graph", "fvkv-triton", "fvkv-torch", "fvkv-graph-torch"):
        r = by.get(mode)
        if not r or "lat_ms" not in r:
            continue
        lat, mem = r["lat_ms"], r["mem_gib"]
        # The profiled frame's wall time is the profiler's start-up, not a frame's latency: left out.
        skip = (r.get("profiled_frame") or 0) - 1
        if _at(r, 1000) and _at(r, 100):
            ratio = _at(r, 1000) / _at(r, 100)
            checks[f"{mode}_f1000_over_f100"] = {"value": round(ratio, 3), "target": "<= 1.05", "met": ratio <= 1.05}
        steady = [x for i, x in enumerate(lat) if i >= full_at + 5 and i != skip]
        if len(steady) >= 10:
            med = statistics.median(steady)
            # The warm-up and the first frames of the full pool, where a runner switching phase (a capture,
            # an eager frame) would show: every frame before the steady window except the first.
            warm = [x for i, x in enumerate(lat) if 1 <= i < full_at + 5 and i != skip]
            checks[f"{mode}_warmup_over_steady"] = {
                "value": {"max": round(max(warm) / med, 2), "median": round(statistics.median(warm) / med, 2)},
                "target": "<= 1.5",
                "met": max(warm) / med <= 1.5,
            }
            after = mem[full_at + 5 :]
            checks[f"{mode}_memory_constant_once_full"] = {
                "value": [min(after), max(after)],
                "met": max(after) == min(after),
            }
        if r.get("frames", 0) >= 2000 and r.get("peak_gib_at_100") is not None:
            checks[f"{mode}_peak_2000_equals_peak_100"] = {
                "value": [r["peak_gib"], r["peak_gib_at_100"]],
                "met": r["peak_gib"] == r["peak_gib_at_100"],
            }
    g = by.get("fvkv-graph")
    if g and _at(g, 100):
        for other, need in (("fifo", 3), ("unbounded", 10)):
            if by.get(other) and _at(by[other], 100):
                ratio = _at(by[other], 100) / _at(g, 100)
                checks[f"graph_speedup_vs_{other}_f100"] = {
                    "value": round(ratio, 2),
                    "target": f">= {need}",
                    "met": ratio >= need,
                }
    nc, sd = by.get("nocache", {}).get("gpu_ms_steady"), by.get("sdpa", {}).get("ms_median")
    if g and g.get("gpu_ms_steady") is not None and nc is not None and sd is not None:
        bound = nc + sd + 2
        checks["graph_gpu_ms_vs_floor"] = {
            "value": round(g["gpu_ms_steady"], 2),
            "target": f"<= nocache {nc:.2f} + sdpa {sd:.2f} + 2 = {bound:.2f}",
            "met": g["gpu_ms_steady"] <= bound,
        }
    soak = by.get("soak")
    if soak and "memory_constant" in soak:
        checks["soak_memory_constant"] = {"value": soak["frames"], "met": soak["memory_constant"]}
    return checks


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("kernels_csv")
    p.add_argument("stream_json")
    p.add_argument("--targets-out", type=Path, default=None)
    args = p.parse_args(argv)
    targets = {}
    if args.kernels_csv != "-":
        rows = list(csv.DictReader(open(args.kernels_csv)))
        print(
            f"Kernels: {rows[0]['gpu']}, torch {rows[0]['torch']}, triton {rows[0]['triton']}, {rows[0]['date']}; "
            f"device copy {rows[0]['gbps']} GB/s\n"
        )
        print("\n".join(kernel_table(rows)) + "\n")
        targets["kernels"] = kernel_targets(rows)
    if args.stream_json != "-":
        results = json.loads(Path(args.stream_json).read_text())
        env = next((r for r in results if "gpu" in r), {})
        print(f"Stream: {env.get('gpu')}, torch {env.get('torch')}, triton {env.get('triton')}, {env.get('date')}\n")
        print("\n".join(stream_table(results)) + "\n")
        targets["stream"] = stream_targets(results)
    print(json.dumps(targets, indent=1))
    if args.targets_out:
        args.targets_out.write_text(json.dumps(targets, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
