"""``stream(model, frames)``: per-frame StreamVGGT predictions with bounded memory, optionally as CUDA graphs."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import torch

from fvkv._validate import device_for
from fvkv.integrations._adapter import resolve_adapter_retention
from fvkv.integrations._checkpoint import load_weights, read_state_dict
from fvkv.integrations._compile import compile_enabled
from fvkv.integrations._precision import autocast_dtype, check_dtype, check_heads_dtype
from fvkv.integrations.frames import count_frames, iter_frames
from fvkv.integrations.streamvggt.patch import (
    apply_fvkv_to_streamvggt,
    patched_handle,
    revert_fvkv,
)
from fvkv.integrations.streamvggt.step import FrameStep
from fvkv.options import RetentionOptions

#: Why StreamVGGT's classes do not import, and what to do.
STREAMVGGT_MISSING = (
    "StreamVGGT is not installed: put its public source (github.com/wzzheng/StreamVGGT, src/) on PYTHONPATH or "
    "pip-install it; fvkv does not ship it"
)
DEFAULT_OUTPUTS = ("depth", "depth_conf", "world_points", "pose_enc")
OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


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


class GraphedFrameStep:
    """Replays captured :class:`FrameStep` s: one graph for the warm-up, one once the pool is full.

    What ``stream(..., cuda_graph=True)`` runs; ``GraphedFrameStep(step)(image)`` is called like ``step(image)``
    (``image`` [B, 3, H, W] on a CUDA device) and returns the same outputs.

    The two phases differ in shape-free ways only (warm-up attends through a mask, a full pool without
    one), so each phase is one graph. Both are made at the stream's first frame, which runs eagerly: after
    it, each phase is rehearsed (:meth:`FrameStep.rehearsal`) once eagerly, so that every kernel the graph
    records has run, then captured, and the rehearsals are undone. Every later frame is then one replay,
    with no eager frame or capture in the stream's middle. With anchors the warm-up is replayed too: the
    cache learns that the pool filled from an asynchronous read-back (:meth:`fvkv.FrameKVCache.replayed`), and
    the masked warm-up program stays exact over a full pool until the switch. The graphs share one memory pool
    (they never run at the same time) and both live as long as the runner: freeing the warm-up graph would give back
    only its outputs, and destroying a graph may release the cuBLAS workspace the other one records.

    While an attention hook is registered (:meth:`StreamVGGTHandle.register_attention_hook`) frames run
    eagerly, and a stream that starts with one is not captured: a hook is Python, which a replay skips.

    Parameters
    ----------
    step : FrameStep
        The eager step (its handle's cache is allocated at the first frame).
    rewarm : bool
        Capture the warm-up graph even when the pool is already full after the first frame: lanes restarted
        by ``cache.reset(lanes=...)`` take the pool back to its warm-up (the multi-stream runner's case).

    Attributes
    ----------
    replays : dict
        Replays per phase (``"warmup"``, ``"steady"``) since construction.
    eager_steps : int
        Frames run eagerly (the first, and those with an attention hook).
    """

    def __init__(self, step: FrameStep, *, rewarm: bool = False):
        self.step = step
        self.rewarm = rewarm
        self.graphs: dict[str, tuple[torch.cuda.CUDAGraph, dict[str, torch.Tensor]]] = {}
        self.static_image: torch.Tensor | None = None
        self.replays = {"warmup": 0, "steady": 0}
        self.eager_steps = 0

    def __call__(self, image: torch.Tensor) -> dict[str, torch.Tensor]:
        handle = self.step.handle
        if handle.has_attention_hooks:
            self.eager_steps += 1
            return self.step(image)
        cache = handle.cache
        if cache is None or cache.frames_seen == 0:
            self.eager_steps += 1
            out = self.step(image)
            self._capture_ahead(image)
            return out
        phase = "steady" if cache.is_full else "warmup"
        if phase not in self.graphs:
            self.eager_steps += 1
            return self.step(image)
        graph, static_out = self.graphs[phase]
        self.static_image.copy_(image)
        graph.replay()
        cache.replayed()
        self.replays[phase] += 1
        return {k: v.clone() for k, v in static_out.items()}

    def _capture_ahead(self, image: torch.Tensor) -> None:
        cache = self.step.handle.cache
        self.static_image = image.clone()
        pool = torch.cuda.graph_pool_handle()
        warmup = cache.warmup_replayable and (self.rewarm or not cache.is_full)
        phases = (["warmup"] if warmup else []) + ["steady"]
        for phase in phases:  # captured in the order they replay (their memory is shared)
            full = phase == "steady"
            with self.step.rehearsal(full=full):
                self.step(self.static_image)
            torch.cuda.synchronize()
            graph = torch.cuda.CUDAGraph()
            with self.step.rehearsal(full=full), torch.cuda.graph(graph, pool=pool):
                # Capture records the step and runs its Python bookkeeping without running its kernels.
                self.graphs[phase] = (graph, self.step(self.static_image))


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
        Run the aggregator's blocks ``torch.compile``'d (:mod:`fvkv.integrations.streamvggt_blocks`): True
        (default) on CUDA, where the first frame compiles them (inductor's cache makes a later stream's first
        frame shorter) and every replay runs inductor's fused kernels; on the CPU True compiles nothing, and
        ``"always"`` compiles there too. A compiler that fails says so in one warning and the blocks run
        uncompiled. Either way the aggregator's linear and convolution weights are cast to the autocast dtype
        once per stream, not at every call (a copy, freed when the stream ends).
    heads_dtype : torch.dtype, optional
        Autocast dtype of the depth and point heads: None (default) runs them in fp32 as StreamVGGT does;
        ``torch.bfloat16`` is faster, with the error against fp32 that docs/benchmarks.md gives.
    **overrides
        :class:`fvkv.RetentionOptions` fields on top of ``retention`` (``mid_capacity=16, num_anchors=4``, ...).

    Yields
    ------
    dict
        ``{"frame": i, "cache_bytes": K/V pool bytes (int), <output>: tensor on the model's device, ...}``.

    Notes
    -----
    If ``model`` is not patched yet, ``stream`` patches it and reverts it when the generator finishes or
    is closed; patch it yourself (:func:`apply_fvkv_to_streamvggt`) to inspect ``handle.cache`` afterwards.
    """
    check_outputs(outputs)
    check_dtype(dtype)
    check_heads_dtype(heads_dtype)
    compile_enabled(compile, "cpu")  # a bad flag raises here, before the model is patched

    def length():
        n = count_frames(frames, stride=stride, max_frames=max_frames)
        if n is None:
            raise ValueError(
                "retention is unbounded but the length of frames is unknown (a video or an "
                "iterator): pass max_frames, or retention.for_length(n)"
            )
        return n

    handle, patched_here = patch_for_stream(model, retention, overrides, length)
    try:
        yield from _run(
            model, handle, frames, outputs, device, cuda_graph, progress, dtype, stride, max_frames,
            compile, heads_dtype,
        )  # fmt: skip
    finally:
        if patched_here:
            revert_fvkv(model)  # stream() patched the model, so it leaves it as it found it


def check_outputs(outputs) -> None:
    """Raise ``ValueError`` naming the entries of ``outputs`` that are not among :data:`OUTPUTS` (``TypeError``
    unless it is a collection of names: a lone string would be read letter by letter)."""
    if isinstance(outputs, str) or not isinstance(outputs, Iterable):
        raise TypeError(f"outputs must be a tuple of names from {OUTPUTS}, got {outputs!r}")
    unknown = sorted(set(outputs) - set(OUTPUTS))
    if unknown:
        raise ValueError(f"outputs {unknown} are not among {OUTPUTS}")


def check_frame_level(policy: str, caller: str) -> None:
    """Raise ``ValueError`` naming ``policy`` when it keeps tokens: ``caller`` runs the camera head, whose cache
    follows the global layers' frame slots."""
    if policy == "token_diversity":
        raise ValueError(
            f"{caller} needs a frame-level policy: policy='token_diversity' bounds the aggregator only and the "
            "camera head's cache follows frame slots (compare it through TokenKVCache, fvkv diagnose or fvkv drift)"
        )


def patch_for_stream(model, retention, overrides: dict, length, caller: str = "stream") -> tuple:
    """The handle a stream runs with, and whether it was patched here (then the caller reverts it).

    Package-internal (``stream`` and ``stream_many``): an unpatched model is patched with ``retention`` and
    ``overrides``; a patched one is re-patched only when options are given (equal ones return its handle).
    ``length()`` gives the number of frames that an unbounded retention is resolved to; it is called only
    then, and may raise ``ValueError`` when that number is unknown. A token-level policy raises before the
    model is patched (see :func:`check_frame_level`).
    """
    handle = patched_handle(model)
    patched_here = handle is None
    if handle is None or retention is not None or overrides:
        options = resolve_adapter_retention(retention, overrides)
        check_frame_level(options.policy, caller)
        if options.is_unbounded:
            options = options.for_length(max(length(), 1))
        handle = apply_fvkv_to_streamvggt(model, options)
    else:
        check_frame_level(handle.retention.policy, caller)  # a model the caller patched so
    return handle, patched_here


def frame_setup(model, handle, outputs, device, cuda_graph: bool, dtype) -> tuple:
    """``(device, amp_dtype, heads)`` of a frame step for ``outputs`` (see :class:`FrameStep`)."""
    device = device_for(model, device)
    if cuda_graph and device.type != "cuda":
        raise ValueError("cuda_graph=True needs the model on a CUDA device")
    amp_dtype = autocast_dtype(dtype, device)
    heads = set()
    if {"depth", "depth_conf"} & set(outputs) or handle.retention.num_anchors:
        heads.add("depth")  # the anchor tier needs depth confidence
    if {"world_points", "world_points_conf"} & set(outputs):
        heads.add("points")
    return device, amp_dtype, heads


def _run(model, handle, frames, outputs, device, cuda_graph, progress, dtype, stride, max_frames, compile, heads_dtype):
    from tqdm import tqdm

    device, amp_dtype, heads = frame_setup(model, handle, outputs, device, cuda_graph, dtype)
    compiled = compile_enabled(compile, device)
    step = None
    bar = tqdm(disable=not progress, unit="frame", desc="fvkv stream")
    with torch.no_grad():
        for i, image in enumerate(iter_frames(frames, stride=stride, max_frames=max_frames)):
            image = image.to(device)[None]
            if step is None:
                step = FrameStep(
                    model, handle, tuple(image.shape), device, amp_dtype, heads,
                    compile=compiled, heads_dtype=heads_dtype,
                )  # fmt: skip
                step.new_stream()
                runner = GraphedFrameStep(step) if cuda_graph else step
            elif tuple(image.shape[2:]) != step.image_hw:
                raise ValueError(
                    f"frame {i} has shape {list(image.shape[1:])}, the stream started with "
                    f"{[3, *step.image_hw]}: every frame of a stream must have one size"
                )
            result = runner(image)
            bar.update(1)
            yield {"frame": i, "cache_bytes": handle.cache.nbytes(), **{name: result[name] for name in outputs}}
    bar.close()
