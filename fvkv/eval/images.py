"""Image and depth-map I/O and the protocol's two resizing conventions, with intrinsics updates.

Intrinsics use OpenCV's pixel convention: pixel ``(u, v)`` (column, row) has its centre at integer
coordinates. Resizing by factors ``(sx, sy)`` maps ``x -> (x + 0.5) sx - 0.5``, so ``fx *= sx`` and
``cx = (cx + 0.5) sx - 0.5``; cropping at ``(left, top)`` subtracts ``left`` from ``cx`` and ``top`` from
``cy``. The per-axis factors are the actual ``new_size / old_size`` of the resized pixel grid.

- Convention (a), reconstruction (:func:`crop_resize_recon`): centre-crop on the principal point, resize
  so that both sides cover the target (518x392; Lanczos for RGB, nearest for depth), centre-crop to it.
- Convention (b), video depth / pose (:func:`resize_video`): resize straight to width 518 and the height
  ``H * 518 / W`` rounded (``round``, the pose loader: 392 for 640x480) or floored (``floor``, the depth
  loader: 378) to a multiple of 14. The whole field of view is kept, which is what lets a predicted depth
  map be resized back onto the GT grid.

opencv is imported inside the functions (the ``fvkv[eval]`` extra).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fvkv.eval._util import choice, require_cv2

PATCH = 14
MODEL_WIDTH = 518
RECON_SIZE = (518, 392)  # (width, height)
HEIGHT_ROUNDING = ("round", "floor")


def read_rgb(path) -> np.ndarray:
    """Read an image file as ``uint8 [H, W, 3]`` RGB; FileNotFoundError names the path."""
    cv2 = require_cv2()
    return cv2.cvtColor(_imread(path, cv2.IMREAD_COLOR, "image"), cv2.COLOR_BGR2RGB)


def _imread(path, flags: int, kind: str) -> np.ndarray:
    """``cv2.imread`` that names the ``kind`` file it did not find (FileNotFoundError) or decode (ValueError)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"expected {kind} file {path}")
    data = require_cv2().imread(str(path), flags)
    if data is None:
        raise ValueError(f"could not decode {kind} file {path}")
    return data


def read_depth_png(
    path, scale: float, *, min_depth: float = 0.0, max_depth: float = float("inf"), invalid_raw: tuple[int, ...] = (0,)
) -> np.ndarray:
    """Read a 16-bit depth png as metres: ``raw / scale``; invalid pixels are 0.

    Parameters
    ----------
    path : path of the png
    scale : float
        Raw units per metre (1000 for 7-Scenes/NRGBD, 5000 for Bonn/TUM).
    min_depth, max_depth : float
        Depths below ``min_depth`` or above ``max_depth`` become invalid.
    invalid_raw : tuple of int
        Raw values that mean "no measurement" (0 and, for 7-Scenes, 65535).

    Returns
    -------
    np.ndarray [H, W] float32
    """
    raw = _imread(path, require_cv2().IMREAD_UNCHANGED, "depth")
    if raw.ndim != 2:
        raise ValueError(f"depth file {path} must be single-channel, got shape {list(raw.shape)}")
    depth = raw.astype(np.float32) / np.float32(scale)
    bad = np.isin(raw, invalid_raw) | ~np.isfinite(depth) | (depth < min_depth) | (depth > max_depth)
    depth[bad] = 0.0
    return depth


def register_depth(depth, K_depth, K_rgb, depth_to_rgb, hw: tuple[int, int] | None = None) -> np.ndarray:
    """Re-project a depth map from a depth camera into the RGB camera (the nearest point wins each pixel).

    Every valid pixel ``(u, v)`` (finite, > 0) of ``depth`` is back-projected with ``K_depth``, moved by the
    4x4 ``depth_to_rgb`` (depth-camera to RGB-camera coordinates), projected with ``K_rgb`` and written at the
    nearest RGB pixel (rounded half to even), keeping the smallest depth where several points land (a
    z-buffer). Pixels no point reaches are 0. This is how SimpleRecon's ``data_scripts/7scenes_preprocessing.py``
    makes 7-Scenes' ``depth.proj.png`` from the raw Kinect depth, without its millimetre truncation.

    Parameters
    ----------
    depth : array [h, w]
        Metric depth of the depth camera; 0 (or non-finite) where invalid.
    K_depth, K_rgb : array [3, 3]
        Intrinsics, pixel centres at integer coordinates (see the module docstring).
    depth_to_rgb : array [4, 4]
    hw : (height, width) of the RGB image, optional
        Default: the depth map's size.

    Returns
    -------
    np.ndarray [height, width] float32
        Depth along the RGB camera's axis.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"depth must have shape [h, w], got {list(d.shape)}")
    kd, kr, pose = (np.asarray(m, dtype=np.float64) for m in (K_depth, K_rgb, depth_to_rgb))
    if kd.shape != (3, 3) or kr.shape != (3, 3) or pose.shape != (4, 4):
        raise ValueError("K_depth and K_rgb must be [3, 3] and depth_to_rgb [4, 4]")
    height, width = d.shape if hw is None else hw
    v, u = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[v, u]
    cam = np.stack([(u - kd[0, 2]) * z / kd[0, 0], (v - kd[1, 2]) * z / kd[1, 1], z])
    cam = pose[:3, :3] @ cam + pose[:3, 3:4]
    front = cam[2] > 0
    cam = cam[:, front]
    col = np.rint(kr[0, 0] * cam[0] / cam[2] + kr[0, 2])
    row = np.rint(kr[1, 1] * cam[1] / cam[2] + kr[1, 2])
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    index = (row[inside] * width + col[inside]).astype(np.int64)
    zr = cam[2, inside]
    out = np.zeros(height * width, dtype=np.float64)
    if index.size:
        order = np.lexsort((zr, index))  # by pixel, nearest first
        index, zr = index[order], zr[order]
        first = np.r_[True, index[1:] != index[:-1]]
        out[index[first]] = zr[first]
    return out.reshape(height, width).astype(np.float32)


def to_tensor(rgb: np.ndarray):
    """``uint8 [H, W, 3]`` -> float32 torch tensor ``[3, H, W]`` in ``[0, 1]`` (what the model takes)."""
    import torch

    return torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float().div_(255.0)


def crop_intrinsics(K: np.ndarray, left: int, top: int) -> np.ndarray:
    """Intrinsics after cropping the image at ``(left, top)``."""
    out = np.array(K, dtype=np.float64)
    out[0, 2] -= left
    out[1, 2] -= top
    return out


def resize_intrinsics(K: np.ndarray, old_wh: tuple[int, int], new_wh: tuple[int, int]) -> np.ndarray:
    """Intrinsics after resizing the image from ``old_wh`` to ``new_wh`` (width, height)."""
    sx, sy = new_wh[0] / old_wh[0], new_wh[1] / old_wh[1]
    out = np.array(K, dtype=np.float64)
    out[0, 0] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


def crop_resize_recon(rgb: np.ndarray, depth: np.ndarray | None, K, size: tuple[int, int] = RECON_SIZE):
    """Convention (a): principal-point crop, cover-resize, centre crop to ``size`` (width, height).

    Parameters
    ----------
    rgb : uint8 [H, W, 3]
    depth : float [H, W] or None
    K : array [3, 3]
    size : (width, height)

    Returns
    -------
    rgb : uint8 [size[1], size[0], 3]
    depth : float32 [size[1], size[0]] or None
    K : np.ndarray [3, 3]
    """
    cv2 = require_cv2()
    height, width = rgb.shape[:2]
    if depth is not None and depth.shape != (height, width):
        raise ValueError(f"depth must have the image's size {height}x{width}, got {list(depth.shape)}")
    K = np.array(K, dtype=np.float64)
    # 1. Largest window centred on the (rounded) principal point.
    cx, cy = int(round(K[0, 2])), int(round(K[1, 2]))
    half_w, half_h = min(cx, width - cx), min(cy, height - cy)
    if half_w <= 0 or half_h <= 0:
        raise ValueError(f"K puts the principal point ({K[0, 2]}, {K[1, 2]}) outside the {width}x{height} image")
    left, top = cx - half_w, cy - half_h
    rgb = rgb[top : top + 2 * half_h, left : left + 2 * half_w]
    depth = None if depth is None else depth[top : top + 2 * half_h, left : left + 2 * half_w]
    K = crop_intrinsics(K, left, top)
    # 2. Resize so that both sides cover the target.
    height, width = rgb.shape[:2]
    factor = max(size[0] / width, size[1] / height)
    new_w = max(size[0], int(round(width * factor)))
    new_h = max(size[1], int(round(height * factor)))
    rgb = cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_LANCZOS4)
    if depth is not None:
        # NEAREST_EXACT samples pixel centres, consistent with the intrinsics update (plain NEAREST shifts).
        depth = cv2.resize(depth, (new_w, new_h), interpolation=cv2.INTER_NEAREST_EXACT)
    K = resize_intrinsics(K, (width, height), (new_w, new_h))
    # 3. Centre crop to the target.
    left, top = (new_w - size[0]) // 2, (new_h - size[1]) // 2
    rgb = rgb[top : top + size[1], left : left + size[0]]
    depth = None if depth is None else depth[top : top + size[1], left : left + size[0]]
    return np.ascontiguousarray(rgb), depth, crop_intrinsics(K, left, top)


def video_size(height: int, width: int, *, rounding: str = "round", target_width: int = MODEL_WIDTH):
    """Model input size ``(width, height)`` of convention (b) for an image of ``height x width``."""
    choice("rounding", rounding, HEIGHT_ROUNDING)
    exact = height * target_width / width / PATCH
    rows = int(np.floor(exact)) if rounding == "floor" else int(np.floor(exact + 0.5))
    return target_width, max(1, rows) * PATCH


def resize_video(rgb: np.ndarray, K=None, *, rounding: str = "round"):
    """Convention (b): resize to width 518 and a height that is a multiple of 14 (``rounding``).

    Parameters
    ----------
    rgb : uint8 [H, W, 3]
    K : array [3, 3], optional
    rounding : {"round", "floor"}

    Returns
    -------
    rgb : uint8 [h, 518, 3]
    K : np.ndarray [3, 3] or None
    """
    cv2 = require_cv2()
    height, width = rgb.shape[:2]
    new_w, new_h = video_size(height, width, rounding=rounding)
    out = cv2.resize(rgb, (new_w, new_h), interpolation=cv2.INTER_CUBIC)
    K = None if K is None else resize_intrinsics(np.asarray(K, dtype=np.float64), (width, height), (new_w, new_h))
    return out, K
