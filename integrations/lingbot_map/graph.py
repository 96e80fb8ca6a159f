"""CUDA-graph replay of a patched LingBot-Map's single-frame steps (what ``stream(..., cuda_graph=True)`` runs).

After the scale phase LingBot-Map takes one frame per call. With fvkv's static memory every such call has the
same shapes, and most of what changes from frame to frame lives on the device (slot tables, masks, the special
ring's next entry). Three things are decided on the host, and they pick the program:

- the phase: the pool filling (``"warmup"``), the pool full while the special ring fills (``"filling"``), both
  full (``"steady"``); each attends differently (a masked copy; the same with evictions; split attention);
- whether the frame is a keyframe (stored) or only attended (LingBot-Map's ``keyframe_interval``);
- the frame index from which LingBot-Map builds the 3-D RoPE positions (aggregator and camera head), an argument
  on the host: :class:`LivePositions` turns those positions into a static input refilled before each replay.

Each (phase, keyframe) program is captured the second time it comes up, at that very frame: the first ran
eagerly, so every kernel the capture records has run once. A capture runs the step's Python without its kernels;
the host bookkeeping is then put back, the graph replayed for the frame, and the replay booked. A replay's host
bookkeeping is the capture's: the counters the captured step moved (frames stored, the host model's frame
counters, evictions) move again by as much, and the pool books the frame with :meth:`fvkv.FrameKVCache.replayed`.

Frames that stay eager: the scale phase and the first frame of each program. With anchors the data decides when
the pool is full; replays learn it from an asynchronous read-back (:meth:`fvkv.FrameKVCache.replayed`) up to
two frames late, and the warm-up program stays exact meanwhile: its masks are rebuilt on the device, and frames
the pool drops reach the special ring from the device's slot tables (``SideTiers.capture_evicted``).

A frame past a 3-D RoPE table raises on replays too (the refill checks it), and
:meth:`GraphedLingBotStep.close` gives the RoPE modules their own ``forward`` back when the stream ends.
"""

from __future__ import annotations

import contextlib
import inspect
from collections.abc import Callable

import torch

from fvkv.integrations.lingbot_map.patch import check_rope_table


class LivePositions:
    """The positions of one 3-D RoPE module (LingBot-Map's ``WanRotaryPosEmbed``) as a static buffer.

    ``forward`` is patched on the module instance through ``handle`` (``revert_fvkv`` undoes it). Eagerly the
    module works as before, and the arguments of its last single-frame call are recorded. While :attr:`frozen`
    it returns :attr:`buffer`, which :meth:`refresh` fills with the positions of frame ``counter()``: the frame
    index the host model would pass next.

    Parameters
    ----------
    handle : LingBotMapHandle
    module : torch.nn.Module
        The RoPE module (``aggregator.rope3d`` or ``camera_head.rope3d``).
    counter : callable () -> int
    owner : str
        Names the module in errors (``"the aggregator"``).
    """

    def __init__(self, handle, module, counter: Callable[[], int], owner: str):
        self.module, self.counter, self.owner = module, counter, owner
        self.frozen = False
        self.buffer: torch.Tensor | None = None
        self._call: dict | None = None
        original = type(module).forward
        signature = inspect.signature(original)
        live = self

        def forward(mod, *args, **kwargs):
            if live.frozen:
                return live.buffer
            bound = signature.bind(mod, *args, **kwargs)
            bound.apply_defaults()
            call = dict(list(bound.arguments.items())[1:])  # without the module itself
            if call.get("f_end") is not None and call["f_end"] - call["f_start"] == 1:
                live._call = call
            return original(mod, *args, **kwargs)

        handle.patch_method(module, "forward", forward)

    @property
    def ready(self) -> bool:
        """Whether a single-frame call was seen (so :meth:`refresh` knows every argument but the frame)."""
        return self._call is not None

    def refresh(self) -> None:
        """Fill :attr:`buffer` with the positions of frame ``counter()`` (allocated at the first call)."""
        if self._call is None:
            raise RuntimeError("LivePositions.refresh() before any single-frame call of the module")
        f = int(self.counter())
        check_rope_table(self.module, f, 1, self.owner)  # a replay runs no check of its own
        positions = type(self.module).forward(self.module, **dict(self._call, f_start=f, f_end=f + 1))
        if self.buffer is None:
            self.buffer = positions.clone()
        else:
            self.buffer.copy_(positions)


class CudaGraphs:
    """Captures with ``torch.cuda.CUDAGraph``; all graphs of a stream share one memory pool.

    Sharing is safe because the programs never run at the same time and each one's outputs stay referenced
    (by its caller) for as long as the graphs live.
    """

    def __init__(self):
        self._pool = torch.cuda.graph_pool_handle()

    def capture(self, fn: Callable[[], dict], host=None) -> tuple[Callable[[], None], dict]:
        """Record ``fn`` (its Python runs, its kernels do not) -> ``(replay, fn's outputs as static tensors)``.

        ``host`` is the step that captures, for a backend that reports on it (the tests' emulated graphs).
        """
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, pool=self._pool):
            out = fn()
        return graph.replay, out


class GraphedLingBotStep:
    """Runs a patched LingBot-Map's single-frame steps, replaying captured programs where it can.

    Parameters
    ----------
    model : GCTStream (patched)
    handle : LingBotMapHandle
    run_frame : callable (image [B, 3, H, W], keyframe: bool) -> dict
        One eager frame: the model's forward and ``handle.end_frame``; returns LingBot-Map's prediction dict.
    keep : iterable of str
        The prediction entries a replay returns (copied out of the graph's static outputs).
    graphs : object with ``capture(fn, host) -> (replay, outputs)``, optional
        Default :class:`CudaGraphs`.

    Attributes
    ----------
    replays : dict
        Replays per program ``(phase, keyframe)``.
    eager_steps : int
        Frames run eagerly.
    """

    def __init__(self, model, handle, run_frame, *, keep, graphs=None):
        if handle.options.camera == "host" and getattr(model, "camera_head", None) is not None:
            raise ValueError(
                "cuda_graph=True needs camera='bounded': with camera='host' the camera head's own cache grows "
                "every frame, which a replayed program cannot"
            )
        self.model, self.handle, self.run_frame = model, handle, run_frame
        self.keep = tuple(keep)
        self._graphs = graphs if graphs is not None else CudaGraphs()
        self.programs: dict[tuple[str, bool], tuple[Callable[[], None], dict, dict]] = {}
        self.replays: dict[tuple[str, bool], int] = {}
        self.eager_steps = 0
        self._seen: set[tuple[str, bool]] = set()
        self.static_image: torch.Tensor | None = None
        agg, head = model.aggregator, getattr(model, "camera_head", None)
        self.positions: list[LivePositions] = []
        if getattr(agg, "enable_3d_rope", False) and getattr(agg, "rope3d", None) is not None:
            self.positions.append(
                LivePositions(handle, agg.rope3d, lambda: agg.total_frames_processed, "the aggregator")
            )
        if head is not None and getattr(head, "rope3d", None) is not None:
            self.positions.append(LivePositions(handle, head.rope3d, lambda: head.frame_idx, "the camera head"))

    def __call__(self, image: torch.Tensor, keyframe: bool) -> dict:
        """image [B, 3, H, W] -> LingBot-Map's predictions of this frame (eager: all of them; replayed: ``keep``)."""
        key = self.program(keyframe)
        if key in self.programs:
            return self._replay(key, image)
        if key is not None and key in self._seen and all(p.ready for p in self.positions):
            return self._capture(key, image, keyframe)
        if key is not None:
            self._seen.add(key)
        self.eager_steps += 1
        return self.run_frame(image, keyframe)

    def close(self) -> None:
        """Put back the RoPE modules' own ``forward`` and drop the programs (the stream is over)."""
        for p in self.positions:
            self.handle.unpatch_method(p.module, "forward")
        self.positions, self.programs = [], {}

    def program(self, keyframe: bool) -> tuple[str, bool] | None:
        """The program the next frame runs, ``(phase, keyframe)``, or None where it must run eagerly."""
        h = self.handle
        if h.cache is None or h.stored < max(h.options.scale_frames, 1):
            return None  # the stream's first frames: fixed tier, frame-0 special tokens
        if not h.cache.is_full:
            phase = "warmup"
        elif h.tiers.R and h.tiers.ring_count < h.tiers.R:
            phase = "filling"
        else:
            phase = "steady"
        return phase, bool(keyframe)

    # -- capture and replay
    def _run_frozen(self, keyframe: bool) -> dict:
        with self.frozen_positions():
            return self.run_frame(self.static_image, keyframe)

    @contextlib.contextmanager
    def frozen_positions(self):
        """Inside, the RoPE modules return their static buffers (what a captured program reads)."""
        for p in self.positions:
            p.frozen = True
        try:
            yield
        finally:
            for p in self.positions:
                p.frozen = False

    def _load(self, image: torch.Tensor) -> None:
        if self.static_image is None:
            self.static_image = image.clone()
        elif image.shape != self.static_image.shape:
            raise ValueError(
                f"image has shape {list(image.shape)}, the captured programs take {list(self.static_image.shape)}"
            )
        else:
            self.static_image.copy_(image)
        for p in self.positions:
            p.refresh()

    def _capture(self, key: tuple[str, bool], image: torch.Tensor, keyframe: bool) -> dict:
        self._load(image)
        before = self._host_state()
        try:
            replay, out = self._graphs.capture(lambda: self._run_frozen(keyframe), self)
            after = self._host_state()
        finally:
            self._restore_host_state(before)  # a capture that raised leaves the stream as it was, too
        moved = {name: after[0][name] - value for name, value in before[0].items()}
        self.programs[key] = (replay, out, moved)
        self.replays[key] = 0
        return self._replay(key, image, loaded=True)

    def _replay(self, key: tuple[str, bool], image: torch.Tensor, *, loaded: bool = False) -> dict:
        if not loaded:
            self._load(image)
        replay, out, moved = self.programs[key]
        replay()
        self._book(moved, keyframe=key[1])
        self.replays[key] += 1
        return {name: out[name].clone() for name in self.keep if name in out}

    def _book(self, moved: dict, *, keyframe: bool) -> None:
        """The host bookkeeping of one replay: the captured step's counters moved again, the frame booked."""
        for name, delta in moved.items():
            if delta:
                owner, attr = self._counters()[name]
                setattr(owner, attr, getattr(owner, attr) + delta)
        if keyframe:
            self.handle.cache.replayed()

    # -- host state
    def _counters(self) -> dict[str, tuple[object, str]]:
        h, agg, head = self.handle, self.model.aggregator, getattr(self.model, "camera_head", None)
        counters = {
            "stored": (h, "stored"),
            "fixed": (h.tiers, "fixed_count"),
            "ring": (h.tiers, "ring_count"),
            "frames_processed": (agg, "total_frames_processed"),
        }
        if head is not None and hasattr(head, "frame_idx"):
            counters["camera_frame"] = (head, "frame_idx")
        return counters

    def _host_state(self) -> tuple:
        """What a frame step changes on the host: counters, the handle's frame flags, the pool's bookkeeping."""
        h = self.handle
        counters = {name: int(getattr(owner, attr)) for name, (owner, attr) in self._counters().items()}
        flags = (h.frame_open, h._kind, h._keyframe, h._evicts, list(h._pending), h._pending_frames)
        return counters, flags, h.cache._host_bookkeeping()

    def _restore_host_state(self, state: tuple) -> None:
        counters, flags, cache = state
        h = self.handle
        for name, (owner, attr) in self._counters().items():
            setattr(owner, attr, counters[name])
        h.frame_open, h._kind, h._keyframe, h._evicts, pending, h._pending_frames = flags
        h._pending = list(pending)
        h.cache._restore_host_bookkeeping(cache)
