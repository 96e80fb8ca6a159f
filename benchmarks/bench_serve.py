"""Load test of ``fvkv serve``: sessions over loopback WebSockets beside ``stream_many`` in-process, same frames.

One server (``fvkv.serve.build_server``, lanes = sessions) on the loopback address; each session a client thread
that streams its own frames (a window of the synthetic camera sweep, one offset per session) with as many frames
in flight as the server's per-session queue (so none is dropped). Reported: sessions, frames, frames/s (steady:
after each session's first ``--warm`` frames, which hold the compile and the graph capture), latency percentiles
(send to result, ms: p50, p90, p99) and the same run of ``stream_many`` in-process (frames/s, step latency), with
the serving overhead ``in-process frames/s / served frames/s - 1`` (target: <= 10 % with 8 sessions on a GPU).

Usage: STREAMVGGT_SRC=.third_party/src python benchmarks/bench_serve.py --tiny --sessions 3 --frames 6   # CPU
       STREAMVGGT_SRC=.third_party/src python benchmarks/bench_serve.py --checkpoint ckpt.pth --sessions 8 \\
           --frames 64 --cuda-graph                                                                      # GPU
Writes benchmarks/results/serve_<gpu>_<date>.json (tagged with GPU, versions and date). Bounded: ``--timeout``
seconds for the served run (it fails past it).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_retention_flags, environment, results_path, retention_of  # noqa: E402
from _common import streamvggt_on_path as _src_on_path  # noqa: E402

OUTPUTS = ("pose_enc", "depth", "depth_conf")


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p90": None, "p99": None}
    ordered = sorted(values)

    def at(q):
        return round(ordered[min(len(ordered) - 1, int(q * (len(ordered) - 1) + 0.5))], 3)

    return {"p50": at(0.5), "p90": at(0.9), "p99": at(0.99)}


def _steady_fps(times: list[list[float]], warm: int) -> float | None:
    """Frames/s from the moment every session had its ``warm`` first results to the last result."""
    if any(len(t) <= warm for t in times):
        return None
    start = max(t[warm - 1] for t in times) if warm else min(t[0] for t in times)
    end = max(t[-1] for t in times)
    counted = sum(sum(1 for x in t if x > start) for t in times)
    return counted / (end - start) if end > start else None


def run_in_process(model, sources, *, device, cuda_graph, warm, **cache_options) -> dict:
    from fvkv.integrations.streamvggt import stream_many

    times = [[] for _ in sources]
    began = time.perf_counter()
    last, steps = began, []
    for index, _, _ in stream_many(
        model, sources, lanes=len(sources), outputs=OUTPUTS, device=device, cuda_graph=cuda_graph, progress=False,
        **cache_options,
    ):  # fmt: skip
        now = time.perf_counter()
        if now - last > 1e-6:
            steps.append((now - last) * 1e3)
        last = now
        times[index].append(now)
    wall = time.perf_counter() - began
    return {
        "frames": sum(len(t) for t in times),
        "wall_s": round(wall, 3),
        "frames_per_s": round(_steady_fps(times, warm) or 0.0, 3),
        "step_ms": _percentiles(steps[warm:]),
    }


def run_served(model, sources, *, device, cuda_graph, warm, timeout, prepare=None, **cache_options) -> dict:
    from fvkv.serve import Client, ServeOptions, build_server

    options = ServeOptions(port=0, max_fps=None, max_waiting=0, session_timeout_s=timeout, wait_timeout_s=timeout)
    server = build_server(
        model, lanes=len(sources), options=options, device=device, cuda_graph=cuda_graph, prepare=prepare,
        **cache_options,
    )  # fmt: skip
    times = [[] for _ in sources]
    latency = [[] for _ in sources]
    dropped = [None] * len(sources)
    errors = []

    def client(i):
        try:
            with Client(server.url, timeout=timeout).session(depth="f16") as session:
                sent = {}

                def frames():
                    for frame in sources[i]:
                        sent[len(sent)] = time.perf_counter()
                        yield frame

                for result in session.stream(frames()):
                    now = time.perf_counter()
                    times[i].append(now)
                    latency[i].append((now - sent[result.seq]) * 1e3)
                    dropped[i] = result.dropped
        except Exception as err:  # reported, and the run fails below
            errors.append(f"session {i}: {err}")

    with server:
        began = time.perf_counter()
        threads = [threading.Thread(target=client, args=(i,), daemon=True) for i in range(len(sources))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=max(1.0, timeout - (time.perf_counter() - began)))
        wall = time.perf_counter() - began
        stats = server.sessions.snapshot()
    if errors or any(t.is_alive() for t in threads):
        raise RuntimeError(f"the served run failed or ran past --timeout {timeout} s: {errors}")
    steady = [ms for per in latency for ms in per[warm:]]
    return {
        "sessions": len(sources),
        "frames": sum(len(t) for t in times),
        "wall_s": round(wall, 3),
        "frames_per_s": round(_steady_fps(times, warm) or 0.0, 3),
        "latency_ms": _percentiles(steady),
        "dropped": dropped,
        "server": {k: stats[k] for k in ("steps_total", "mean_step_ms", "errors_total")},
    }


def bench(model, sources, *, device="cpu", cuda_graph=False, warm=2, timeout=600.0, prepare=None, **cache_options):
    """Both runs over ``sources`` (one per session) with one model; returns the results dict."""
    inproc = run_in_process(model, sources, device=device, cuda_graph=cuda_graph, warm=warm, **cache_options)
    served = run_served(
        model, sources, device=device, cuda_graph=cuda_graph, warm=warm, timeout=timeout, prepare=prepare,
        **cache_options,
    )  # fmt: skip
    overhead = None
    if served["frames_per_s"] and inproc["frames_per_s"]:
        overhead = round(inproc["frames_per_s"] / served["frames_per_s"] - 1.0, 4)
    return {"served": served, "in_process": inproc, "overhead": overhead}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    model = p.add_mutually_exclusive_group()
    model.add_argument("--tiny", action="store_true", help="a 2-block StreamVGGT with random weights (70x56 frames)")
    model.add_argument("--checkpoint", type=Path, default=None, help="StreamVGGT checkpoint (else random weights)")
    p.add_argument("--sessions", type=int, default=8)
    p.add_argument("--frames", type=int, default=64, help="frames per session")
    p.add_argument("--warm", type=int, default=4, help="first frames of each session left out of frames/s")
    p.add_argument("--cuda-graph", action="store_true")
    add_retention_flags(p, ("mid_capacity", "anchors"))  # the README's M = 16 with 4 anchors
    p.add_argument("--timeout", type=float, default=600.0, help="seconds the served run may take")
    p.add_argument("--device", default=None)
    p.add_argument("--out", type=Path, default=None, help="results JSON (default benchmarks/results/serve_...json)")
    args = p.parse_args(argv)
    retention = retention_of(args)
    _src_on_path()
    from fvkv._files import write_json
    from fvkv.diagnostics.stand_ins import VIDEO_SIZES, random_streamvggt, synthetic_video

    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    size = "tiny" if args.tiny else "full"
    if args.checkpoint is not None:
        from fvkv.integrations.streamvggt import load_streamvggt

        net = load_streamvggt(args.checkpoint, device=device)
    else:
        net = random_streamvggt(size, device=device, seed=0)
    video = synthetic_video(args.frames + args.sessions, *VIDEO_SIZES[size], seed=0)
    sources = [video[i : i + args.frames].contiguous() for i in range(args.sessions)]
    from fvkv.serve.build import frame_preparer

    results = bench(
        net, sources, device=device, cuda_graph=args.cuda_graph, warm=args.warm, timeout=args.timeout,
        prepare=frame_preparer(size if size == "tiny" else None), mid_capacity=retention.mid_capacity,
        num_anchors=retention.num_anchors,
    )  # fmt: skip
    env = environment(device.index if device.type == "cuda" else None)
    record = {
        **env, "model": "checkpoint" if args.checkpoint else f"random-{size}", "device": str(device),
        "sessions": args.sessions, "frames_per_session": args.frames, "warm": args.warm,
        "cuda_graph": args.cuda_graph, "mid_capacity": retention.mid_capacity, "anchors": retention.num_anchors,
        **results,
    }  # fmt: skip
    path = args.out or results_path("serve", env, ".json")
    write_json(path, record, indent=1)
    served, inproc = results["served"], results["in_process"]
    print(
        f"{args.sessions} sessions: served {served['frames_per_s']} frames/s (latency ms {served['latency_ms']}), "
        f"in-process {inproc['frames_per_s']} frames/s; overhead {results['overhead']}; wrote {path}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
