"""Array arguments checked at the boundary: converted to numpy, with a shape check that names the argument."""

from __future__ import annotations

import numpy as np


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
