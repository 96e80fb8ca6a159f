"""Video-depth metrics of the protocol: Abs Rel and delta < 1.25 with one alignment per sequence.

The alignment is fitted once over all frames' valid pixels of a sequence (:data:`ALIGN_MODES`):

- ``scale`` (default): one scale, L1 fit by iteratively reweighted least squares, exactly the protocol's
  10 iterations (StreamVGGT / CUT3R's ``align_with_scale``);
- ``scale&shift``: scale and shift by ordinary least squares (CUT3R's ``align_with_lstsq``);
- ``scale&shift-l1``: scale and shift minimising the L1 error ``sum |s p + t - g|`` (exactly: golden-section
  search over ``s`` with ``t = median(g - s p)``);
- ``scale&shift-adam``: StreamVGGT's own ``scale&shift`` (``align_with_lad2``): Adam on that L1 error from
  ``s = median(g) / median(p)``, ``t = 0``, learning rate 1e-4, at most 1000 steps, stopping when the summed
  loss changes by < 1e-6. At that learning rate each parameter moves at most ~0.1 in total, so the result
  is close to the median-ratio start rather than the L1 minimum; it is offered to match published numbers.
  It costs 1000 passes over the pixels (float32, torch, on the CPU: minutes for a 500-frame sequence).

The dataset score averages sequences weighted by their valid pixel counts.
"""

from __future__ import annotations

import numpy as np

from fvkv.eval._util import array, choice, require_cv2

ALIGN_MODES = ("scale", "scale&shift", "scale&shift-l1", "scale&shift-adam")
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


def fit_scale_shift_l1(pred, gt, *, tol: float = 1e-9, max_iters: int = 200) -> tuple[float, float]:
    """``(s, t) = argmin sum |s p + t - g|``, the exact L1 fit of scale and shift.

    For a fixed ``s`` the best shift is ``t(s) = median(g - s p)``, and ``F(s) = sum |g - s p - t(s)|`` is
    convex in ``s`` (a partial minimum of a convex function). ``s`` is found by bracketing ``F`` from the
    least-squares scale and golden-section search until the bracket is below ``tol`` (relative): each step
    is one pass over the pixels, so it scales to a whole sequence. (Reweighted least squares, the usual
    shortcut, stalls short of this minimum on data with exact fits.)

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

    def cost(s: float) -> float:
        r = g - s * p
        return float(np.abs(r - np.median(r)).sum())

    s0 = fit_scale_shift(p, g)[0]
    step = max(abs(s0), 1e-6) * 0.1
    lo, mid, hi = s0 - step, s0, s0 + step
    f_lo, f_mid, f_hi = cost(lo), cost(mid), cost(hi)
    for _ in range(max_iters):  # widen until F(mid) is below both ends (F is convex)
        if f_mid <= f_lo and f_mid <= f_hi:
            break
        if f_lo < f_hi:
            hi, f_hi, mid, f_mid = mid, f_mid, lo, f_lo
            lo = mid - 2.0 * (hi - mid)
            f_lo = cost(lo)
        else:
            lo, f_lo, mid, f_mid = mid, f_mid, hi, f_hi
            hi = mid + 2.0 * (mid - lo)
            f_hi = cost(hi)
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    f_c, f_d = cost(c), cost(d)
    for _ in range(max_iters):
        if b - a <= tol * max(abs(a), abs(b), 1e-12):
            break
        if f_c <= f_d:
            b, d, f_d = d, c, f_c
            c = b - ratio * (b - a)
            f_c = cost(c)
        else:
            a, c, f_c = c, d, f_d
            d = a + ratio * (b - a)
            f_d = cost(d)
    scale = (a + b) / 2.0
    return float(scale), float(np.median(g - scale * p))


def fit_scale_shift_adam(
    pred, gt, *, lr: float = 1e-4, max_iters: int = 1000, tol: float = 1e-6, device=None
) -> tuple[float, float]:
    """StreamVGGT's ``scale&shift`` fit: Adam on ``sum |s p + t - g|`` (its ``absolute_value_scaling2``).

    ``s`` starts at ``median(g) / median(p)`` and ``t`` at 0, both float32; ``torch.optim.Adam(lr)`` with
    its defaults otherwise; the loop stops after ``max_iters`` steps or once the summed loss of a step
    differs from the previous step's by less than ``tol``. This is not the L1 minimum
    (:func:`fit_scale_shift_l1`): with ``lr = 1e-4`` the parameters move at most about ``lr * max_iters``.

    Parameters
    ----------
    pred, gt : array [N]
    device : torch device, optional
        Where to run (default CPU).

    Returns
    -------
    scale, shift : float
    """
    import torch

    p = torch.from_numpy(array("pred", pred, shape=(None,), finite=True, dtype=np.float32)).to(device)
    g = torch.from_numpy(array("gt", gt, shape=(p.shape[0],), finite=True, dtype=np.float32)).to(device)
    if p.numel() == 0:
        raise ValueError("pred must hold at least one value")
    with torch.enable_grad():
        s = torch.tensor(
            [(torch.median(g) / torch.median(p)).item()], dtype=p.dtype, device=p.device, requires_grad=True
        )
        t = torch.tensor([0.0], dtype=p.dtype, device=p.device, requires_grad=True)
        optimizer = torch.optim.Adam([s, t], lr=lr)
        prev = None
        for _ in range(max_iters):
            optimizer.zero_grad()
            loss = torch.sum(torch.abs(s * p + t - g))
            loss.backward()
            optimizer.step()
            if prev is not None and abs(prev - loss.item()) < tol:
                break
            prev = loss.item()
    return float(s.item()), float(t.item())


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
    align : one of :data:`ALIGN_MODES`
    max_depth : float
        Depth cap in metres (GT at or beyond it is ignored).

    Returns
    -------
    dict
        ``abs_rel, delta_1_25, scale`` (floats), ``valid_pixels`` (int); with a shift also ``shift``.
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
    elif align == "scale&shift":
        scale, shift = fit_scale_shift(pv, gv)
    elif align == "scale&shift-l1":
        scale, shift = fit_scale_shift_l1(pv, gv)
    else:
        scale, shift = fit_scale_shift_adam(pv, gv)
    aligned = scale * pv + shift
    abs_rel = float(np.mean(np.abs(aligned - gv) / gv))
    clamped = np.maximum(aligned, 1e-5)
    delta = float(np.mean(np.maximum(clamped / gv, gv / clamped) < 1.25))
    out = {"abs_rel": abs_rel, "delta_1_25": delta, "scale": float(scale), "valid_pixels": n_valid}
    if align != "scale":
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
