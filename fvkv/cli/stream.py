"""``fvkv stream INPUT... --checkpoint PATH --out DIR``: run an installed StreamVGGT on folders or videos.

Writes per-frame depth and confidence (``depth/NNNNNN.npy``, ``conf/NNNNNN.npy``, float32 [H, W]), the
camera trajectory in TUM format (``poses_tum.txt``: ``t tx ty tz qx qy qz qw``, camera-to-world), a fused
point cloud (``points.ply``, the most confident points of every ``--cloud-every``-th frame) and a JSON log
of per-frame latency and memory (``log.json``).

One INPUT writes these into ``--out``. Several (or ``--lanes B``) run the inputs as independent streams,
B at a time in one batched step (lanes that inputs join and leave), and write each input's files into its
own folder ``--out/<name>`` (the input's file or folder name), with ``summary.json`` and the aggregate
frames/s over all inputs. Inputs whose frames differ in size cannot share a batch: they are grouped by frame
size and each group runs through the lanes in turn. Under ``torchrun --nproc_per_node G -m fvkv stream ...``
the inputs are dealt round-robin over the G processes (one GPU each, each with its own lanes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fvkv.cli.options import (
    add_device_argument,
    add_retention_arguments,
    fraction,
    int_at_least,
    resolve_device,
    retention_from_args,
)
from fvkv.view.cli import add_view_arguments

#: What the stream writes: every output StreamVGGT's heads give.
_OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fvkv stream``."""
    p = subparsers.add_parser(
        "stream",
        help="run StreamVGGT with fvkv's bounded cache on folders or videos",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "input",
        type=Path,
        nargs="+",
        help="folder of images, video file, image, camera index (0) or stream URL (rtsp://...); several: lanes",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="StreamVGGT checkpoint (torch state dict)")
    p.add_argument("--out", type=Path, default=Path("fvkv-stream"), help="output folder")
    # The camera head's cache follows frame slots: token-level policies do not apply here.
    add_retention_arguments(p, frame_policies_only=True)
    p.add_argument("--stride", type=int_at_least(1), default=1, help="keep every n-th frame")
    p.add_argument("--max-frames", type=int_at_least(1), default=None, help="stop after this many frames (per input)")
    p.add_argument(
        "--lanes",
        type=int_at_least(1),
        default=None,
        help="streams run together in one batched step (default: 1); each input is written to --out/<name>",
    )
    add_device_argument(p)
    p.add_argument(
        "--cuda-graph", action="store_true", help="replay every frame after the first as CUDA graphs (CUDA only)"
    )
    p.add_argument("--cloud-every", type=int_at_least(1), default=5, help="fuse the points of every n-th frame")
    p.add_argument(
        "--cloud-quantile",
        type=fraction,
        default=0.5,
        help="keep points whose confidence is above this quantile of their frame",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_view_arguments(p)  # --view, --view-host/-port/-points/-linger, --export glb
    p.set_defaults(func=run)
    return p


class SourceWriter:
    """Writes one stream's files into ``out`` as its frames come (depth/, conf/, then poses, cloud, log).

    ``add`` takes each yielded result with the frame's image (for the point colours); ``finish`` writes the
    trajectory, the point cloud and ``log.json``. Only the frame in flight and the cloud's kept points are
    held, never the whole stream.

    ``view`` (optional) is told of every frame and of the end: an object with ``on_result(result, image)``,
    ``finish(out, points, colors, c2w, K, image_hw)`` (exports beside ``points.ply``) and ``stats()`` (a
    dict recorded in ``log.json`` as ``"view"``, or None), for a live view or extra exports of this stream.
    """

    def __init__(self, out: Path, name: str, args: argparse.Namespace, view=None):
        self.out, self.name, self.args, self.view = out, name, args, view
        (out / "depth").mkdir(parents=True, exist_ok=True)
        (out / "conf").mkdir(exist_ok=True)
        self.poses, self.log, self.cloud_pts, self.cloud_rgb = [], [], [], []
        self.image_shape = None

    def add(self, r: dict, image, ms: float, gpu_allocated_bytes: int | None) -> None:
        """One frame: ``r`` as ``stream()`` yields it, ``image`` Tensor[3, H, W], its latency in ms."""
        import numpy as np

        i, out, args = r["frame"], self.out, self.args
        np.save(out / "depth" / f"{i:06d}.npy", r["depth"][0].float().cpu().numpy())
        np.save(out / "conf" / f"{i:06d}.npy", r["depth_conf"][0].float().cpu().numpy())
        self.poses.append(r["pose_enc"][0].float().cpu().numpy())
        if i % args.cloud_every == 0:
            conf = r["world_points_conf"][0].float().cpu().numpy()
            pts = r["world_points"][0].float().cpu().numpy()
            keep = (conf > np.quantile(conf, args.cloud_quantile)) & np.isfinite(pts).all(-1)
            self.cloud_pts.append(pts[keep])
            self.cloud_rgb.append((image.permute(1, 2, 0).numpy()[keep] * 255).astype(np.uint8))
        self.image_shape = tuple(image.shape[1:])
        if self.view is not None:
            self.view.on_result(r, image)
        self.log.append(
            {
                "frame": i,
                "ms": round(ms, 3),
                "gpu_allocated_bytes": gpu_allocated_bytes,
                "cache_bytes": r["cache_bytes"],
            }
        )

    def finish(self, info: dict) -> int:
        """Write poses, cloud and ``log.json`` (``info``: the run's facts); return the frame count."""
        import json

        import numpy as np

        from fvkv.eval.pose import pose_enc_to_c2w
        from fvkv.eval.recon import write_ply
        from fvkv.eval.tum import write_tum

        if not self.poses:
            raise SystemExit(f"fvkv stream: no frames in {self.name}")
        c2w, K = pose_enc_to_c2w(np.stack(self.poses), self.image_shape)
        write_tum(self.out / "poses_tum.txt", [i * self.args.stride for i in range(len(self.poses))], c2w)
        points, colors = np.concatenate(self.cloud_pts), np.concatenate(self.cloud_rgb)
        write_ply(self.out / "points.ply", points, colors)
        summary = {"frames": len(self.poses), **info}
        if self.view is not None:
            self.view.finish(self.out, points, colors, c2w, K, self.image_shape)
            stats = self.view.stats()
            if stats is not None:
                summary["view"] = stats
        summary["per_frame"] = self.log
        (self.out / "log.json").write_text(json.dumps(summary, indent=1, default=str))
        return len(self.poses)


def _frames(path: Path, args: argparse.Namespace, images: list):
    """The frames of one input; each is appended to ``images`` as it is read (for the point colours)."""
    from fvkv.integrations.frames import iter_frames

    for frame in iter_frames(path, stride=args.stride, max_frames=args.max_frames):
        images.append(frame)
        yield frame


def folder_names(inputs: list[Path]) -> list[str]:
    """One output folder name per input: its file stem or folder name, made unique by ``-<index>``."""
    stems = [p.name if p.is_dir() else p.stem for p in inputs]
    stems = [s or "input" for s in stems]
    return [s if stems.count(s) == 1 else f"{s}-{i}" for i, s in enumerate(stems)]


def run(args: argparse.Namespace) -> int:
    """Run ``fvkv stream`` for parsed arguments; returns the exit status."""

    # The module, not the names, so a test can stand in a small model for load_streamvggt.
    import fvkv.integrations.streamvggt as adapter

    retention = retention_from_args(args, command="stream")
    if not args.checkpoint.is_file():
        raise SystemExit(f"fvkv stream: checkpoint not found: {args.checkpoint}")
    device = resolve_device(args.device, command="stream")
    many = len(args.input) > 1 or args.lanes is not None
    if many and args.view:
        raise SystemExit("fvkv stream: --view shows one input; drop --view or pass one INPUT without --lanes")
    if many:
        return _run_many(args, retention, device)
    try:
        model = adapter.load_streamvggt(args.checkpoint, device=device)
    except ImportError as err:
        raise SystemExit(f"fvkv stream: {err}") from None
    handle = adapter.apply_fvkv_to_streamvggt(model, retention=retention)
    return _run_one(args, model, handle, device, retention)


def _gpu_bytes(device) -> int | None:
    import torch

    return torch.cuda.memory_allocated(device) if device.type == "cuda" else None


def _run_one(args, model, handle, device, retention) -> int:
    """Today's one-input run: the files straight into ``--out``."""
    import time

    import torch

    import fvkv.integrations.streamvggt as adapter
    from fvkv.view.cli import StreamView

    path, out = args.input[0], args.out
    # The handle, not handle.cache: the adapter creates its cache at the first frame.
    view = StreamView.from_args(args, cache=handle)
    writer = SourceWriter(out, str(path), args, view=view)
    images: list = []
    with view:  # closes the live view if the stream fails
        start = time.perf_counter()
        results = adapter.stream(
            model,
            _frames(path, args, images),
            outputs=_OUTPUTS,
            cuda_graph=args.cuda_graph,
            progress=not args.no_progress,
        )
        for r in results:
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            now = time.perf_counter()
            writer.add(r, images.pop(0), (now - start) * 1e3, _gpu_bytes(device))
            start = time.perf_counter()
        frames = writer.finish(_run_info(retention, handle, device))
    print(f"wrote {frames} frames to {out} (depth/, conf/, poses_tum.txt, points.ply, log.json)")
    return 0


def _run_info(retention, handle, device, **extra) -> dict:
    """The facts of a run that each ``log.json`` records (``cache_bytes``: one stream's K/V pool)."""
    import torch

    return {
        "retention": retention.to_dict(),
        "cache": handle.cache.cfg.to_dict(),
        "cache_bytes": handle.cache.nbytes() // handle.cache.cfg.batch_size,
        **extra,
        "peak_gpu_bytes": torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None,
    }


def _run_many(args, retention, device) -> int:
    import json
    import traceback

    import fvkv.integrations.streamvggt as adapter
    from fvkv.integrations.streamvggt_lanes import shard_indices

    lanes = args.lanes or 1
    names = folder_names(list(args.input))
    mine, rank, world, created = shard_indices(len(args.input))
    try:
        error, frames, wall, done = None, 0, 0.0, {}
        try:
            if mine:
                if device.type == "cuda":
                    import torch

                    torch.cuda.set_device(device)  # CUDA graphs are captured on the current device: this rank's
                model = adapter.load_streamvggt(args.checkpoint, device=device)
                handle = adapter.apply_fvkv_to_streamvggt(model, retention=retention)
                frames, wall, done = _stream_lanes(args, model, handle, device, retention, mine, names, lanes, rank)
        except ImportError as err:
            if world == 1:
                raise SystemExit(f"fvkv stream: {err}") from None
            error = f"rank {rank}: {err}"
        except (SystemExit, Exception) as err:
            if world == 1:
                raise
            error = f"rank {rank}: {err!r}\n{traceback.format_exc()}"
        parts = [(frames, wall, done, error)]
        if world > 1:
            import torch.distributed as dist

            parts = [None] * world
            # all_gather (not gather): every rank learns of a failure elsewhere and stops too.
            dist.all_gather_object(parts, (frames, wall, done, error))
        failures = [e for *_, e in parts if e is not None]
        if failures:
            raise RuntimeError("fvkv stream failed on " + "\n".join(failures))
        if rank != 0:
            return 0
        total = sum(p[0] for p in parts)
        seconds = max(p[1] for p in parts)  # the ranks run side by side: the slowest bounds the run
        ran = {name: n for p in parts for name, n in p[2].items()}
        per_source = {name: ran[name] for name in names if name in ran}  # in the order of the inputs
        fps = total / seconds if seconds > 0 else float("inf")
        summary = {
            "inputs": [str(p) for p in args.input],
            "folders": names,
            "frames": per_source,
            "total_frames": total,
            "lanes": lanes,
            "world_size": world,
            "wall_s": round(seconds, 3),
            "frames_per_s": round(fps, 3),
        }
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
        print(
            f"wrote {len(per_source)} inputs ({total} frames) to {args.out}/<name>/; {total} frames in "
            f"{seconds:.2f} s: {fps:.2f} frames/s over all lanes ({lanes} lane(s) x {world} process(es))"
        )
        return 0
    finally:
        if created:
            import torch.distributed as dist

            dist.destroy_process_group()


def _frame_size(path: Path, args: argparse.Namespace):
    """(H, W) of a file or folder input's first frame as the stream reads it; None when it has none, or is not
    on disk (a live source is not opened twice: such inputs share one group, which refuses mixed sizes)."""
    from fvkv.integrations.frames import iter_frames

    if not path.exists():
        return None
    frames = iter_frames(path, stride=args.stride, max_frames=args.max_frames)
    first = next(frames, None)
    frames.close()
    return None if first is None else tuple(first.shape[1:])


def _stream_lanes(args, model, handle, device, retention, mine, names, lanes, rank) -> tuple[int, float, dict]:
    """Run this process's inputs through ``lanes`` lanes; return (frames, wall seconds, {name: frames}).

    The lanes of one step are rows of one batch, so inputs are grouped by frame size (the size of each
    input's first frame, in the order sizes first appear) and each group runs through its own lanes.
    """
    import time

    import torch

    import fvkv.integrations.streamvggt as adapter
    from fvkv.view.cli import StreamView

    export = StreamView.from_args(args)  # --export glb for each input (checked now); no live view with lanes
    groups: dict = {}
    for i in mine:
        groups.setdefault(_frame_size(args.input[i], args), []).append(i)
    wall, done = 0.0, {}
    for group in groups.values():
        images = [[] for _ in group]
        writers = [SourceWriter(args.out / names[i], str(args.input[i]), args, view=export) for i in group]
        sources = [_frames(args.input[i], args, images[k]) for k, i in enumerate(group)]
        start = last = time.perf_counter()
        seen = {}  # source -> when its previous frame was yielded (its lane's frame latency)
        results = adapter.stream_many(
            model, sources, lanes=lanes, outputs=_OUTPUTS, cuda_graph=args.cuda_graph, progress=not args.no_progress
        )
        for k, _, r in results:
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            now = time.perf_counter()
            writers[k].add(r, images[k].pop(0), (now - seen.get(k, last)) * 1e3, _gpu_bytes(device))
            seen[k] = last = time.perf_counter()
        wall += time.perf_counter() - start
        for k, writer in enumerate(writers):
            done[names[group[k]]] = writer.finish(_run_info(retention, handle, device, lanes=lanes, rank=rank))
    return sum(done.values()), wall, {names[i]: done[names[i]] for i in mine}
