"""``stream_many(model, sources, lanes=B)``: many streams through one patched StreamVGGT, one batched step.

Each of the ``B`` lanes is a batch row of the frame step and an independent stream: its own frame counter,
warm-up, anchor tier, k-center selection and camera-head entries (all per row in the caches). A source takes
the first free lane (queue order), runs there until it is exhausted, and the next queued source starts in
that lane with a device-side restart of that lane alone (``FrameKVCache.reset(lanes=...)``); the other lanes
go on untouched. A lane with no source is fed a zero image: its row is computed and thrown away (the compute
is wasted, never mixed into the other rows: every op of the step is per row). Results are the rows of the
batched step, so each source's outputs equal its solo :func:`~fvkv.integrations.streamvggt.stream`
run up to the difference between a batched and an unbatched computation of the same math (and a lane that
is full running under a mask of all-True while another lane warms up).

The step itself is :class:`LaneStep`, which also takes lanes to *hold*: a lane whose stream has no frame at a
step (``fvkv serve``'s sessions between two frames) keeps its memory exactly while the others step
(:meth:`fvkv.FrameKVCache.holding`).

A source that fails (its iterator raises, a frame is refused: 0-255 values, NaN, another size) ends its own lane
only: the lane goes to the next queued source and the other lanes run on. ``stream_many`` raises
:class:`SourcesFailed` once every other source has run to its end, with one :class:`SourceError` per failed
source, naming it and the frame (see :func:`stream_many`).

Under ``torchrun`` the CLI deals sources over ranks with :func:`fvkv.distributed.shard` (round-robin, as the eval
runner deals sequences); ``stream_many`` itself runs what it is given.
"""

from __future__ import annotations

import contextlib
from collections import deque
from collections.abc import Iterator, Sequence

import torch

from fvkv._validate import integer
from fvkv.integrations._compile import compile_enabled
from fvkv.integrations._outputs import check_outputs
from fvkv.integrations._precision import check_dtype, check_heads_dtype
from fvkv.integrations.frames import count_frames, iter_frames
from fvkv.integrations.read_ahead import PinnedUpload
from fvkv.integrations.streamvggt.graph import GraphedFrameStep
from fvkv.integrations.streamvggt.step import FrameStep
from fvkv.integrations.streamvggt.stream_setup import DEFAULT_OUTPUTS, frame_setup, patched_for_run, run_options
from fvkv.options import RetentionOptions


class SourceError(RuntimeError):
    """One source of :func:`stream_many` failed: ``source`` (its index), ``frame`` (the frame it could not give,
    counted after the stride) and the error (``__cause__``, when the source's own iterator or frame check raised).
    """

    def __init__(self, source: int, frame: int, message: str):
        super().__init__(message)
        self.source, self.frame = source, frame


class SourcesFailed(RuntimeError):
    """Raised by :func:`stream_many` after its last step when sources failed; the others ran to their end.

    ``errors`` maps each failed source's index to its :class:`SourceError`, in the order they failed.
    """

    def __init__(self, errors: dict[int, SourceError]):
        self.errors = dict(errors)
        listed = "; ".join(str(e) for e in self.errors.values())
        super().__init__(
            f"{len(self.errors)} source(s) failed, {sorted(self.errors)} (every other source ran to its end): {listed}"
        )


def stream_many(
    model,
    sources: Sequence,
    *,
    lanes: int,
    outputs=DEFAULT_OUTPUTS,
    cuda_graph: bool = False,
    progress: bool = True,
    device=None,
    dtype: torch.dtype | None = None,
    stride: int = 1,
    max_frames: int | None = None,
    retention: RetentionOptions | None = None,
    compile: bool | str = True,
    heads_dtype: torch.dtype | None = None,
    **cache_options,
) -> Iterator[tuple[int, int, dict]]:
    """Stream many sources through StreamVGGT, ``lanes`` at a time in one batched frame step.

    Parameters
    ----------
    model : StreamVGGT
        Patched here if it is not yet (and reverted when the generator finishes or is closed), as in
        :func:`~fvkv.integrations.streamvggt.stream`.
    sources : list
        Each anything ``stream()`` takes as ``frames`` (a ``Tensor[T, 3, H, W]``, an iterable of frames or
        image paths, a folder, a video). Every frame of every source must have the same size (the lanes are
        rows of one batch): a source whose frames differ from the first source's raises ``ValueError`` when
        it joins; run one ``stream_many`` per frame size.
    lanes : int
        Streams advanced together (the batch size of the step; >= 1). Fewer sources than lanes leave lanes
        idle.
    outputs : tuple of str
        As in ``stream()``: ``depth``, ``depth_conf``, ``world_points``, ``world_points_conf``, ``pose_enc``.
    cuda_graph : bool
        Replay the batched step as CUDA graphs (:class:`GraphedFrameStep`, warm-up graph always captured):
        one replay per step for all lanes, including steps where lanes join (the lane restart runs eagerly
        between replays) and lanes still warming up, with or without anchors.
    progress : bool
        One tqdm bar for all sources (frames).
    device, dtype, stride, max_frames, retention, compile, heads_dtype
        As in ``stream()`` (one compile serves every step of the run, whatever lanes join); ``stride`` and
        ``max_frames`` apply to each source. An unbounded ``retention`` is
        resolved to the longest source (every source's length must then be known).
    **cache_options
        :class:`fvkv.RetentionOptions` fields (``mid_capacity=16, num_anchors=4``, ...).

    Yields
    ------
    (source_index, frame_index, outputs)
        ``outputs`` is the dict ``stream()`` yields for that frame of that source alone: ``"frame"``,
        ``"cache_bytes"`` (one lane's K/V pool bytes, what the solo run reports) and the requested outputs
        with a batch dimension of 1 (``depth [1, H, W]``, ``pose_enc [1, 9]``, ...). Within a step the lanes
        yield in lane order; a source's frames come in order.

    Notes
    -----
    Each lane's results are its row of a batch-of-B computation of the same math as the solo run's batch of
    1, so they agree to rounding: in fp32 on the CPU within 1e-5 (rtol and atol; matmuls blocked for B rows
    round apart from one row, and a full lane attends under an all-True mask while a neighbour warms up), with
    identical selections (slot tables and tiers). Under bf16 autocast the difference is bf16 rounding, and a
    near tie in the k-center choice may then go the other way.

    Raises
    ------
    TypeError, ValueError
        At the call: ``lanes`` not a positive int, ``sources`` not a list or tuple, ``stride`` or ``max_frames`` not
        a positive int, unknown ``outputs`` or ``dtype``, a token-level policy (the camera head follows frame
        slots); at the first step: ``cuda_graph`` off CUDA.
    SourcesFailed
        After the last step, when sources failed: a source whose iterator raised (a camera unplugged, a corrupt
        image) or whose frame was refused (not RGB in [0, 1], NaN, a size other than the lanes' or than its own
        first frame) ends there, its lane goes to the next queued source, and every other source runs to its end
        first; its frames before the failure were yielded. ``SourcesFailed.errors`` holds one
        :class:`SourceError` per failed source (``"frame 3 of sources[1]: ..."``). An error of the batched step
        itself (the model) still ends the whole run at once: it belongs to no one source.
    """
    lanes = integer("lanes", lanes, minimum=1)  # streams per batched step
    if not isinstance(sources, (list, tuple)):
        raise TypeError(
            f"sources must be a list or tuple of frame sources (one per stream), got {type(sources).__name__}"
        )
    from fvkv.integrations.frames import _check_read_options

    _check_read_options(stride, max_frames)  # here, not at the first step
    check_outputs(outputs)
    check_dtype(dtype)
    check_heads_dtype(heads_dtype)
    compile_enabled(compile, "cpu")  # a bad flag raises here
    options = run_options(retention, cache_options, "stream_many")  # bad options raise here, not mid-run
    run = dict(
        lanes=int(lanes), outputs=tuple(outputs), device=device, cuda_graph=cuda_graph, dtype=dtype, stride=stride,
        max_frames=max_frames, progress=progress, compile=compile, heads_dtype=heads_dtype,
    )  # fmt: skip
    return _stream_many(model, list(sources), options, run)


def _stream_many(model, sources: list, options: RetentionOptions | None, run: dict):
    """The generator behind :func:`stream_many` (the model is patched at its first step, not at the call)."""

    def longest():
        counts = [count_frames(s, stride=run["stride"], max_frames=run["max_frames"]) for s in sources]
        unknown = [i for i, n in enumerate(counts) if n is None]
        if unknown:
            raise ValueError(
                f"retention is unbounded but the length of sources {unknown} is unknown (a video or an "
                "iterator): pass max_frames, or retention.for_length(n)"
            )
        return max(counts, default=1)

    with patched_for_run(model, options, longest, "stream_many") as handle:
        yield from LaneRunner(model, handle, sources, **run)


class LaneRunner:
    """Iterating it runs ``sources`` through ``lanes`` lanes of one batched frame step (what ``stream_many`` runs).

    Parameters
    ----------
    model : StreamVGGT (patched)
    handle : StreamVGGTHandle
    sources : list
    lanes, outputs, device, cuda_graph, dtype, stride, max_frames, progress, compile, heads_dtype
        As in :func:`stream_many` (``progress`` off by default here).

    Attributes
    ----------
    lane_sources : list of (int or None)
        The source each lane runs (None: idle), as of the step whose results are being yielded.
    steps : int
        Batched steps run.
    frames : int
        Source frames processed (steps x lanes, less the idle lanes' rows).
    joins : int
        Lane restarts: sources started after the first step (each in a lane that ran before, idle or not).
    graphed : GraphedFrameStep or None
        The CUDA-graph runner (``replays``, ``eager_steps``), with ``cuda_graph=True``.
    failures : dict[int, SourceError]
        Sources that failed so far (each ended its own lane only); iterating raises :class:`SourcesFailed` with
        them after the last step.
    """

    def __init__(
        self,
        model,
        handle,
        sources,
        *,
        lanes: int,
        outputs=DEFAULT_OUTPUTS,
        device=None,
        cuda_graph: bool = False,
        dtype: torch.dtype | None = None,
        stride: int = 1,
        max_frames: int | None = None,
        progress: bool = False,
        compile: bool | str = True,
        heads_dtype: torch.dtype | None = None,
    ):
        self.model, self.handle, self.sources = model, handle, list(sources)
        self.lanes, self.outputs, self.cuda_graph = lanes, tuple(outputs), cuda_graph
        self.device, self.dtype, self.progress = device, dtype, progress
        self.stride, self.max_frames = stride, max_frames
        self.compile, self.heads_dtype = compile, heads_dtype
        self.lane_sources: list[int | None] = [None] * lanes
        self.steps = self.frames = self.joins = 0
        self.graphed: GraphedFrameStep | None = None
        self.failures: dict[int, SourceError] = {}

    def _fail(self, index: int, frame: int, message: str, cause: BaseException | None = None) -> None:
        """Record that source ``index`` failed at ``frame`` (its lane is freed by the caller)."""
        error = SourceError(index, frame, message)
        error.__cause__ = cause
        self.failures[index] = error

    def _pull(self, it, index: int, frame: int):
        """The next frame of source ``index`` (None at its end, or when it failed: then it is recorded)."""
        try:
            return next(it, None)
        except Exception as err:  # a source's own failure ends its lane; KeyboardInterrupt ends the run
            it.close()
            text = " ".join(str(err).split()) or type(err).__name__
            self._fail(index, frame, f"frame {frame} of sources[{index}]: {text}", err)
            return None

    def _next_frames(self, iters: list, queue: deque, counts: list[int]) -> tuple[list, list[bool]]:
        """Each lane's frame of this step (None: idle) and which lanes start a new source with it."""
        images, joining = [None] * self.lanes, [False] * self.lanes
        for lane in range(self.lanes):
            frame = None
            if iters[lane] is not None:
                frame = self._pull(iters[lane], self.lane_sources[lane], counts[lane])
            if frame is None:
                iters[lane], self.lane_sources[lane] = None, None
            while frame is None and queue:  # an empty or failed source gives its lane to the next one
                index = queue.popleft()
                it = iter_frames(self.sources[index], stride=self.stride, max_frames=self.max_frames, empty_ok=True)
                frame = self._pull(it, index, 0)
                if frame is not None:
                    iters[lane], self.lane_sources[lane], joining[lane] = it, index, True
            images[lane] = frame
        return images, joining

    def _check_size(self, images: list, joining: list[bool], counts: list[int], image_hw, iters: list) -> None:
        """Fail the sources whose frame of this step is not of ``image_hw``: their lanes idle for this step."""
        for lane, frame in enumerate(images):
            if frame is None or tuple(frame.shape[1:]) == image_hw:
                continue
            index = self.lane_sources[lane]
            if joining[lane]:
                message = (
                    f"sources[{index}] has frames of shape {list(frame.shape)}, the lanes run "
                    f"{[3, *image_hw]}: frames of different sizes cannot share a lane batch; call stream_many "
                    "once per frame size"
                )
            else:
                message = (
                    f"frame {counts[lane]} of sources[{index}] has shape {list(frame.shape)}, the source started "
                    f"with {[3, *image_hw]}: every frame of a stream must have one size"
                )
            self._fail(index, 0 if joining[lane] else counts[lane], message)
            iters[lane].close()
            images[lane], joining[lane], iters[lane], self.lane_sources[lane] = None, False, None, None

    def __iter__(self) -> Iterator[tuple[int, int, dict]]:
        from tqdm import tqdm

        B = self.lanes
        step = LaneStep(
            self.model, self.handle, lanes=B, outputs=self.outputs, device=self.device, cuda_graph=self.cuda_graph,
            dtype=self.dtype, compile=self.compile, heads_dtype=self.heads_dtype,
        )  # fmt: skip
        total = None
        if self.progress:
            lengths = [count_frames(s, stride=self.stride, max_frames=self.max_frames) for s in self.sources]
            total = None if None in lengths else sum(lengths)
        bar = tqdm(disable=not self.progress, total=total, unit="frame", desc=f"fvkv stream x{B} lanes")
        queue, iters, counts = deque(range(len(self.sources))), [None] * B, [0] * B
        with torch.no_grad():
            while True:
                images, joining = self._next_frames(iters, queue, counts)
                if all(frame is None for frame in images):
                    break
                if step.image_hw is None:
                    first = next(frame for frame in images if frame is not None)
                    self._check_size(images, joining, counts, tuple(first.shape[1:]), iters)
                else:
                    self._check_size(images, joining, counts, step.image_hw, iters)
                for lane in range(B):
                    if joining[lane]:
                        counts[lane] = 0
                result = step(images, joining)  # an idle lane's row: computed on zeros, discarded
                self.graphed, self.steps, self.joins = step.graphed, step.steps, step.joins
                lane_bytes = self.handle.cache.nbytes() // B
                for lane, index in enumerate(self.lane_sources):
                    if images[lane] is None:
                        continue
                    out = {name: result[name][lane : lane + 1].clone() for name in self.outputs}
                    yield index, counts[lane], {"frame": counts[lane], "cache_bytes": lane_bytes, **out}
                    counts[lane] += 1
                    self.frames += 1
                    bar.update(1)
        bar.close()
        if self.failures:
            raise SourcesFailed(self.failures)


class LaneStep:
    """One batched frame step over ``lanes`` lanes: what :class:`LaneRunner` and ``fvkv.serve`` run per step.

    Set up at the first call from its frames' size (the step, the batch buffer, the CUDA-graph runner). A call
    takes each lane's frame of this step (or None) and which lanes start a new stream with it; every lane's row
    is computed (an empty lane on zeros). A lane in ``hold`` does not advance: its row is computed and thrown
    away and :meth:`fvkv.FrameKVCache.holding` puts its memory back as it was (a served session whose next frame
    has not arrived yet), while the other lanes step.

    Parameters
    ----------
    model : StreamVGGT (patched)
    handle : StreamVGGTHandle
    lanes, outputs, device, cuda_graph, dtype, compile, heads_dtype
        As in :func:`stream_many`.

    Attributes
    ----------
    image_hw : (int, int) or None
        The frame size of every lane (None before the first call).
    steps, joins : int
        Batched steps run; lane restarts after the first step.
    graphed : GraphedFrameStep or None
    """

    def __init__(
        self, model, handle, *, lanes: int, outputs=DEFAULT_OUTPUTS, device=None, cuda_graph: bool = False,
        dtype: torch.dtype | None = None, compile: bool | str = True, heads_dtype: torch.dtype | None = None,
    ):  # fmt: skip
        self.model, self.handle, self.lanes, self.outputs = model, handle, lanes, tuple(outputs)
        self.cuda_graph, self.compile, self.heads_dtype = cuda_graph, compile, heads_dtype
        self.device, self.amp_dtype, self.heads = frame_setup(model, handle, self.outputs, device, cuda_graph, dtype)
        self.image_hw: tuple[int, int] | None = None
        self.steps = self.joins = 0
        self.graphed: GraphedFrameStep | None = None
        self._batch = self._runner = None
        self._upload: PinnedUpload | None = None
        self._masks: dict[tuple[bool, ...], torch.Tensor] = {}
        # Lanes whose row ran held at the first step (the stream start is not undone): their next frame restarts them.
        self._stale = [False] * lanes

    def lane_mask(self, flags: Sequence[bool]) -> torch.Tensor:
        """``flags`` as a BoolTensor[B] on the device, made once per pattern: a host-to-device copy waits for
        the stream (the steps in flight), and the same few patterns recur."""
        key = tuple(bool(f) for f in flags)
        if key not in self._masks:
            self._masks[key] = torch.tensor(key, dtype=torch.bool, device=self.device)
        return self._masks[key]

    def _start(self, H: int, W: int) -> None:
        B = self.lanes
        self._batch = torch.zeros(B, 3, H, W, device=self.device)
        # A pageable host-to-device copy waits on the host for the steps in flight; the lanes' frames go through
        # pinned buffers on a side stream instead, so the host queues step i + 1 while the GPU runs step i.
        self._upload = PinnedUpload(self.device) if self.device.type == "cuda" else None
        step = FrameStep(
            self.model, self.handle, (B, 3, H, W), self.device, self.amp_dtype, self.heads,
            compile=compile_enabled(self.compile, self.device), heads_dtype=self.heads_dtype,
        )  # fmt: skip
        step.new_stream()  # every lane starts at its first frame
        self._runner = GraphedFrameStep(step, rewarm=True) if self.cuda_graph else step
        self.graphed = self._runner if self.cuda_graph else None
        self.image_hw = (H, W)

    def __call__(
        self, images: Sequence, joining: Sequence[bool], hold: Sequence[bool] | None = None
    ) -> dict[str, torch.Tensor]:
        """Run one batched step; return the step's outputs for every lane (``[B, ...]``, rows of held and empty
        lanes included: the caller keeps the rows it wants, and copies them before the next call).

        Parameters
        ----------
        images : list of (Tensor[3, H, W] or None)
            Each lane's frame (None: an empty or held lane), all of one size (the first call's).
        joining : list of bool
            Lanes that start a new stream with this frame (restarted before the step; at the first call every
            lane starts anyway).
        hold : list of bool, optional
            Lanes that must not advance at this step (their frame, if any, is ignored).
        """
        B = self.lanes
        hold = [False] * B if hold is None else [bool(h) for h in hold]
        if len(images) != B or len(joining) != B or len(hold) != B:
            raise ValueError(f"images, joining and hold must have one entry per lane ({B})")
        first = self._runner is None
        if first:
            frame = next((f for f, h in zip(images, hold) if f is not None and not h), None)
            if frame is None:
                raise ValueError("the first step needs a frame in some lane that is not held")
            self._start(*frame.shape[1:])
        for lane, frame in enumerate(images):
            if frame is not None and not hold[lane] and tuple(frame.shape[1:]) != self.image_hw:
                raise ValueError(
                    f"lane {lane}'s frame has shape {list(frame.shape)}, the lanes run {[3, *self.image_hw]}"
                )
        restart = [j or (s and not h) for j, s, h in zip(joining, self._stale, hold)]
        if not first and any(restart):
            # Every lane has run since the first step, so a joining stream restarts its lane: between steps,
            # eagerly (never captured), on the device.
            self.handle.cache.reset(lanes=self.lane_mask(restart))
            self.joins += sum(restart)
        self._fill_batch(images, hold)
        for lane in range(B):
            if restart[lane]:
                self._stale[lane] = False
        if first:
            self._stale = list(hold)
            held = contextlib.nullcontext()  # no memory yet to keep: the held lanes restart at their first frame
        else:
            held = self.handle.cache.holding(self.lane_mask(hold)) if any(hold) else contextlib.nullcontext()
        with held:
            result = self._runner(self._batch)
        self.steps += 1
        return result

    def _fill_batch(self, images: Sequence, hold: Sequence[bool]) -> None:
        """Each lane's frame into the batch buffer; an empty or held lane's row is zeros (computed and
        discarded, never mixed into the others). CPU frames go through one pinned upload of the whole batch."""
        rows = [None if frame is None or held else frame for frame, held in zip(images, hold)]
        staged = self._upload is not None and all(r is None or r.device.type == "cpu" for r in rows)
        into = self._upload.stage(self._batch.shape, self._batch.dtype) if staged else self._batch
        for lane, frame in enumerate(rows):
            if frame is None:
                into[lane].zero_()
            else:
                into[lane].copy_(frame)
        if staged:
            uploaded = self._upload.send()
            self._batch.copy_(uploaded)
            self._upload.consumed(uploaded)
