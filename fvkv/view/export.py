"""A stream's result as one GLB file: the fused point cloud and a wireframe frustum per camera (trimesh).

Nodes are named so that a 3D tool lists them usefully: ``points`` and ``camera_NNNNNN`` (with ``_first``,
``_anchor`` or ``_mid`` appended for frames the bounded memory held at the end, when given).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fvkv._arrays import array
from fvkv._arrays import points as checked_points
from fvkv._files import write_bytes
from fvkv._optional import optional_import


def frustum_segments(c2w, K, image_hw, scale: float) -> np.ndarray:
    """Wireframe frustums: apex to the four image corners at depth ``scale``, and the image rectangle.

    Parameters
    ----------
    c2w : array [T, 4, 4]
        Camera-to-world (OpenCV axes).
    K : array [T, 3, 3] or [3, 3]
    image_hw : (int, int)
    scale : float
        Depth of the image plane, in world units.

    Returns
    -------
    float64 [T, 8, 2, 3]
        Eight segments (start, end) per camera, in world coordinates.
    """
    c2w = array("c2w", c2w, shape=(None, 4, 4), finite=True)
    K = array("K", K, shape=(3, 3) if np.ndim(K) == 2 else (c2w.shape[0], 3, 3), finite=True)
    K = np.broadcast_to(K, (c2w.shape[0], 3, 3))
    if not scale > 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    h, w = image_hw
    pix = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], dtype=np.float64)
    rays = np.einsum("tij,cj->tci", np.linalg.inv(K), pix)  # [T, 4, 3] with z = 1
    corners_cam = rays * scale
    corners = np.einsum("tij,tcj->tci", c2w[:, :3, :3], corners_cam) + c2w[:, None, :3, 3]
    apex = np.broadcast_to(c2w[:, None, :3, 3], corners.shape)
    sides = np.stack([apex, corners], axis=2)  # [T, 4, 2, 3]
    rim = np.stack([corners, np.roll(corners, -1, axis=1)], axis=2)
    return np.concatenate([sides, rim], axis=1)


def export_glb(
    path,
    points,
    colors,
    c2w,
    K,
    image_hw,
    *,
    frames=None,
    roles: dict[int, str] | None = None,
    scale: float | None = None,
) -> Path:
    """Write the fused cloud and the camera frustums as a binary glTF (``.glb``).

    Parameters
    ----------
    path : str or Path
    points : array [N, 3]
    colors : array [N, 3] uint8
    c2w : array [T, 4, 4]
        Camera-to-world of every frame.
    K : array [T, 3, 3] or [3, 3]
    image_hw : (int, int)
        The model's image size (for the frustums' shape).
    frames : sequence of int, optional
        Frame index of each camera (default ``0..T-1``); names the nodes.
    roles : dict[int, str], optional
        Frame -> ``"first"``/``"anchor"``/``"mid"`` for frames the memory held: appended to their node names.
    scale : float, optional
        Frustum depth in world units (default: a twentieth of the cloud's 5-95 percentile extent).

    Returns
    -------
    Path
    """
    trimesh = optional_import("trimesh", "view")
    pts = checked_points("points", points, min_points=0)
    rgb = array("colors", colors, shape=(pts.shape[0], 3), dtype=np.uint8)
    c2w = array("c2w", c2w, shape=(None, 4, 4), finite=True)
    frames = list(range(c2w.shape[0])) if frames is None else [int(f) for f in frames]
    if len(frames) != c2w.shape[0]:
        raise ValueError(f"frames must name each of the {c2w.shape[0]} cameras, got {len(frames)}")
    if scale is None:
        ref = pts if len(pts) else c2w[:, :3, 3]
        lo, hi = np.percentile(ref, [5, 95], axis=0) if len(ref) else (np.zeros(3), np.ones(3))
        scale = float(max(np.linalg.norm(hi - lo) / 20, 1e-3))
    segments = frustum_segments(c2w, K, image_hw, scale)
    scene = trimesh.Scene()
    if len(pts):
        alpha = np.full((len(pts), 1), 255, np.uint8)
        scene.add_geometry(trimesh.PointCloud(pts, colors=np.hstack([rgb, alpha])), geom_name="points")
    for frame, segs in zip(frames, segments):
        role = (roles or {}).get(frame)
        name = f"camera_{frame:06d}" + (f"_{role}" if role else "")
        scene.add_geometry(trimesh.load_path(segs), geom_name=name)
    return write_bytes(path, scene.export(file_type="glb"))
