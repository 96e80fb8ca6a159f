"""Video-depth metrics of the protocol: Abs Rel and delta < 1.25 with one alignment per sequence.

``scale`` (default) fits a single scale over all frames' valid pixels by an L1 fit (iteratively
reweighted least squares, exactly the protocol's 10 iterations); ``scale&shift`` fits scale and shift
by ordinary least squares. The dataset score averages sequences weighted by their valid pixel counts.
"""

from __future__ import annotations

import numpy as np

from fvkv.eval._util import array, choice, require_cv2

ALIGN_MODES = ("scale", "scale&shift")
METRIC_KEYS = ("abs_rel", "delta_1_25")


def fit_scale(pred, gt, *, iters: int = 10) -> float:
    """L1 scale fit ``argmin_s sum |s p - g|`` by iteratively reweighted least squares.

    ``s0 = mean(g) / mean(p)``; then ``iters`` times ``w = 1 / (|s p - g| + 1e-8)``,
    ``s = sum(w p g) / sum(w p^2)``; ``s`` is kept ``>= 1e-3`` after every step.

    Parameters
    ----------
    pred, gt : array [N]
        Valid predicted and GT depths of all frames, pooled.

    Returns
    -------
    float
    """
    p = array("pred", pred, shape=(None,), finite=True)
    g = array("gt", gt, shape=(p.shape[0],), finite=True)
    if p.size == 0:
        raise ValueError("pred must hold at least one value")
    mean_p = p.mean()
    if mean_p == 0:
        raise ValueError("pred has zero mean: the initial scale mean(gt)/mean(pred) is undefined")
    scale = max(float(g.mean() / mean_p), 1e-3)
    for _ in range(iters):
        w = 1.0 / (np.abs(scale * p - g) + 1e-8)
        denom = float(np.sum(w * p * p))
        if denom == 0:
            break
        scale = max(float(np.sum(w * p * g) / denom), 1e-3)
    return scale


def fit_scale_shift(pred, gt) -> tuple[float, float]:
    """Least-squares ``(s, t) = argmin sum (s p + t - g)^2``.

    Parameters
    ----------
    pred, gt : array [N]

    Returns
    -------
    scale, shift : float
    """
    p = array("pred", pred, shape=(None,), finite=True)
    g = array("gt", gt, shape=(p.shape[0],), finite=True)
    if p.size < 2:
        raise ValueError(f"pred must hold at least 2 values for a scale and shift, got {p.size}")
    design = np.stack([p, np.ones_like(p)], axis=1)
    (scale, shift), *_ = np.linalg.lstsq(design, g, rcond=None)
    return float(scale), float(shift)


def resize_depth(depth, height: int, width: int) -> np.ndarray:
    """Resize every frame of ``depth [T, h, w]`` to ``[T, height, width]`` with bicubic interpolation."""
    cv2 = require_cv2()
    d = array("depth", depth, shape=(None, None, None), dtype=np.float32)
    if d.shape[1:] == (height, width):
        return d
    return np.stack([cv2.resize(frame, (int(width), int(height)), interpolation=cv2.INTER_CUBIC) for frame in d])


def depth_metrics(pred, gt, *, align: str = "scale", max_depth: float = 70.0) -> dict:
    """Abs Rel and delta < 1.25 of one sequence after one alignment for all its frames.

    Valid pixels: ``0 < gt < max_depth``, GT and prediction finite. A prediction of another size is
    first resized to the GT size (bicubic). ``delta`` clamps the aligned prediction to ``>= 1e-5``.

    Parameters
    ----------
    pred : array [T, h, w]
        Predicted depth (any positive scale).
    gt : array [T, H, W]
        Metric GT depth, 0 where invalid.
    align : {"scale", "scale&shift"}
    max_depth : float
        Depth cap in metres (GT at or beyond it is ignored).

    Returns
    -------
    dict
        ``abs_rel, delta_1_25, scale`` (floats), ``valid_pixels`` (int); with ``scale&shift`` also
        ``shift``.
    """
    choice("align", align, ALIGN_MODES)
    g = array("gt", gt, shape=(None, None, None))
    p = array("pred", pred, shape=(g.shape[0], None, None))
    if not max_depth > 0:
        raise ValueError(f"max_depth must be > 0, got {max_depth}")
    if p.shape != g.shape:
        p = resize_depth(p, g.shape[1], g.shape[2]).astype(np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(g) & (g > 0) & (g < max_depth) & np.isfinite(p)
    n_valid = int(valid.sum())
    if n_valid == 0:
        raise ValueError("gt has no valid pixel (0 < gt < max_depth) where pred is finite")
    pv, gv = p[valid], g[valid]
    if align == "scale":
        scale, shift = fit_scale(pv, gv), 0.0
    else:
        scale, shift = fit_scale_shift(pv, gv)
    aligned = scale * pv + shift
    abs_rel = float(np.mean(np.abs(aligned - gv) / gv))
    clamped = np.maximum(aligned, 1e-5)
    delta = float(np.mean(np.maximum(clamped / gv, gv / clamped) < 1.25))
    out = {"abs_rel": abs_rel, "delta_1_25": delta, "scale": float(scale), "valid_pixels": n_valid}
    if align == "scale&shift":
        out["shift"] = float(shift)
    return out


def average_depth_metrics(rows: list[dict]) -> dict:
    """Dataset score: ``abs_rel`` and ``delta_1_25`` averaged over sequences weighted by ``valid_pixels``.

    Returns
    -------
    dict
        ``abs_rel, delta_1_25`` (floats) and ``valid_pixels`` (their sum).
    """
    if not rows:
        raise ValueError("rows must hold at least one sequence's metrics")
    weights = np.array([row["valid_pixels"] for row in rows], dtype=np.float64)
    if weights.sum() <= 0:
        raise ValueError("rows hold no valid pixel")
    out = {key: float(np.sum(weights * [row[key] for row in rows]) / weights.sum()) for key in METRIC_KEYS}
    out["valid_pixels"] = int(weights.sum())
    return out
