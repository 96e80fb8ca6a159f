"""Shared helpers of the evaluation harness: lazy optional imports and array checks naming the argument."""

from __future__ import annotations

import numpy as np

_EXTRA_HINT = "it is part of the eval extra: pip install 'fvkv[eval]'"


def require_open3d():
    """Import and return ``open3d``, or raise an ImportError that names the ``fvkv[eval]`` extra."""
    try:
        import open3d
    except ImportError as err:
        raise ImportError(f"this evaluation step needs open3d; {_EXTRA_HINT}") from err
    return open3d


def require_cv2():
    """Import and return ``cv2`` (opencv), or raise an ImportError that names the ``fvkv[eval]`` extra."""
    try:
        import cv2
    except ImportError as err:
        raise ImportError(f"this evaluation step needs opencv (cv2); {_EXTRA_HINT}") from err
    return cv2


def to_numpy(name: str, value, dtype=np.float64) -> np.ndarray:
    """Return ``value`` (numpy array, torch tensor or nested sequence) as a numpy array of ``dtype``."""
    if hasattr(value, "detach") and hasattr(value, "cpu"):
        # torch tensor: bf16 has no numpy dtype, so widen on the torch side first.
        value = value.detach().cpu()
        if value.is_floating_point():
            value = value.double() if dtype == np.float64 else value.float()
        value = value.numpy()
    try:
        return np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be an array or tensor of numbers, got {type(value).__name__}") from err


def array(name: str, value, *, shape: tuple, dtype=np.float64, finite: bool = False) -> np.ndarray:
    """Convert and check the shape of ``value``; ``None`` in ``shape`` matches any size.

    ``finite=True`` also rejects nan/inf entries.
    """
    out = to_numpy(name, value, dtype)
    ok = out.ndim == len(shape) and all(e is None or s == e for s, e in zip(out.shape, shape))
    if not ok:
        want = "[" + ", ".join("*" if e is None else str(e) for e in shape) + "]"
        raise ValueError(f"{name} must have shape {want}, got {list(out.shape)}")
    if finite and not np.all(np.isfinite(out)):
        raise ValueError(f"{name} contains non-finite values")
    return out


def points(name: str, value, *, min_points: int = 1) -> np.ndarray:
    """A finite point cloud ``[N, 3]`` (float64) with at least ``min_points`` points."""
    out = array(name, value, shape=(None, 3), finite=True)
    if out.shape[0] < min_points:
        raise ValueError(f"{name} must hold at least {min_points} points, got {out.shape[0]}")
    return out


def choice(name: str, value, allowed) -> str:
    """Check that ``value`` is one of ``allowed``; return it."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}; got {value!r}")
    return value
