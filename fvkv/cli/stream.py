"""``fvkv stream INPUT --checkpoint PATH --out DIR``: run an installed StreamVGGT on a folder or a video.

Writes per-frame depth and confidence (``depth/NNNNNN.npy``, ``conf/NNNNNN.npy``, float32 [H, W]), the
camera trajectory in TUM format (``poses_tum.txt``: ``t tx ty tz qx qy qz qw``, camera-to-world), a fused
point cloud (``points.ply``, the most confident points of every ``--cloud-every``-th frame) and a JSON log
of per-frame latency and memory (``log.json``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fvkv.cli.options import add_device_argument, add_retention_arguments, resolve_device, retention_from_args


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fvkv stream``."""
    p = subparsers.add_parser(
        "stream",
        help="run StreamVGGT with fvkv's bounded cache on a folder or video",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("input", type=Path, help="folder of images, a video file, or one image")
    p.add_argument("--checkpoint", type=Path, required=True, help="StreamVGGT checkpoint (torch state dict)")
    p.add_argument("--out", type=Path, default=Path("fvkv-stream"), help="output folder")
    # The camera head's cache follows frame slots: token-level policies do not apply here.
    add_retention_arguments(p, frame_policies_only=True)
    p.add_argument("--stride", type=int, default=1, help="keep every n-th frame")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    add_device_argument(p)
    p.add_argument("--cuda-graph", action="store_true", help="replay the frame step as a CUDA graph once full")
    p.add_argument("--cloud-every", type=int, default=5, help="fuse the points of every n-th frame")
    p.add_argument(
        "--cloud-quantile",
        type=float,
        default=0.5,
        help="keep points whose confidence is above this quantile of their frame",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run ``fvkv stream`` for parsed arguments; returns the exit status."""
    import json
    import time

    import numpy as np
    import torch

    # The module, not the names, so a test can stand in a small model for load_streamvggt.
    import fvkv.integrations.streamvggt as adapter
    from fvkv.eval.pose import pose_enc_to_c2w
    from fvkv.eval.recon import write_ply
    from fvkv.eval.tum import write_tum
    from fvkv.integrations.frames import iter_frames

    retention = retention_from_args(args, command="stream")
    if not args.checkpoint.is_file():
        raise SystemExit(f"fvkv stream: checkpoint not found: {args.checkpoint}")
    device = resolve_device(args.device, command="stream")
    try:
        model = adapter.load_streamvggt(args.checkpoint, device=device)
    except ImportError as err:
        raise SystemExit(f"fvkv stream: {err}") from None
    handle = adapter.apply_fvkv_to_streamvggt(model, retention=retention)
    out = args.out
    (out / "depth").mkdir(parents=True, exist_ok=True)
    (out / "conf").mkdir(exist_ok=True)
    current: dict[str, torch.Tensor] = {}

    def frames():  # keeps only the frame in flight (for the point colours), not the whole stream
        for frame in iter_frames(args.input, stride=args.stride, max_frames=args.max_frames):
            current["image"] = frame
            yield frame

    poses, log, cloud_pts, cloud_rgb = [], [], [], []
    start = time.perf_counter()
    results = adapter.stream(
        model,
        frames(),
        outputs=("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc"),
        cuda_graph=args.cuda_graph,
        progress=not args.no_progress,
    )
    for r in results:
        i = r["frame"]
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        now = time.perf_counter()
        np.save(out / "depth" / f"{i:06d}.npy", r["depth"][0].float().cpu().numpy())
        np.save(out / "conf" / f"{i:06d}.npy", r["depth_conf"][0].float().cpu().numpy())
        poses.append(r["pose_enc"][0].float().cpu().numpy())
        if i % args.cloud_every == 0:
            conf = r["world_points_conf"][0].float().cpu().numpy()
            pts = r["world_points"][0].float().cpu().numpy()
            keep = (conf > np.quantile(conf, args.cloud_quantile)) & np.isfinite(pts).all(-1)
            cloud_pts.append(pts[keep])
            cloud_rgb.append((current["image"].permute(1, 2, 0).numpy()[keep] * 255).astype(np.uint8))
        log.append(
            {
                "frame": i,
                "ms": round((now - start) * 1e3, 3),
                "gpu_allocated_bytes": torch.cuda.memory_allocated(device) if device.type == "cuda" else None,
                "cache_bytes": handle.cache.nbytes(),
            }
        )
        start = time.perf_counter()
    if not poses:
        raise SystemExit(f"fvkv stream: no frames in {args.input}")
    c2w, _ = pose_enc_to_c2w(np.stack(poses), tuple(current["image"].shape[1:]))
    write_tum(out / "poses_tum.txt", [i * args.stride for i in range(len(poses))], c2w)
    write_ply(out / "points.ply", np.concatenate(cloud_pts), np.concatenate(cloud_rgb))
    summary = {
        "frames": len(poses),
        "retention": retention.to_dict(),
        "cache": handle.cache.cfg.to_dict(),
        "cache_bytes": handle.cache.nbytes(),
        "peak_gpu_bytes": torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None,
        "per_frame": log,
    }
    (out / "log.json").write_text(json.dumps(summary, indent=1, default=str))
    print(f"wrote {len(poses)} frames to {out} (depth/, conf/, poses_tum.txt, points.ply, log.json)")
    return 0
