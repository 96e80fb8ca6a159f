"""``stream(model, frames)``: per-frame LingBot-Map predictions with fvkv's bounded memory.

The loop is LingBot-Map's own (``GCTStream.inference_streaming``): the first ``F`` frames run as one
bidirectional call (the scale phase), every later frame alone, every ``keyframe_interval``-th of them stored;
predictions are yielded frame by frame instead of being kept for the whole sequence.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

from fvkv import _validate as check
from fvkv._validate import device_for
from fvkv.config import FrameStats
from fvkv.integrations._outputs import check_outputs
from fvkv.integrations._precision import autocast_dtype, check_dtype
from fvkv.integrations.frames import count_frames, iter_frames
from fvkv.integrations.lingbot_map.compile import resolve_compile
from fvkv.integrations.lingbot_map.compile import start as start_compile
from fvkv.integrations.lingbot_map.graph import GraphedLingBotStep
from fvkv.integrations.lingbot_map.options import LINGBOT_FIELDS, split_options
from fvkv.integrations.lingbot_map.patch import apply_fvkv_to_lingbot_map, patched_handle, revert_fvkv
from fvkv.options import RetentionOptions

DEFAULT_OUTPUTS = ("depth", "depth_conf", "pose_enc")


def _patch_for_stream(model, retention, overrides: dict, frames, stride, max_frames):
    handle = patched_handle(model)
    patched_here = handle is None
    if handle is None or retention is not None or overrides:
        options, _ = split_options(model, retention, overrides)
        if options.is_unbounded:
            n = count_frames(frames, stride=stride, max_frames=max_frames)
            if n is None:
                raise ValueError(
                    "retention is unbounded but the length of frames is unknown (a video or an iterator): "
                    "pass max_frames, or retention.for_length(n)"
                )
            retention = options.for_length(max(n, 1))
            overrides = {k: v for k, v in overrides.items() if k in LINGBOT_FIELDS}
        handle = apply_fvkv_to_lingbot_map(model, retention, **overrides)
    return handle, patched_here


def _frame_outputs(pred: dict, j: int, outputs) -> dict:
    """Frame ``j`` of a LingBot-Map prediction dict, shaped as :func:`stream` yields it."""
    out = {}
    for name in outputs:
        if name not in pred:
            raise ValueError(
                f"outputs asks for {name!r}, which this model does not predict (built without its head: "
                f"enable_point=True gives world_points)"
            )
        value = pred[name][:, j]
        out[name] = value[..., 0] if name == "depth" else value
    return out


def stream(
    model,
    frames,
    *,
    outputs=DEFAULT_OUTPUTS,
    device=None,
    cuda_graph: bool = False,
    compile: bool | str = True,
    progress: bool = True,
    dtype: torch.dtype | None = None,
    stride: int = 1,
    max_frames: int | None = None,
    keyframe_interval: int = 1,
    retention: RetentionOptions | None = None,
    resume: dict | None = None,
    **overrides,
) -> Iterator[dict]:
    """Stream frames through LingBot-Map with fvkv's bounded memory; yield one result per frame.

    Parameters
    ----------
    model : GCTStream
        Patched here if it is not yet (``retention`` and ``overrides`` as in :func:`apply_fvkv_to_lingbot_map`),
        and then reverted when the generator finishes or is closed.
    frames : Tensor[T, 3, H, W] | iterable of Tensor[3, H, W] or image paths | folder | video path
        RGB in [0, 1], H and W multiples of 14 (files are resized to width 518).
    outputs : tuple of str
        ``depth`` [B, H, W], ``depth_conf`` [B, H, W], ``pose_enc`` [B, 9], and with the point head
        ``world_points`` [B, H, W, 3], ``world_points_conf`` [B, H, W].
    device : torch.device, optional
        Defaults to the model's device.
    cuda_graph : bool
        Replay the single-frame steps after the scale phase as CUDA graphs, one per program (pool filling,
        special ring filling, both full; keyframe or not), each captured the second time it comes up
        (:class:`fvkv.integrations.lingbot_map.graph.GraphedLingBotStep`). Needs a CUDA device and
        ``camera="bounded"``. With anchors the warm-up replays too, and learns that the pool filled from an
        asynchronous read-back up to two frames late.
    compile : bool or str
        ``torch.compile`` the per-frame blocks (frame blocks, patch-embedding blocks, the global blocks around
        fvkv's memory) for the stream, their ``nn.Linear`` weights cast to the autocast dtype once; the model is
        given back as it was (:mod:`fvkv.integrations.lingbot_map.compile`). ``True`` (default): on CUDA, with
        inductor's ``"default"`` mode (replays, if ``cuda_graph``, record its kernels); on the CPU accepted and
        nothing compiled. ``False``: eager. ``"always"``: inductor on any device; a backend name
        (``"aot_eager"``, ``"eager"``, ``"inductor"``): that backend on any device (the CPU tests). Without
        inductor's toolchain (Triton on CUDA, a C++ compiler on the CPU) one warning line, and eager. The scale
        phase runs eagerly; the first single-frame call compiles (tens of seconds at full size, less with
        inductor's cache warm).
    progress : bool
        Show a tqdm progress bar.
    dtype : torch.dtype, optional
        Autocast dtype: ``torch.bfloat16`` or ``torch.float16``; ``torch.float32`` for none (default: bf16 on
        CUDA, none on the CPU).
    stride, max_frames : int
        Frame sub-sampling (stride first, then the cap).
    keyframe_interval : int
        After the scale frames, every ``keyframe_interval``-th frame is stored; the others are attended and
        predicted but not stored (LingBot-Map's ``--keyframe_interval``).
    retention : RetentionOptions, optional
        ``RetentionOptions.unbounded()`` keeps every frame (resolved from the number of frames).
    resume : dict, optional
        A :meth:`LingBotMapHandle.state_dict` taken between two frames after the scale phase of an earlier run of
        this stream (same model, options, ``frames``, ``stride``, ``max_frames``, ``keyframe_interval``): the
        stream goes on from frame ``n = resume["frames"]``, skipping the first ``n`` of ``frames``; frame indices
        and the keyframe rhythm go on from ``n``, and the results equal the uninterrupted run's (fp32 on the CPU:
        bit for bit).
    **overrides
        RetentionOptions fields and the :class:`LingBotOptions` fields (``scale_frames``, ``special_tokens``,
        ``special_capacity``, ``camera``).

    Yields
    ------
    dict
        ``{"frame": i, "cache_bytes": bytes of fvkv's memory (int), <output>: tensor, ...}``.
    """
    check_outputs(outputs)
    check.positive_int("keyframe_interval", keyframe_interval)
    check_dtype(dtype)
    device = device_for(model, device)
    if cuda_graph and device.type != "cuda":
        raise ValueError("cuda_graph=True needs the model on a CUDA device")
    resolve_compile(compile, device)  # a bad value raises before anything is patched
    if resume is not None and not isinstance(resume, dict):
        raise TypeError(f"resume must be a handle.state_dict() (a dict), got {type(resume).__name__}")
    handle, patched_here = _patch_for_stream(model, retention, overrides, frames, stride, max_frames)
    compiled = None
    try:
        compiled = start_compile(handle, device, autocast_dtype(dtype, device), compile)
        yield from _run(
            model, handle, frames, outputs, device, cuda_graph, progress, dtype, stride, max_frames, keyframe_interval,
            compiled=compiled, resume=resume,
        )  # fmt: skip
    finally:
        if compiled is not None:
            compiled.close()  # the blocks' own forward and the user's weights back, before any revert
        if patched_here:
            revert_fvkv(model)


def _run(
    model,
    handle,
    frames,
    outputs,
    device,
    cuda_graph,
    progress,
    dtype,
    stride,
    max_frames,
    keyframe_interval,
    graphs=None,
    compiled=None,
    resume=None,
):
    from tqdm import tqdm

    amp_dtype = autocast_dtype(dtype, device)
    scale = max(handle.options.scale_frames, 1)
    model.clean_kv_cache()
    start = 0
    if resume is not None:
        start = resume.get("frames")
        if isinstance(start, int) and 0 < start < scale:
            raise ValueError(
                f"resume was taken after {start} frames, inside the scale phase of {scale}: take it after frame {scale}"
            )
        handle.load_state_dict(resume)  # checked whole first: a bad state raises before any frame runs
    bar = tqdm(disable=not progress, unit="frame", desc="fvkv lingbot-map", initial=start)

    def forward(images: torch.Tensor, n: int) -> dict:
        # No autocast cache: a captured program must not read weight casts that the context frees on exit.
        amp = (
            torch.autocast(device.type, dtype=amp_dtype, cache_enabled=False)
            if amp_dtype is not None
            else contextlib.nullcontext()
        )
        with amp:
            return model.forward(images, num_frame_for_scale=scale, num_frame_per_block=n, causal_inference=True)

    def stats(pred: dict, image: torch.Tensor) -> FrameStats | None:
        if not handle.retention.num_anchors:
            return None
        return FrameStats(confidence=pred["depth_conf"][:, -1].float(), image=image, pose_enc=pred["pose_enc"][:, -1])

    def run_frame(image: torch.Tensor, keyframe: bool) -> dict:
        if not keyframe:
            model._set_skip_append(True)
        try:
            pred = forward(image[:, None], 1)
        finally:
            if not keyframe:
                model._set_skip_append(False)
        handle.end_frame(stats(pred, image) if keyframe else None)
        return pred

    step = GraphedLingBotStep(model, handle, run_frame, keep=outputs, graphs=graphs) if cuda_graph else run_frame
    try:
        with torch.no_grad():
            first: list[torch.Tensor] = []
            index = start
            size = None
            for image in iter_frames(frames, stride=stride, max_frames=max_frames, start=start):
                image = image.to(device)[None]  # [1, 3, H, W]
                size = size or tuple(image.shape[1:])
                if tuple(image.shape[1:]) != size:  # the model would start a new memory for it, silently
                    raise ValueError(
                        f"frame {index} has shape {list(image.shape[1:])}, the stream started with {list(size)}: "
                        "every frame of a stream must have one size"
                    )
                if index < scale:
                    first.append(image)
                    index += 1
                    if len(first) == scale:
                        yield from _yield_block(forward, first, outputs, handle, bar)
                    continue
                if compiled is not None:
                    compiled.active = True  # single-frame calls only: the scale phase's shape is never compiled
                pred = step(image, (index - scale) % keyframe_interval == 0)
                bar.update(1)
                yield {"frame": index, "cache_bytes": handle.nbytes(), **_frame_outputs(pred, 0, outputs)}
                index += 1
            if 0 < len(first) < scale:  # a stream shorter than the scale phase
                yield from _yield_block(forward, first, outputs, handle, bar)
    finally:
        if compiled is not None:
            compiled.active = False
        if cuda_graph:
            step.close()  # the RoPE modules get their own forward back (a model patched by the caller stays so)
        bar.close()


def _yield_block(forward, images: list, outputs, handle, bar):
    pred = forward(torch.stack(images, dim=1), len(images))  # [1, S, 3, H, W]: the scale phase
    for j in range(len(images)):
        bar.update(1)
        yield {"frame": j, "cache_bytes": handle.nbytes(), **_frame_outputs(pred, j, outputs)}
