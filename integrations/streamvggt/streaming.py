"""``stream(model, frames)``: per-frame StreamVGGT predictions with bounded memory, optionally as CUDA graphs."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import torch

from fvkv._validate import integer
from fvkv.integrations._checkpoint import load_weights, read_state_dict
from fvkv.integrations._compile import compile_enabled
from fvkv.integrations._outputs import check_outputs
from fvkv.integrations._precision import check_dtype, check_heads_dtype
from fvkv.integrations.frames import count_frames, iter_frames
from fvkv.integrations.read_ahead import OneAhead, PinnedUpload, stored_source
from fvkv.integrations.streamvggt.graph import GraphedFrameStep
from fvkv.integrations.streamvggt.step import FrameStep
from fvkv.integrations.streamvggt.stream_setup import DEFAULT_OUTPUTS, frame_setup, patched_for_run, run_options
from fvkv.options import RetentionOptions

#: Why StreamVGGT's classes do not import, and what to do.
STREAMVGGT_MISSING = (
    "StreamVGGT is not installed: put its public source (github.com/wzzheng/StreamVGGT, src/) on PYTHONPATH or "
    "pip-install it; fvkv does not ship it"
)


def load_streamvggt(checkpoint: str | Path | None, device: str | torch.device = "cuda"):
    """Build StreamVGGT from the installed ``streamvggt`` package and load a checkpoint (strict).

    Parameters
    ----------
    checkpoint : path or None
        A ``torch.save``'d state dict (optionally under ``"model"``); None keeps random weights.
    device : str or torch.device
        ``"meta"`` builds the architecture only (names and shapes, no memory, no initialisation: seconds
        instead of a minute on a CPU), to check a checkpoint against it before the real build; ``checkpoint``
        must then be None.

    Returns
    -------
    StreamVGGT, in eval mode on ``device``.
    """
    try:
        from streamvggt.models.streamvggt import StreamVGGT
    except ImportError as err:
        raise ImportError(STREAMVGGT_MISSING) from err
    if torch.device(device).type == "meta":
        if checkpoint is not None:
            raise ValueError("load_streamvggt(device='meta') builds no weights to load a checkpoint into: pass None")
        from fvkv.integrations._checkpoint import meta_weights

        with meta_weights():
            return StreamVGGT().eval()
    model = StreamVGGT()
    if checkpoint is not None:
        load_weights(model, read_state_dict(checkpoint, weights_only=True), checkpoint, strict=True)
    return model.to(device).eval()


def stream(
    model,
    frames,
    *,
    outputs=DEFAULT_OUTPUTS,
    device=None,
    cuda_graph: bool = False,
    progress: bool = True,
    dtype: torch.dtype | None = None,
    stride: int = 1,
    max_frames: int | None = None,
    retention: RetentionOptions | None = None,
    compile: bool | str = True,
    heads_dtype: torch.dtype | None = None,
    resume: dict | None = None,
    skip_resumed: bool = True,
    **overrides,
) -> Iterator[dict]:
    """Stream frames through StreamVGGT with fvkv's bounded cache; yield one result per frame.

    Parameters
    ----------
    model : StreamVGGT
        Patched here if it is not yet (with ``retention`` and ``overrides``, see
        :func:`apply_fvkv_to_streamvggt`); if it is, the options given must equal the patch's (or be absent).
    frames : Tensor[T, 3, H, W] | iterable of Tensor[3, H, W] or image paths | folder | video path
        RGB in [0, 1]; files are resized as StreamVGGT expects (width 518, height a multiple of 14).
    outputs : tuple of str
        Which predictions to yield: ``depth`` [B, H, W], ``depth_conf`` [B, H, W], ``world_points``
        [B, H, W, 3], ``world_points_conf`` [B, H, W], ``pose_enc`` [B, 9]. Nothing else is kept.
    device : torch.device, optional
        Defaults to the model's device.
    cuda_graph : bool
        Capture the frame step as CUDA graphs (one for the warm-up, one once the pool is full) and replay
        them; both are captured during the first frame, which runs eagerly, so every later frame is a
        replay, with or without anchors, and none waits on the device (see :class:`GraphedFrameStep`). Replayed
        frames are not checked for NaN or inf (a check reads a value back); the first frame is.
    progress : bool
        Show a tqdm progress bar.
    dtype : torch.dtype, optional
        Autocast dtype of the aggregator: ``torch.bfloat16`` or ``torch.float16``; ``torch.float32`` for none
        (default: bf16 on CUDA, none on the CPU).
    stride, max_frames : int
        Frame sub-sampling (stride first, then the cap).
    retention : RetentionOptions, optional
        Budget and policy (default ``RetentionOptions()``). ``RetentionOptions.unbounded()`` keeps every
        frame: it is resolved here with :meth:`RetentionOptions.for_length` to the number of frames the
        stream yields (:func:`fvkv.integrations.frames.count_frames`: known for tensors, lists, folders
        and images; for a video or an unsized iterable ``max_frames`` is used as the bound) and raises
        ``ValueError`` when that number is unknown.
    compile : bool or "always"
        Run the aggregator's blocks ``torch.compile``'d (:mod:`fvkv.integrations.streamvggt.blocks`): True
        (default) on CUDA, where the first frame compiles them (inductor's cache makes a later stream's first
        frame shorter) and every replay runs inductor's fused kernels; on the CPU True compiles nothing, and
        ``"always"`` compiles there too. A compiler that fails says so in one warning and the blocks run
        uncompiled. Either way the aggregator's linear and convolution weights are cast to the autocast dtype
        once per stream, not at every call (a copy, freed when the stream ends).
    heads_dtype : torch.dtype, optional
        Autocast dtype of the depth and point heads: None (default) runs them in fp32 as StreamVGGT does;
        ``torch.bfloat16`` is faster, with the error against fp32 that docs/benchmarks.md gives.
    resume : dict, optional
        A :meth:`StreamVGGTHandle.state_dict` taken between two frames of an earlier run of this stream (same model,
        options and ``frames``, ``stride``, ``max_frames``): the stream goes on from frame ``n = resume["frames"]``.
        ``frames`` is the whole input, as for the earlier run: its first ``n`` frames are skipped unread where the
        source allows (:func:`fvkv.integrations.frames.iter_frames`' ``start``); frame indices, the anchor tier and
        the selection go on from ``n``, and the results equal the uninterrupted run's (fp32 on the CPU: bit for
        bit). A state of another model, other options or frames of another size raises ``ValueError`` before the
        first frame runs.
    skip_resumed : bool
        With ``resume``: ``frames`` is the whole input and its first ``n`` frames are skipped (True, default), or
        it starts at frame ``n`` already (False: the caller skipped them, as ``fvkv stream --resume`` does; ``stride``
        then applies from there, and ``max_frames`` still counts the whole stream).
    **overrides
        :class:`fvkv.RetentionOptions` fields on top of ``retention`` (``mid_capacity=16, num_anchors=4``, ...).

    Yields
    ------
    dict
        ``{"frame": i, "cache_bytes": K/V pool bytes (int), <output>: tensor on the model's device, ...}``.

    Notes
    -----
    If ``model`` is not patched yet, ``stream`` patches it and reverts it when the generator finishes or
    is closed; patch it yourself (:func:`apply_fvkv_to_streamvggt`) to inspect ``handle.cache`` afterwards, or to
    checkpoint the stream: ``handle.state_dict()`` between two results (the frame just yielded is closed) is what
    ``resume=`` takes.
    """
    check_outputs(outputs)
    check_dtype(dtype)
    check_heads_dtype(heads_dtype)
    compile_enabled(compile, "cpu")  # a bad flag raises here, before the model is patched
    start = _resume_start(resume)
    skip = start if skip_resumed else 0
    if not skip_resumed and max_frames is not None:
        # max_frames counts the whole stream; frames that start at frame `start` hold at most the rest of it.
        if max_frames < start:
            raise ValueError(f"resume['frames'] ({start}) is past max_frames ({max_frames})")
        if max_frames == start:
            return
        max_frames -= start

    def length():
        n = count_frames(frames, stride=stride, max_frames=max_frames)
        if n is None:
            raise ValueError(
                "retention is unbounded but the length of frames is unknown (a video or an "
                "iterator): pass max_frames, or retention.for_length(n)"
            )
        return n

    with patched_for_run(model, run_options(retention, overrides, "stream"), length, "stream") as handle:
        yield from _run(
            model, handle, frames, outputs, device, cuda_graph, progress, dtype, stride, max_frames,
            compile, heads_dtype, resume, start, skip,
        )  # fmt: skip


def _resume_start(resume) -> int:
    """The frame a resumed stream goes on at (0 without ``resume``); ``TypeError``/``ValueError`` naming ``resume``
    when it is no handle state (the state itself is checked whole when it is loaded, at the first frame)."""
    if resume is None:
        return 0
    if not isinstance(resume, dict):
        raise TypeError(f"resume must be a handle.state_dict() (a dict), got {type(resume).__name__}")
    frames = resume.get("frames")
    return integer("resume['frames'] (the frames the stream ran)", frames, minimum=0)


def _run(
    model, handle, frames, outputs, device, cuda_graph, progress, dtype, stride, max_frames, compile, heads_dtype,
    resume, start, skip,
):  # fmt: skip
    from tqdm import tqdm

    device, amp_dtype, heads = frame_setup(model, handle, outputs, device, cuda_graph, dtype)
    compiled = compile_enabled(compile, device)
    step = None
    bar = tqdm(disable=not progress, unit="frame", desc="fvkv stream", initial=start)
    # On CUDA, a stored source's next frame is read, checked and uploaded while the GPU runs this one.
    ahead = device.type == "cuda" and stored_source(frames)
    upload = PinnedUpload(device) if ahead else None
    source = iter_frames(frames, stride=stride, max_frames=max_frames, start=skip)
    feed = OneAhead(upload(f) if ahead else f.to(device) for f in source)
    with torch.no_grad():
        for i, frame in enumerate(feed, start):
            image = frame[None]
            if step is None:
                step = FrameStep(
                    model, handle, tuple(image.shape), device, amp_dtype, heads,
                    compile=compiled, heads_dtype=heads_dtype,
                )  # fmt: skip
                step.new_stream()
                if resume is not None:
                    step.resume(resume)
                runner = GraphedFrameStep(step) if cuda_graph else step
            elif tuple(image.shape[2:]) != step.image_hw:
                raise ValueError(
                    f"frame {i} has shape {list(image.shape[1:])}, the stream started with "
                    f"{[3, *step.image_hw]}: every frame of a stream must have one size"
                )
            result = runner(image)
            if ahead:
                upload.consumed(frame)
                feed.fetch()
            bar.update(1)
            yield {"frame": i, "cache_bytes": handle.cache.nbytes(), **{name: result[name] for name in outputs}}
    bar.close()
