"""``fvkv stream INPUT --checkpoint PATH --out DIR``: run an installed StreamVGGT on a folder or a video.

Writes per-frame depth and confidence (``depth/NNNNNN.npy``, ``conf/NNNNNN.npy``, float32 [H, W]), the
camera trajectory in TUM format (``poses_tum.txt``: ``t tx ty tz qx qy qz qw``, camera-to-world), a fused
point cloud (``points.ply``, the most confident points of every ``--cloud-every``-th frame) and a JSON log
of per-frame latency and memory (``log.json``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from fvkv.config import FRAME_POLICIES


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("stream", help="run StreamVGGT with fvkv's bounded cache on a folder or video",
                              description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("input", type=Path, help="folder of images, a video file, or one image")
    p.add_argument("--checkpoint", type=Path, required=True, help="StreamVGGT checkpoint (torch state dict)")
    p.add_argument("--out", type=Path, default=Path("fvkv-stream"), help="output folder")
    p.add_argument("--mid-capacity", type=int, default=16, help="M, frames in each layer's mid-term bank")
    p.add_argument("--anchors", type=int, default=0, help="B_A, historical anchors per stream")
    p.add_argument("--recent", type=int, default=0, help="K newest frames always kept")
    p.add_argument("--policy", default="kcenter", choices=FRAME_POLICIES,
                   help="mid-term policy")
    p.add_argument("--anchor-gap", type=int, default=20, help="G, minimum frames between anchors")
    p.add_argument("--tau-conf", type=float, default=0.25, help="anchor reliability threshold")
    p.add_argument("--tau-novel", type=float, default=0.05, help="anchor novelty threshold")
    p.add_argument("--stride", type=int, default=1, help="keep every n-th frame")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="torch device")
    p.add_argument("--cuda-graph", action="store_true", help="replay the frame step as a CUDA graph once full")
    p.add_argument("--cloud-every", type=int, default=5, help="fuse the points of every n-th frame")
    p.add_argument("--cloud-quantile", type=float, default=0.5,
                   help="keep points whose confidence is above this quantile of their frame")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def rotmat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices [T, 3, 3] -> unit quaternions [T, 4] (x, y, z, w), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    q = np.empty((R.shape[0], 4))
    for i, m in enumerate(R):
        trace = np.trace(m)
        if trace > 0:
            s = 2.0 * np.sqrt(trace + 1.0)
            q[i] = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
        else:
            k = int(np.argmax(np.diag(m)))
            a, b = (k + 1) % 3, (k + 2) % 3
            s = 2.0 * np.sqrt(1.0 + m[k, k] - m[a, a] - m[b, b])
            v = np.empty(3)
            v[k] = 0.25 * s
            v[a] = (m[a, k] + m[k, a]) / s
            v[b] = (m[b, k] + m[k, b]) / s
            q[i] = [*v, (m[b, a] - m[a, b]) / s]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.where(q[:, 3:4] < 0, -q, q)


def write_tum(path: Path, timestamps, c2w: np.ndarray) -> None:
    """TUM trajectory lines ``t tx ty tz qx qy qz qw`` from camera-to-world matrices [T, 4, 4]."""
    quats = rotmat_to_quat_xyzw(c2w[:, :3, :3])
    with path.open("w") as f:
        for t, m, q in zip(timestamps, c2w, quats):
            f.write(f"{t} {m[0, 3]:.6f} {m[1, 3]:.6f} {m[2, 3]:.6f} {q[0]:.6f} {q[1]:.6f} {q[2]:.6f} {q[3]:.6f}\n")


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """A point cloud (float xyz, uint8 rgb) as PLY: through open3d when installed, else a binary PLY."""
    try:
        import open3d as o3d
    except ImportError:
        o3d = None
    if o3d is not None:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
        cloud.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
        o3d.io.write_point_cloud(str(path), cloud)
        return
    vertex = np.empty(len(points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"),
                                          ("green", "u1"), ("blue", "u1")])
    for i, name in enumerate("xyz"):
        vertex[name] = points[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        vertex[name] = colors[:, i]
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with path.open("wb") as f:
        f.write(header.encode())
        f.write(vertex.tobytes())


def run(args: argparse.Namespace) -> int:
    from fvkv.eval.pose import pose_enc_to_c2w
    from fvkv.integrations.frames import iter_frames
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, load_streamvggt, stream

    if not args.checkpoint.is_file():
        raise SystemExit(f"fvkv stream: checkpoint not found: {args.checkpoint}")
    try:
        model = load_streamvggt(args.checkpoint, device=args.device)
    except ImportError as err:
        raise SystemExit(f"fvkv stream: {err}") from None
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=args.mid_capacity, num_anchors=args.anchors,
                                      recent=args.recent, policy=args.policy, anchor_gap=args.anchor_gap,
                                      tau_conf=args.tau_conf, tau_novel=args.tau_novel)
    out = args.out
    (out / "depth").mkdir(parents=True, exist_ok=True)
    (out / "conf").mkdir(exist_ok=True)
    device = torch.device(args.device)
    current: dict[str, torch.Tensor] = {}

    def frames():  # keeps only the frame in flight (for the point colours), not the whole stream
        for frame in iter_frames(args.input, stride=args.stride, max_frames=args.max_frames):
            current["image"] = frame
            yield frame

    poses, log, cloud_pts, cloud_rgb = [], [], [], []
    start = time.perf_counter()
    results = stream(model, frames(), outputs=("depth", "depth_conf", "world_points", "world_points_conf",
                                                "pose_enc"), cuda_graph=args.cuda_graph, progress=not args.no_progress)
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
            keep = conf > np.quantile(conf, args.cloud_quantile)
            cloud_pts.append(r["world_points"][0].float().cpu().numpy()[keep])
            cloud_rgb.append((current["image"].permute(1, 2, 0).numpy()[keep] * 255).astype(np.uint8))
        log.append({"frame": i, "ms": round((now - start) * 1e3, 3),
                    "gpu_allocated_bytes": torch.cuda.memory_allocated(device) if device.type == "cuda" else None,
                    "cache_bytes": handle.cache.nbytes()})
        start = time.perf_counter()
    if not poses:
        raise SystemExit(f"fvkv stream: no frames in {args.input}")
    c2w, _ = pose_enc_to_c2w(np.stack(poses), tuple(current["image"].shape[1:]))
    write_tum(out / "poses_tum.txt", [i * args.stride for i in range(len(poses))], c2w)
    write_ply(out / "points.ply", np.concatenate(cloud_pts), np.concatenate(cloud_rgb))
    summary = {"frames": len(poses), "cache": handle.cache.cfg.to_dict(), "cache_bytes": handle.cache.nbytes(),
               "peak_gpu_bytes": torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None,
               "per_frame": log}
    (out / "log.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {len(poses)} frames to {out} (depth/, conf/, poses_tum.txt, points.ply, log.json)")
    return 0
