"""Drift of StreamVGGT from its unbounded self: :func:`drift_streamvggt` and the output measures it reports.

The attention errors (teacher-forced and free-running) come from :mod:`fvkv.diagnostics.drift`; the outputs of
each free run are compared with the unbounded run's: depth (:func:`depth_relative_error`), the point map
(:func:`point_relative_error`) and the camera trajectory (:func:`trajectory_errors`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from fvkv._validate import device_for
from fvkv.config import FrameStats
from fvkv.diagnostics.drift import (
    DRIFT_POLICIES,
    DriftResult,
    TeacherForcedDrift,
    attention,
    attention_row,
    budget_frames,
    check_queries,
    drift_variants,
    relative_error,
)
from fvkv.diagnostics.probe import query_index
from fvkv.options import RetentionOptions, resolve_retention
from fvkv.policies import FRAME, storage_kind


def depth_relative_error(pred: torch.Tensor, ref: torch.Tensor) -> float:
    """AbsRel of ``pred`` against ``ref`` after median scaling: ``mean |s pred - ref| / ref``.

    ``s = median(ref) / median(pred)`` (the protocol's per-frame median alignment).

    Pixels where either depth is not finite or not positive are left out; NaN when none is left.
    """
    pred, ref = pred.double().flatten(), ref.double().flatten()
    valid = torch.isfinite(pred) & torch.isfinite(ref) & (pred > 0) & (ref > 0)
    if not bool(valid.any()):
        return math.nan
    pred, ref = pred[valid], ref[valid]
    scale = ref.median() / pred.median()
    return float(((scale * pred - ref).abs() / ref).mean())


def point_relative_error(pred: torch.Tensor, ref: torch.Tensor) -> float:
    """``mean |p - p_ref| / mean |p_ref|`` over the pixels of a point map [..., 3] (finite pixels only)."""
    pred, ref = pred.double().reshape(-1, 3), ref.double().reshape(-1, 3)
    valid = torch.isfinite(pred).all(-1) & torch.isfinite(ref).all(-1)
    if not bool(valid.any()):
        return math.nan
    den = float(ref[valid].norm(dim=-1).mean())
    num = float((pred[valid] - ref[valid]).norm(dim=-1).mean())
    if den == 0.0:
        return 0.0 if num == 0.0 else math.inf
    return num / den


def trajectory_errors(pred_c2w, ref_c2w) -> dict[str, float]:
    """ATE and RPE (translation, rotation in degrees) of ``pred`` against ``ref`` after Sim(3) alignment.

    Parameters
    ----------
    pred_c2w, ref_c2w : array [T, 4, 4]
        Camera-to-world poses; T >= 2.

    Returns
    -------
    dict with ``ate``, ``rpe_trans``, ``rpe_rot``
        NaN for each when the alignment is undefined (e.g. every predicted position identical).
    """
    from fvkv.eval.pose import ate, rpe

    try:
        trans, rot = rpe(pred_c2w, ref_c2w)
        return {"ate": ate(pred_c2w, ref_c2w), "rpe_trans": trans, "rpe_rot": rot}
    except ValueError:
        return {"ate": math.nan, "rpe_trans": math.nan, "rpe_rot": math.nan}


def drift_streamvggt(
    model,
    frames,
    *,
    policies: Sequence[str] = DRIFT_POLICIES,
    retention: RetentionOptions | None = None,
    anchors_from_mid: int = 4,
    queries: int | None = 256,
    free_running: bool = True,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    stride: int = 1,
    max_frames: int | None = None,
    seed: int | None = None,
    progress: bool = False,
    **overrides,
) -> DriftResult:
    """Drift of every policy variant from the unbounded StreamVGGT on ``frames``: teacher-forced and free-running.

    First the unbounded model runs (``RetentionOptions.unbounded()`` through :func:`stream`: its pool holds
    every frame, and its outputs equal the unpatched model's); an attention hook feeds every variant's cache
    with its keys and values and measures the teacher-forced error. Then (``free_running``) each frame-level
    variant runs its own stream, and its attention outputs and predictions are compared with the unbounded
    run's.

    Parameters
    ----------
    model : StreamVGGT (unpatched)
        Patched per pass and reverted afterwards.
    frames : Tensor[T, 3, H, W] in [0, 1], or a folder, video or image paths (read once per pass)
        Its length must be known (a video needs ``max_frames``): the unbounded pool is allocated for it.
    policies, retention, anchors_from_mid, **overrides
        As for :func:`drift_variants` (``anchors_from_mid`` > 0: the ``+anchors`` variants, B anchors out of M;
        their tier is fed by each run's own depth confidence, image and pose, the reference's in the
        teacher-forced pass).
    queries : int or None
        Query tokens sampled per frame for the attention errors (None: all).
    free_running : bool
        Also run each frame-level variant's own stream (``token_diversity`` cannot: the adapter bounds only
        its aggregator, and :func:`stream` runs the camera head, whose cache follows frame slots).
    device : optional
        Defaults to the model's.
    dtype : torch.dtype, optional
        Autocast dtype (default bf16 on CUDA, none on the CPU).
    stride, max_frames : int
    seed : int, optional
        Seed of the query sample (default ``retention.seed``).
    progress : bool

    Returns
    -------
    DriftResult
    """
    from tqdm import tqdm

    from fvkv.integrations.frames import count_frames, iter_frames
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream

    if hasattr(frames, "__next__"):
        raise ValueError(
            "frames must be re-readable (a path, a list or a tensor), not an iterator: it is read once per pass"
        )
    check_queries(queries)
    retention = resolve_retention(retention, **overrides)
    variants = drift_variants(retention, policies, anchors_from_mid=anchors_from_mid)
    seed = retention.seed if seed is None else seed
    n = count_frames(frames, stride=stride, max_frames=max_frames)
    if n is None:
        raise ValueError(
            "the number of frames is unknown (a video or an iterator): pass max_frames, the unbounded "
            "reference allocates a pool for every frame"
        )
    if n < 1:
        raise ValueError(f"frames holds no frame: {frames}")
    device = device_for(model, device)
    num_layers = len(model.aggregator.global_blocks)
    outputs = ("depth", "depth_conf", "world_points", "pose_enc")
    run = dict(device=device, dtype=dtype, stride=stride, max_frames=max_frames, progress=False)

    # ---- pass 1: the unbounded reference, and every variant teacher-forced on its inputs
    teacher = TeacherForcedDrift(variants, num_layers, device)
    state = {"t": -1, "n": None}
    o_ref: list[list[torch.Tensor]] = []  # [frame][layer] -> [B, H, Q, D] fp32 on the CPU
    rows: dict[tuple[int, str, int], dict] = {}

    def reference_hook(layer, q, k_all, v_all, mask):
        if layer == 0:
            state["t"] += 1
            o_ref.append([])
        t = state["t"]
        cache = handle.cache
        B, H, N, D = q.shape
        slot = int(cache.write_slots(layer)[0])
        k_new = k_all.view(B, H, -1, N, D)[:, :, slot]
        v_new = v_all.view(B, H, -1, N, D)[:, :, slot]
        idx = query_index(t, N, queries if queries is not None else N, seed).to(q.device)
        qs = q[:, :, idx]
        o_full = attention(qs, k_all, v_all, mask)
        if free_running:
            o_ref[t].append(o_full.cpu())
        state["n"] = N
        for name, err in teacher.layer(layer, qs, k_new, v_new, o_full).items():
            rows[(t, name, layer)] = attention_row(t, name, variants[name], layer, err)

    reference = RetentionOptions.unbounded(backend=retention.backend, check_finite=retention.check_finite)
    handle = apply_fvkv_to_streamvggt(model, reference.for_length(n))
    hook = handle.register_attention_hook(reference_hook)
    ref_out: list[dict[str, torch.Tensor]] = []
    image_hw = None
    try:
        images = iter_frames(frames, stride=stride, max_frames=max_frames)
        bar = tqdm(total=n, desc="fvkv drift: unbounded + teacher-forced", unit="frame", disable=not progress)
        for out, image in zip(stream(model, frames, outputs=outputs, **run), images):
            image = image.to(device)[None]
            image_hw = tuple(image.shape[2:])
            teacher.end_frame(FrameStats(confidence=out["depth_conf"], image=image, pose_enc=out["pose_enc"]))
            ref_out.append({k: out[k][0].float().cpu() for k in ("depth", "world_points", "pose_enc")})
            bar.update(1)
        bar.close()
    finally:
        hook.remove()
        revert_fvkv(model)
    frames_run = len(ref_out)
    if frames_run == 0:
        raise ValueError(f"frames holds no frame: {frames}")
    ref_c2w = _c2w(torch.stack([o["pose_enc"] for o in ref_out]), image_hw)

    # ---- pass 2: every frame-level variant's own stream
    notes = []
    output_rows: list[dict] = []
    if free_running:
        for name, options in variants.items():
            if storage_kind(options.policy) != FRAME:
                notes.append(
                    f"{name}: teacher-forced only; no free run, since the StreamVGGT adapter bounds "
                    "only its aggregator and stream() runs the camera head, whose cache follows frame slots"
                )
                continue
            output_rows += _free_run(
                model,
                frames,
                name,
                options,
                o_ref,
                ref_out,
                ref_c2w,
                image_hw,
                rows,
                queries=queries,
                seed=seed,
                run=run,
                progress=progress,
                total=frames_run,
            )
    else:
        notes.append("free-running not run (free_running=False)")
    ordered = [rows[key] for key in sorted(rows, key=lambda k: (k[0], list(variants).index(k[1]), k[2]))]
    tokens = state["n"] or 0
    return DriftResult(
        source=f"StreamVGGT ({num_layers} global layers, {tokens} tokens per frame)",
        frames=frames_run,
        num_layers=num_layers,
        queries=min(queries or tokens, tokens),
        budget_frames=budget_frames(next(iter(variants.values()))),
        variants=variants,
        attention_rows=ordered,
        output_rows=output_rows,
        notes=notes,
        device=_device_name(device),
    )


def _free_run(
    model, frames, name, options, o_ref, ref_out, ref_c2w, image_hw, rows, *, queries, seed, run, progress, total
) -> list[dict]:
    """One variant's own stream: its attention errors (into ``rows``) and its output errors (returned)."""
    from tqdm import tqdm

    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream

    state = {"t": -1}

    def hook(layer, q, k_all, v_all, mask):
        if layer == 0:
            state["t"] += 1
        t = state["t"]
        N = q.shape[2]
        idx = query_index(t, N, queries if queries is not None else N, seed).to(q.device)
        err = relative_error(attention(q[:, :, idx], k_all, v_all, mask), o_ref[t][layer].to(q.device))
        rows[(t, name, layer)]["free_running"] = err

    handle = apply_fvkv_to_streamvggt(model, options)
    removable = handle.register_attention_hook(hook)
    out_rows, poses = [], []
    try:
        for t, out in enumerate(
            tqdm(
                stream(model, frames, outputs=("depth", "world_points", "pose_enc"), **run),
                total=total,
                desc=f"fvkv drift: {name}",
                unit="frame",
                disable=not progress,
            )
        ):
            ref = ref_out[t]
            poses.append(out["pose_enc"][0].float().cpu())
            row = {
                "frame": t,
                "variant": name,
                "depth_rel": depth_relative_error(out["depth"][0], ref["depth"].to(out["depth"].device)),
                "points_rel": point_relative_error(
                    out["world_points"][0], ref["world_points"].to(out["world_points"].device)
                ),
            }
            if t >= 1:
                c2w = _c2w(torch.stack(poses), image_hw)
                row |= trajectory_errors(c2w, ref_c2w[: t + 1])
            else:
                row |= {"ate": math.nan, "rpe_trans": math.nan, "rpe_rot": math.nan}
            out_rows.append(row)
    finally:
        removable.remove()
        revert_fvkv(model)
    return out_rows


def _c2w(pose_enc: torch.Tensor, image_hw):
    """Camera-to-world poses [T, 4, 4] of pose encodings [T, 9] (the intrinsics, unused here, may divide by 0)."""
    import numpy as np

    from fvkv.eval.pose import pose_enc_to_c2w

    with np.errstate(divide="ignore", invalid="ignore"):
        return pose_enc_to_c2w(pose_enc.double().numpy(), image_hw)[0]


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return str(device)
