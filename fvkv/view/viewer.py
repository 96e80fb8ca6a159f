"""The live view: a thread that folds frame updates into a :class:`ViewState` and redraws a scene.

The streaming thread only calls :meth:`Viewer.submit` (or :meth:`Viewer.submit_result`), which puts a
small update into a bounded :class:`fvkv.view.updates.UpdateQueue` and returns at once. The viewer
thread takes every pending update, folds it in, and redraws at most every ``min_interval`` seconds; when
drawing is slower than the stream, the queue drops the oldest pending updates (counted in
:meth:`Viewer.stats`), and the stream never waits.
"""

from __future__ import annotations

import threading
import time
import warnings
from collections import deque

from fvkv._validate import positive_int
from fvkv.view.state import ViewState
from fvkv.view.updates import FrameUpdate, UpdateQueue, make_update


class Viewer:
    """A live 3D view of a stream, in the browser through viser (or any ``scene`` with ``draw``).

    Parameters
    ----------
    host, port : str, int
        Where the viser page is served (``http://host:port``).
    max_points : int
        Bound on the fused cloud (uniform reservoir sample of every point streamed).
    points_per_frame : int
        Points an update carries at most (a pixel stride on the device).
    max_frustums : int
        Most camera frustums drawn (retained frames always; evicted ones thinned).
    queue_size : int
        Pending updates held while the viewer draws; past it the oldest is dropped.
    min_interval : float
        Shortest time between redraws, in seconds.
    confidence : float
        Initial confidence-quantile threshold of the drawn points, in [0, 1] (a slider on the page).
    layer : int, optional
        Cache layer whose retained frames are shown (default: the last).
    scene : object, optional
        The drawing backend: ``draw(state, confidence, stats)``, optional ``bind(viewer)``, ``close()``,
        ``url``. Default: a :class:`fvkv.view.viser_scene.ViserScene` on ``host:port``.
    """

    def __init__(
        self,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        max_points: int = 200_000,
        points_per_frame: int = 4096,
        max_frustums: int = 128,
        queue_size: int = 4,
        min_interval: float = 0.1,
        confidence: float = 0.5,
        layer: int | None = None,
        scene=None,
    ):
        positive_int("points_per_frame", points_per_frame)
        if not 0.0 <= float(confidence) <= 1.0:
            raise ValueError(f"confidence must be a quantile in [0, 1], got {confidence}")
        if min_interval < 0:
            raise ValueError(f"min_interval must be >= 0 seconds, got {min_interval}")
        self.state = ViewState(max_points=max_points, max_frustums=max_frustums)
        # A dropped update loses its points, not its camera: the trajectory and the frustums stay whole.
        self._late_cameras: deque = deque()
        self.queue = UpdateQueue(
            queue_size, on_drop=lambda u: self._late_cameras.append((u.frame, u.c2w, u.K, u.image_hw))
        )
        self.points_per_frame = points_per_frame
        self.min_interval = float(min_interval)
        self.layer = layer
        self.confidence = float(confidence)
        self.paused = False
        self.draws = 0
        self.errors = 0
        self._dirty = False
        self._applied_drawn = 0
        self._redraw = threading.Event()
        self._idle = threading.Condition()
        if scene is None:
            from fvkv.view.viser_scene import ViserScene

            scene = ViserScene(host=host, port=port)
        self.scene = scene
        if hasattr(scene, "bind"):
            scene.bind(self)
        self._thread = threading.Thread(target=self._loop, name="fvkv-viewer", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ producer side
    def submit(self, update: FrameUpdate) -> bool:
        """Queue one update without waiting; False if an older pending update was dropped for it."""
        if not isinstance(update, FrameUpdate):
            raise TypeError(f"update must be a FrameUpdate, got {type(update).__name__}")
        return self.queue.put(update)

    def submit_result(self, result: dict, image=None, cache=None) -> bool:
        """Build an update from one ``stream()`` result (see :func:`fvkv.view.updates.make_update`) and queue it.

        Parameters
        ----------
        result : dict
            ``frame``, ``pose_enc`` [1, 9] and ``world_points`` [1, H, W, 3] or ``depth`` [1, H, W] (+ confs).
        image : Tensor[3, H, W] in [0, 1], optional
        cache : FrameKVCache or adapter handle, optional
            Read for the frames the memory holds now (see :func:`fvkv.view.updates.retained_frames`).
        """
        return self.submit(make_update(result, image, cache, points_per_frame=self.points_per_frame, layer=self.layer))

    # ------------------------------------------------------------------ controls (the page's widgets call these)
    def set_confidence(self, value: float) -> None:
        """Confidence-quantile threshold in [0, 1] of the drawn points; redraws."""
        if not 0.0 <= float(value) <= 1.0:
            raise ValueError(f"confidence must be a quantile in [0, 1], got {value}")
        self.confidence = float(value)
        self.request_redraw()

    def set_paused(self, paused: bool) -> None:
        """Freeze the drawing (updates are still folded in, so nothing is missed); resuming redraws."""
        self.paused = bool(paused)
        self.request_redraw()

    def request_redraw(self) -> None:
        self._dirty = True
        self._redraw.set()

    # ------------------------------------------------------------------ viewer thread
    def _loop(self) -> None:
        last = float("-inf")
        while True:
            updates = self.queue.take(timeout=0.05)
            while self._late_cameras:
                self.state.add_camera(*self._late_cameras.popleft())
            for update in updates:
                self.state.apply(update)
            if updates:
                self._dirty = True
            closing = self.queue.closed and not self.queue.pending()
            wait = self.min_interval - (time.monotonic() - last)
            if self._dirty and not self.paused and (wait <= 0 or closing):
                self._dirty = False
                self._redraw.clear()
                applied = self.state.updates
                try:
                    self.scene.draw(self.state, self.confidence, self.stats())
                    self.draws += 1
                except Exception as err:  # a broken page must not stop the stream
                    self.errors += 1
                    if self.errors == 1:
                        warnings.warn(f"fvkv viewer: drawing failed: {err!r}", RuntimeWarning, stacklevel=1)
                last = time.monotonic()
                with self._idle:
                    self._applied_drawn = applied
                    self._idle.notify_all()
            elif self._dirty and not self.paused and wait > 0:
                self._redraw.wait(wait)
            if closing and (not self._dirty or self.paused):
                with self._idle:
                    self._idle.notify_all()
                return

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until every queued update is folded in and drawn (not while paused); True if it was in time."""
        deadline = time.monotonic() + timeout
        with self._idle:
            # Taken from the queue is not yet folded in: the worker applies what it took after take() returns.
            while (
                self.queue.pending()
                or self.state.updates < self.queue.taken
                or (not self.paused and self._applied_drawn < self.state.updates)
            ):
                left = deadline - time.monotonic()
                if left <= 0 or not self._thread.is_alive():
                    return False
                self._idle.wait(min(left, 0.05))
        return True

    def stats(self) -> dict:
        """``submitted``, ``dropped`` (updates dropped unseen), ``applied`` (folded in), ``draws``, ``errors``."""
        return {
            "submitted": self.queue.put_count,
            "dropped": self.queue.dropped,
            "applied": self.state.updates,
            "draws": self.draws,
            "errors": self.errors,
            "points": len(self.state.cloud),
        }

    @property
    def url(self) -> str | None:
        """The page's address (None for a scene that serves none)."""
        return getattr(self.scene, "url", None)

    def close(self, timeout: float = 10.0) -> None:
        """Draw what is pending, stop the thread and the page's server (idempotent)."""
        if not self.queue.closed:
            self.queue.close()
            self._redraw.set()
            self._thread.join(timeout)
            if hasattr(self.scene, "close"):
                self.scene.close()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
