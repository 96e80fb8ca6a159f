"""Sessions as lanes: a worker thread that owns the model and runs one batched lane step for every session.

A session takes a free lane (or waits in a bounded queue, or is refused), sends frames into its own bounded
inbox and gets one result per frame it sent that was run. At each step the worker takes the oldest frame of
every session that has one; a session with none is *held* (its lane does not advance, see
:meth:`fvkv.FrameKVCache.holding`), so a session's results do not depend on when its frames arrive.

Backpressure: drop-oldest. A session whose inbox is full when a frame arrives loses its oldest waiting frame
(what a live camera wants: the newest view), counted in ``dropped["queue"]`` and reported in every result; a
frame over the session's rate limit is dropped on arrival and counted in ``dropped["rate"]``. The worker never
waits on a client: results go to each session's outbox through the event loop (``deliver``), so a slow client
slows neither the step nor the other sessions.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable

import numpy as np


class LanesFull(RuntimeError):
    """Every lane is busy and the waiting queue is full: the new session is refused."""


@dataclasses.dataclass
class PendingFrame:
    seq: int
    image: np.ndarray  # float32 [3, H, W]
    received: float  # time.monotonic() at arrival


class Session:
    """One client's stream: its inbox, counters and the callback results go to.

    ``deliver(kind, payload)`` is called from the worker thread: ``("result", dict)`` per frame, ``("ready", lane)``
    when the session gets its lane, ``("error", (code, message, seq))`` for a frame the step could not take.
    """

    def __init__(self, sid: int, deliver: Callable, *, queue_frames: int, max_fps: float | None):
        self.id = sid
        self.deliver = deliver
        self.inbox: collections.deque[PendingFrame] = collections.deque()
        self.queue_frames = queue_frames
        self.max_fps = max_fps
        self.lane: int | None = None
        self.started = False  # its first frame has run (its lane restarted with it)
        self.closing = False
        self.frames = 0
        self.in_flight = 0  # frames taken (into a step, or refused) whose result or error is not delivered yet
        self.dropped = {"queue": 0, "rate": 0}
        self._allowance = float(max_fps or 0.0)
        self._last = time.monotonic()

    def rate_allows(self, now: float) -> bool:
        """A token bucket of ``max_fps`` tokens a second (burst: one second's worth, at least one frame)."""
        if not self.max_fps:
            return True
        burst = max(1.0, self.max_fps)
        self._allowance = min(burst, self._allowance + (now - self._last) * self.max_fps)
        self._last = now
        if self._allowance < 1.0:
            return False
        self._allowance -= 1.0
        return True


class LaneSessions:
    """The session manager: ``lanes`` lanes of one batched step, a waiting queue, and the worker thread.

    Parameters
    ----------
    step : callable
        ``step(images, joining, hold) -> {name: Tensor[B, ...]}`` (a :class:`fvkv.integrations.streamvggt.lanes.
        LaneStep`); called from the worker thread only, which owns the model.
    memory : callable
        ``memory() -> list[list[int]]`` or ``LongTensor[B, slots]`` (a slot's frame, -1 empty): per lane, the
        frames its memory holds after the step. A tensor is read back with the step's results, one step behind.
    lanes : int
    outputs : tuple of str
        The step outputs each result carries.
    max_waiting : int
        Sessions that may wait for a lane (0: refuse at once when every lane is busy).
    queue_frames : int
        Frames a session's inbox holds (drop-oldest beyond).
    max_fps : float or None
        Frames per second a session may send (None: unlimited).
    """

    def __init__(self, step, memory, *, lanes: int, outputs, max_waiting: int, queue_frames: int, max_fps):
        self.step, self.memory, self.lanes = step, memory, lanes
        self.outputs = tuple(outputs)
        self.max_waiting, self.queue_frames, self.max_fps = max_waiting, queue_frames, max_fps
        self.lane_of: list[Session | None] = [None] * lanes
        self.waiting: collections.deque[Session] = collections.deque()
        self._cond = threading.Condition()
        self._next_id = 0
        self._stop = False
        self._thread: threading.Thread | None = None
        self.image_hw: tuple[int, int] | None = None
        # Metrics (read by /metrics; written under the lock or by the worker alone).
        self.frames_total = self.steps_total = self.errors_total = 0
        self.dropped_total = {"queue": 0, "rate": 0}
        self.sessions_total = self.refused_total = 0
        self._recent: collections.deque[tuple[float, int]] = collections.deque()
        self.step_seconds = 0.0
        self.failure: str | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="fvkv-serve-lanes", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()

    # ------------------------------------------------------------------ called from the event loop
    def open(self, deliver: Callable) -> tuple[Session, int]:
        """A new session and its queue position (0: it has a lane now); :class:`LanesFull` if it cannot wait."""
        with self._cond:
            free = next((i for i, s in enumerate(self.lane_of) if s is None), None)
            if free is None and len(self.waiting) >= self.max_waiting:
                self.refused_total += 1
                raise LanesFull(
                    f"all {self.lanes} lanes are busy and {len(self.waiting)} session(s) already wait "
                    f"(at most {self.max_waiting}): try again later"
                )
            session = Session(self._next_id, deliver, queue_frames=self.queue_frames, max_fps=self.max_fps)
            self._next_id += 1
            self.sessions_total += 1
            if free is not None:
                session.lane = free
                self.lane_of[free] = session
                return session, 0
            self.waiting.append(session)
            return session, len(self.waiting)

    def submit(self, session: Session, seq: int, image: np.ndarray) -> None:
        """Queue one decoded frame of ``session`` (drop-oldest when its inbox is full; dropped over the rate)."""
        now = time.monotonic()
        with self._cond:
            if session.closing:
                return
            if not session.rate_allows(now):
                session.dropped["rate"] += 1
                self.dropped_total["rate"] += 1
                return
            if len(session.inbox) >= session.queue_frames:
                session.inbox.popleft()
                session.dropped["queue"] += 1
                self.dropped_total["queue"] += 1
            session.inbox.append(PendingFrame(seq, image, now))
            self._cond.notify_all()

    def close(self, session: Session, *, drain: bool) -> None:
        """End ``session``: with ``drain`` its queued frames still run (a clean close), else they are dropped."""
        with self._cond:
            session.closing = True
            if not drain:
                session.inbox.clear()
            if session in self.waiting:  # it never had a lane: nothing of it ran or will
                self.waiting.remove(session)
                session.deliver("drained", None)
            else:
                self._drained_if_done(session)
            self._cond.notify_all()

    def idle(self, session: Session) -> bool:
        """Whether ``session`` has nothing queued (its close has nothing left to run)."""
        with self._cond:
            return not session.inbox

    # ------------------------------------------------------------------ worker
    def _free_lane(self, session: Session) -> None:
        lane = session.lane
        self.lane_of[lane] = None
        session.lane = None
        if self.waiting:
            nxt = self.waiting.popleft()
            nxt.lane = lane
            self.lane_of[lane] = nxt
            nxt.deliver("ready", lane)
            for i, s in enumerate(self.waiting, 1):
                s.deliver("queued", i)

    def _drained_if_done(self, session: Session) -> None:
        """Under the lock: a closing session with nothing left to run or answer leaves its lane, and "drained" is
        its last message. One step behind, a session may have two frames in flight (and a refused one waiting for
        its error): its lane is freed only when the last of them is answered."""
        if session.closing and not session.inbox and not session.in_flight and session.lane is not None:
            self._free_lane(session)
            session.deliver("drained", None)

    def _take(self):
        """Each lane's frame of the next step, under the lock: ``((sessions, frames, images, joining, hold),
        refused)``.

        ``refused``: ``(session, seq, message)`` of each frame not of the lanes' size; its error is sent after the
        step before is delivered (:meth:`_refuse`), so that it follows the result of the session's previous frame.
        """
        B = self.lanes
        sessions, frames = [None] * B, [None] * B
        images, joining, hold = [None] * B, [False] * B, [True] * B
        refused = []
        size = self.image_hw  # before the first step, the first frame taken sets the lanes' size
        for lane, session in enumerate(self.lane_of):
            if session is None or not session.inbox:
                continue
            pending = session.inbox.popleft()
            hw = tuple(pending.image.shape[1:])
            size = size or hw
            if hw != size:
                # ``size``, not ``self.image_hw``: at the first step the latter is still None.
                self.errors_total += 1
                session.in_flight += 1  # answered by its error, in the session's frame order
                refused.append(
                    (session, pending.seq, f"frame of {hw[1]}x{hw[0]} pixels, the lanes run {size[1]}x{size[0]}: "
                     "every session's frames must have the server's size"),
                )  # fmt: skip
                continue
            sessions[lane], frames[lane] = session, pending
            images[lane] = pending.image
            joining[lane], hold[lane] = not session.started, False
            session.started = True
            session.in_flight += 1
        return (sessions, frames, images, joining, hold), refused

    def _refuse(self, refused) -> None:
        with self._cond:
            for session, seq, message in refused:
                session.in_flight -= 1
                session.deliver("error", ("frame_size", message, seq))
                self._drained_if_done(session)  # a closing session's refused last frame ends it

    def _has_frames(self) -> bool:
        return any(s is not None and s.inbox for s in self.lane_of)

    def _run(self) -> None:
        # One step behind: step i + 1 is queued on the GPU before step i's results are read back, so the host's
        # copies, encoding and delivery of step i overlap the GPU running step i + 1. With nothing queued the
        # last step's results are read at once (no frame waits for a later one).
        behind = None
        while True:
            with self._cond:
                while not self._stop and behind is None and not self._has_frames():
                    self._cond.wait()
                stop = self._stop
                taken, refused = self._take() if not stop and self._has_frames() else (None, ())
            if stop:
                if behind is not None:  # a step already run is still answered, as before the pipeline
                    self._deliver(*behind)
                return
            launched = failed = None
            if taken is not None and not all(taken[4]):
                try:
                    launched = self._launch(*taken)
                except Exception as err:  # the step itself failed: it belongs to the sessions it ran
                    failed = (taken[0], taken[1], err)
            if behind is not None:
                self._deliver(*behind)  # results reach each session in the order of its frames
            if failed is not None:
                self._step_failed(*failed)
            if refused:
                self._refuse(refused)
            behind = launched

    def _launch(self, sessions, frames, images, joining, hold):
        """Queue one step and the copies of its results to the host: ``(sessions, frames, copies, began)``."""
        import torch

        tensors = [None if im is None else torch.from_numpy(im) for im in images]
        began = time.perf_counter()
        with torch.no_grad():
            result = self.step(tensors, joining, hold)
            rows = {name: result[name].float() for name in self.outputs}
            memory = self.memory()
        copies = _HostCopies({**rows, _MEMORY: memory})
        if self.image_hw is None:
            self.image_hw = tuple(next(im for im in images if im is not None).shape[1:])
        return sessions, frames, copies, began

    def _step_failed(self, sessions, frames, err: BaseException) -> None:
        text = " ".join(str(err).split()) or type(err).__name__
        self.failure = text
        with self._cond:
            for lane, session in enumerate(sessions):
                if session is not None:
                    session.in_flight -= 1
                    self.errors_total += 1
                    session.deliver("fatal", ("step_failed", f"the lane step failed: {text}", frames[lane].seq))
                    self._drained_if_done(session)  # closed while this step was in flight: nothing else frees it

    def _deliver(self, sessions, frames, copies, began) -> None:
        """Wait for one step's results on the host and hand each of its sessions its row."""
        try:
            host = copies.wait()
        except Exception as err:  # an asynchronous device error of that step
            self._step_failed(sessions, frames, err)
            return
        memory = _memory_lists(host.pop(_MEMORY))
        seconds = time.perf_counter() - began
        now = time.monotonic()
        with self._cond:
            self.steps_total += 1
            self.step_seconds += seconds
            for lane, session in enumerate(sessions):
                if session is None:
                    continue
                pending = frames[lane]
                out = {name: host[name][lane].numpy() for name in self.outputs}
                session.deliver(
                    "result",
                    {
                        "seq": pending.seq,
                        "frame": session.frames,
                        "lane": lane,
                        "memory": memory[lane],
                        "dropped": dict(session.dropped),
                        "server_ms": round((now - pending.received) * 1e3, 3),
                        "outputs": out,
                    },
                )
                session.frames += 1
                session.in_flight -= 1
                self.frames_total += 1
                self._recent.append((now, 1))
                self._drained_if_done(session)

    # ------------------------------------------------------------------ metrics
    def snapshot(self) -> dict:
        """What ``/health`` and ``/metrics`` report (frames/s over the last 10 s)."""
        now = time.monotonic()
        with self._cond:
            while self._recent and now - self._recent[0][0] > 10.0:
                self._recent.popleft()
            return {
                "lanes": self.lanes,
                "lanes_busy": sum(s is not None for s in self.lane_of),
                "sessions_waiting": len(self.waiting),
                "frames_queued": sum(len(s.inbox) for s in self.lane_of if s is not None),
                "frames_total": self.frames_total,
                "steps_total": self.steps_total,
                "frames_per_s_10s": round(len(self._recent) / 10.0, 3),
                "mean_step_ms": round(1e3 * self.step_seconds / self.steps_total, 3) if self.steps_total else None,
                "dropped_queue_total": self.dropped_total["queue"],
                "dropped_rate_total": self.dropped_total["rate"],
                "errors_total": self.errors_total,
                "sessions_total": self.sessions_total,
                "sessions_refused_total": self.refused_total,
                "image_hw": list(self.image_hw) if self.image_hw else None,
            }


_MEMORY = "__memory__"


class _HostCopies:
    """One step's result tensors copied to the host without a host wait: CUDA tensors into pinned buffers by
    non-blocking copies on the current stream (ordered after the step, before the next one overwrites a replayed
    graph's outputs), an event after them; CPU tensors cloned (the next step may reuse their storage)."""

    def __init__(self, tensors: dict):
        import torch

        self.host, self.event = {}, None
        for name, value in tensors.items():
            if not isinstance(value, torch.Tensor):
                self.host[name] = value
            elif value.device.type == "cuda":
                self.host[name] = torch.empty(value.shape, dtype=value.dtype, pin_memory=True)
                self.host[name].copy_(value, non_blocking=True)
                self.event = self.event or torch.cuda.Event()
            else:
                self.host[name] = value.clone()
        if self.event is not None:
            self.event.record()

    def wait(self) -> dict:
        if self.event is not None:
            self.event.synchronize()
        return self.host


def _memory_lists(memory) -> list[list[int]]:
    """Per lane, the frames a lane's memory holds: ``memory()``'s lists as they are, or its ``[B, slots]`` slot
    frames (-1 for an empty slot) as sorted lists."""
    if isinstance(memory, list):
        return memory
    return [sorted(int(f) for f in row if f >= 0) for row in memory.tolist()]
