"""The serve worker one step behind (:class:`fvkv.serve.sessions.LaneSessions`): step i + 1 is queued before step
i's results are delivered, so a session may have two frames in flight. These pin down what that must not change:
each session's messages in its frame order with ``drained`` last, a freed lane handed to a waiting session that
joins with a restart (and equals its solo run), errors after the result before them, failures after the good step
before them, and a stop with a step in flight.

Fake ``step``/``memory`` callables make the timing deterministic (a step can be held at a gate while the test
closes or feeds a session); the real lane step on tests.fake_streamvggt checks the outputs. All on the CPU.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

pytest.importorskip("starlette", reason="fvkv[serve] is not installed (starlette)")
pytest.importorskip("uvicorn", reason="fvkv[serve] is not installed (uvicorn)")

from fvkv.serve import sessions as sessions_module  # noqa: E402
from fvkv.serve.sessions import LaneSessions  # noqa: E402
from tests.test_serve import OPTIONS, TOL, _model, _solo, _source  # noqa: E402

WAIT = 30.0  # seconds a test waits for the worker before it fails (never reached when the worker is right)


def _frame(value: float, hw=(2, 2)) -> np.ndarray:
    return np.full((3, *hw), float(value), np.float32)


class FakeStep:
    """A lane step whose lane ``b`` outputs the value of its frame (``nan`` for a lane without one) in one reused
    buffer, with a reused ``[B, 1]`` slot-frame tensor (as a replayed graph's outputs are); each call index in
    ``gates`` waits in the step until :meth:`release` (the worker is then inside a step, one step behind)."""

    def __init__(self, lanes: int, gates=(), fail_at: int | None = None):
        self.calls: list[tuple[list, list, list]] = []
        self.out = torch.zeros(lanes, 1)
        self.slots = torch.full((lanes, 1), -1, dtype=torch.long)
        self.fail_at = fail_at
        self._gates = {index: (threading.Event(), threading.Event()) for index in gates}

    def __call__(self, tensors, joining, hold):
        index = len(self.calls)
        values = [None if t is None else float(t[0, 0, 0]) for t in tensors]
        self.calls.append((values, list(joining), list(hold)))
        if index in self._gates:
            entered, release = self._gates[index]
            entered.set()
            assert release.wait(WAIT)
        if index == self.fail_at:
            raise RuntimeError("device fell over")
        for lane, value in enumerate(values):
            self.out[lane] = float("nan") if value is None else value
            self.slots[lane] = -1 if value is None else int(value)
        return {"depth": self.out}

    def memory(self):
        return self.slots

    def entered(self, index: int) -> bool:
        """Wait until the step of call ``index`` is at its gate."""
        return self._gates[index][0].wait(WAIT)

    def release(self, index: int) -> None:
        self._gates[index][1].set()


class Log:
    """Every message each session gets, in order: ``(name, kind, seq or payload)``; ``wait_for`` blocks until one
    comes (the worker delivers from its own thread)."""

    def __init__(self):
        self.events: list[tuple] = []
        self.results: dict[str, list[dict]] = {}
        self._cond = threading.Condition()

    def deliver(self, name: str):
        def deliver(kind, payload):
            with self._cond:
                if kind == "result":
                    self.results.setdefault(name, []).append(payload)
                    payload = payload["seq"]
                self.events.append((name, kind, payload))
                self._cond.notify_all()

        return deliver

    def of(self, name: str) -> list[tuple]:
        return [e[1:] for e in self.events if e[0] == name]

    def wait_for(self, event: tuple) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: event in self.events, WAIT), f"{event} never came: {self.events}"


def _lanes(step, lanes=1, outputs=("depth",), memory=None, queue_frames=8) -> LaneSessions:
    return LaneSessions(step, memory or step.memory, lanes=lanes, outputs=outputs, max_waiting=4,
                        queue_frames=queue_frames, max_fps=None)  # fmt: skip


@pytest.fixture
def thread_errors(monkeypatch):
    """Exceptions that escape any thread (the worker's) during the test."""
    errors = []
    monkeypatch.setattr(threading, "excepthook", lambda args: errors.append(repr(args.exc_value)))
    return errors


@pytest.mark.parametrize("drain", [True, False])
def test_a_session_closed_with_two_frames_in_flight_gets_both_results_before_drained(drain, thread_errors):
    """Closed while its frame 1 is in the step and frame 0's result is not yet delivered: its lane is freed only
    after the last result (was: at frame 0's delivery, so ``drained`` came before frame 1's result, which the
    server then never sent). The waiting session gets the lane after that and joins it with a restart."""
    step = FakeStep(lanes=1, gates=(1,))
    lanes, log = _lanes(step), Log()
    a, _ = lanes.open(log.deliver("a"))
    b, position = lanes.open(log.deliver("b"))
    assert position == 1
    for seq in range(3 if not drain else 2):
        lanes.submit(a, seq, _frame(seq))
    lanes.start()
    try:
        assert step.entered(1)  # frame 1 in the step, frame 0 behind it
        lanes.close(a, drain=drain)  # without drain, its frame 2 (still queued) is dropped
        assert a.lane == 0 and a.in_flight == 2  # two frames in flight: the lane stays
        lanes.submit(b, 0, _frame(5))
        step.release(1)
        log.wait_for(("b", "result", 0))
    finally:
        lanes.stop()
    assert log.of("a") == [("result", 0), ("result", 1), ("drained", None)]
    assert log.events.index(("a", "result", 1)) < log.events.index(("b", "ready", 0))
    assert [r["frame"] for r in log.results["a"]] == [0, 1] and a.in_flight == 0 and a.lane is None
    assert [v for v, _, _ in step.calls] == [[0.0], [1.0], [5.0]]  # frame 2 of a never ran
    assert step.calls[2][1] == [True]  # b's first frame restarts the lane
    assert log.results["b"][0]["frame"] == 0 and log.results["b"][0]["memory"] == [5]
    assert lanes.frames_total == 3 and lanes.steps_total == 3 and not thread_errors


@pytest.mark.parametrize("drain", [True, False])
def test_a_waiting_session_that_takes_a_lane_freed_one_step_behind_equals_its_solo_run(drain):
    """The real lane step (tests.fake_streamvggt, two lanes): session a closes with frames in flight, b waits and
    takes a's lane, c runs on beside them throughout; every session's results equal its solo run."""
    from fvkv.serve.build import SERVE_OUTPUTS, lane_runtime

    run, memory, _ = lane_runtime(_model(), lanes=2, **OPTIONS)
    gate = FakeStep(lanes=2, gates=(1,))

    def step(tensors, joining, hold):  # the real step, held at the gate (after it ran) at its second call
        result = run(tensors, joining, hold)
        gate(tensors, joining, hold)
        return result

    lanes = LaneSessions(step, memory, lanes=2, outputs=SERVE_OUTPUTS, max_waiting=4, queue_frames=8, max_fps=None)
    sources = {"a": _source(3, 10), "b": _source(4, 11), "c": _source(6, 12)}
    log, sessions = Log(), {}
    for name in ("a", "c", "b"):  # a takes lane 0, c lane 1, b waits
        sessions[name], _ = lanes.open(log.deliver(name))
    for name, frames in sources.items():
        for seq, frame in enumerate(frames):
            lanes.submit(sessions[name], seq, frame.numpy())
    if drain:
        lanes.close(sessions["a"], drain=True)  # a's frames all run; it leaves while its last is in flight
    lanes.start()
    try:
        if not drain:
            assert gate.entered(1)
            lanes.close(sessions["a"], drain=False)  # frames 0 and 1 in flight, frame 2 dropped
        gate.release(1)
        log.wait_for(("b", "result", 3))
        log.wait_for(("c", "result", 5))
    finally:
        lanes.stop()
    ran = {"a": 3 if drain else 2, "b": 4, "c": 6}
    assert log.of("a")[-1] == ("drained", None) and len(log.of("a")) == ran["a"] + 1
    for name, frames in sources.items():
        results = log.results[name]
        assert [r["seq"] for r in results] == [r["frame"] for r in results] == list(range(ran[name]))
        solo = _solo(frames[: ran[name]])
        for t, ((want, ids), got) in enumerate(zip(solo, results, strict=True)):
            assert got["memory"] == ids, f"{name} frame {t}: memory {got['memory']} != solo {ids}"
            for key in SERVE_OUTPUTS:
                torch.testing.assert_close(torch.from_numpy(got["outputs"][key]), want[key][0], **TOL)
    assert {s.in_flight for s in sessions.values()} == {0}
    assert lanes.frames_total == sum(ran.values())


def test_frames_that_arrive_before_the_step_before_is_delivered_come_back_in_order():
    """Frames of two sessions sent while a step runs and its results are undelivered: each session's results in
    its frame order with its own step's row and memory, frame counters from 0, in_flight back to 0, and the
    metrics count every step and frame once."""
    step = FakeStep(lanes=2, gates=(0,))
    lanes, log = _lanes(step, lanes=2), Log()
    a, _ = lanes.open(log.deliver("a"))
    b, _ = lanes.open(log.deliver("b"))
    lanes.submit(a, 0, _frame(10))
    lanes.start()
    try:
        assert step.entered(0)
        for seq in (1, 2):
            lanes.submit(a, seq, _frame(10 + seq))
        for seq in (0, 1):
            lanes.submit(b, seq, _frame(20 + seq))
        assert a.in_flight == 1 and not log.events
        step.release(0)
        log.wait_for(("a", "result", 2))
        log.wait_for(("b", "result", 1))
    finally:
        lanes.stop()
    assert [v for v, _, _ in step.calls] == [[10.0, None], [11.0, 20.0], [12.0, 21.0]]
    assert [j for _, j, _ in step.calls] == [[True, False], [False, True], [False, False]]
    assert [h for _, _, h in step.calls] == [[False, True], [False, False], [False, False]]
    for name, values in (("a", [10.0, 11.0, 12.0]), ("b", [20.0, 21.0])):
        results = log.results[name]
        assert [r["seq"] for r in results] == [r["frame"] for r in results] == list(range(len(values)))
        assert [float(r["outputs"]["depth"][0]) for r in results] == values  # not a later step's row
        assert [r["memory"] for r in results] == [[int(v)] for v in values]
    assert a.in_flight == b.in_flight == 0 and a.frames == 3 and b.frames == 2
    stats = lanes.snapshot()
    assert stats["steps_total"] == 3 and stats["frames_total"] == 5 and stats["errors_total"] == 0


def test_drop_oldest_while_a_step_runs_keeps_the_newest_frames_and_their_order():
    """Frames that overflow the inbox while step 0 runs: the oldest are dropped (counted in every later result),
    the newest run in order, and the frame counter counts only frames that ran."""
    step = FakeStep(lanes=1, gates=(0,))
    lanes, log = _lanes(step, queue_frames=2), Log()
    a, _ = lanes.open(log.deliver("a"))
    lanes.submit(a, 0, _frame(0))
    lanes.start()
    try:
        assert step.entered(0)
        for seq in range(1, 5):
            lanes.submit(a, seq, _frame(seq))
        step.release(0)
        log.wait_for(("a", "result", 4))
    finally:
        lanes.stop()
    results = log.results["a"]
    assert [r["seq"] for r in results] == [0, 3, 4] and [r["frame"] for r in results] == [0, 1, 2]
    assert [r["dropped"] for r in results[1:]] == [{"queue": 2, "rate": 0}] * 2
    assert [v for v, _, _ in step.calls] == [[0.0], [3.0], [4.0]] and a.in_flight == 0


def test_a_step_that_fails_right_after_a_good_one_delivers_the_good_results_first():
    """Step 1 raises while step 0's results are undelivered: both sessions get step 0's result, then their fatal
    for step 1; a session closed (drain) before that is freed by the failure and its lane goes to the waiting
    session, whose first frame restarts it."""
    step = FakeStep(lanes=2, fail_at=1)
    lanes, log = _lanes(step, lanes=2), Log()
    a, _ = lanes.open(log.deliver("a"))
    b, _ = lanes.open(log.deliver("b"))
    c, position = lanes.open(log.deliver("c"))
    assert position == 1
    for seq in (0, 1):
        lanes.submit(a, seq, _frame(seq))
        lanes.submit(b, seq, _frame(10 + seq))
    lanes.submit(c, 0, _frame(30))
    lanes.close(a, drain=True)
    lanes.start()
    try:
        log.wait_for(("c", "result", 0))
    finally:
        lanes.stop()
    fatal = ("fatal", ("step_failed", "the lane step failed: device fell over", 1))
    assert log.of("a") == [("result", 0), fatal, ("drained", None)]
    assert log.of("b") == [("result", 0), fatal]
    assert log.of("c") == [("ready", 0), ("result", 0)]
    assert step.calls[2] == ([30.0, None], [True, False], [False, True])
    assert a.in_flight == b.in_flight == c.in_flight == 0
    assert lanes.errors_total == 2 and lanes.steps_total == 2 and lanes.frames_total == 3


def test_an_asynchronous_failure_of_two_steps_in_flight_frees_the_lane_of_the_session_it_closed(monkeypatch):
    """A device error seen at read-back (CUDA reports it at the event, for every step in flight): the session is
    closed on its first ``fatal`` (what the server does) while its next step is still in flight; that step's
    failure must free the lane (was: nothing did, the lane stayed busy and the waiting session waited forever)."""

    class FailingCopies(sessions_module._HostCopies):
        def wait(self):
            host = super().wait()
            if float(host["depth"][0, 0]) in (1.0, 2.0):
                raise RuntimeError("CUDA error: an illegal memory access was encountered")
            return host

    monkeypatch.setattr(sessions_module, "_HostCopies", FailingCopies)
    step = FakeStep(lanes=1)
    lanes, log = _lanes(step), Log()
    record = log.deliver("a")

    def deliver(kind, payload):  # the server's sender: on the first fatal it closes the session and ends
        record(kind, payload)
        if kind == "fatal" and not a.closing:
            lanes.close(a, drain=False)

    a, _ = lanes.open(deliver)
    b, _ = lanes.open(log.deliver("b"))
    for seq in range(3):
        lanes.submit(a, seq, _frame(seq))
    lanes.submit(b, 0, _frame(7))
    lanes.start()
    try:
        log.wait_for(("b", "result", 0))
    finally:
        lanes.stop()
    kinds = [kind for kind, _ in log.of("a")]
    assert kinds[:2] == ["result", "fatal"] and kinds[-1] == "drained"
    assert a.in_flight == 0 and b.lane == 0 and step.calls[-1][1] == [True]


def test_a_frame_of_another_size_is_answered_after_the_result_before_it():
    """One step behind, the size check of step i + 1 runs before step i is delivered: its error must still come
    after the session's previous result (was: before it), and a frame counter that skips nothing."""
    step = FakeStep(lanes=1)
    lanes, log = _lanes(step), Log()
    a, _ = lanes.open(log.deliver("a"))
    lanes.submit(a, 0, _frame(0))
    lanes.submit(a, 1, _frame(1, hw=(4, 4)))
    lanes.submit(a, 2, _frame(2))
    lanes.start()
    try:
        log.wait_for(("a", "result", 2))
    finally:
        lanes.stop()
    message = "frame of 4x4 pixels, the lanes run 2x2: every session's frames must have the server's size"
    assert log.of("a") == [("result", 0), ("error", ("frame_size", message, 1)), ("result", 2)]
    assert [r["frame"] for r in log.results["a"]] == [0, 1] and a.in_flight == 0
    assert lanes.errors_total == 1 and lanes.steps_total == 2


def test_frames_of_two_sizes_at_the_first_step_refuse_the_second_and_the_worker_goes_on(thread_errors):
    """At the first step the lanes' size is not set yet: the first frame taken sets it (was: the error message
    read the unset size, a TypeError that killed the worker thread)."""
    step = FakeStep(lanes=2)
    lanes, log = _lanes(step, lanes=2), Log()
    a, _ = lanes.open(log.deliver("a"))
    b, _ = lanes.open(log.deliver("b"))
    lanes.submit(a, 0, _frame(1, hw=(2, 4)))
    lanes.submit(b, 0, _frame(2, hw=(4, 4)))
    lanes.submit(b, 1, _frame(3, hw=(2, 4)))
    lanes.start()
    try:
        log.wait_for(("b", "result", 1))
    finally:
        lanes.stop()
    message = "frame of 4x4 pixels, the lanes run 4x2: every session's frames must have the server's size"
    assert log.of("a") == [("result", 0)]
    assert log.of("b") == [("error", ("frame_size", message, 0)), ("result", 1)]
    assert log.results["b"][0]["frame"] == 0 and step.calls[1][1] == [False, True]  # b joins with its frame 1
    assert lanes.snapshot()["image_hw"] == [2, 4] and not thread_errors


def test_a_closing_session_whose_last_frame_is_of_another_size_drains_and_frees_its_lane():
    """A session closed (drain) with a wrong-size frame last in its inbox: the refusal answers that frame, then
    ``drained``, and the lane goes to the waiting session (was: no one freed it, the lane stayed busy)."""
    step = FakeStep(lanes=1)
    lanes, log = _lanes(step), Log()
    a, _ = lanes.open(log.deliver("a"))
    b, _ = lanes.open(log.deliver("b"))
    lanes.submit(a, 0, _frame(0))
    lanes.start()
    try:
        log.wait_for(("a", "result", 0))
        with lanes._cond:  # both at once: the worker sees the frame only after the close
            lanes.submit(a, 1, _frame(1, hw=(4, 4)))
            lanes.close(a, drain=True)
        lanes.submit(b, 0, _frame(5))
        log.wait_for(("b", "result", 0))
    finally:
        lanes.stop()
    assert [kind for kind, _ in log.of("a")] == ["result", "error", "drained"]
    assert a.lane is None and a.in_flight == 0 and b.lane == 0
    assert lanes.snapshot()["lanes_busy"] == 1


def test_stop_with_a_step_in_flight_answers_it_and_returns(thread_errors):
    """``stop()`` while step 1 runs and step 0 is undelivered: the worker finishes the step, delivers both and
    ends (no hang, nothing raised in its thread, in_flight back to 0)."""
    step = FakeStep(lanes=1, gates=(1,))
    lanes, log = _lanes(step), Log()
    a, _ = lanes.open(log.deliver("a"))
    for seq in range(3):
        lanes.submit(a, seq, _frame(seq))
    lanes.start()
    assert step.entered(1)
    stopper = threading.Thread(target=lanes.stop)
    stopper.start()
    step.release(1)
    stopper.join(WAIT)
    assert not stopper.is_alive() and not lanes._thread.is_alive()
    assert log.of("a") == [("result", 0), ("result", 1)]  # frame 2 was never taken
    assert a.in_flight == 0 and [f.seq for f in a.inbox] == [2] and not thread_errors


def test_a_server_stopped_with_a_step_in_flight_stops_without_an_error_in_the_worker(thread_errors):
    """The server's event loop closes before the worker's last deliveries (uvicorn stops first; step 1 still runs
    and step 0 is undelivered): they must not raise in the worker thread (was: ``RuntimeError: Event loop is
    closed``, the thread died)."""
    import time

    from fvkv.serve import Client, ServeOptions
    from fvkv.serve.server import Server

    step = FakeStep(lanes=1, gates=(0, 1))
    lanes = _lanes(step)
    server = Server(lanes, ServeOptions(port=0), lambda image: image)
    session = Client(server.start(), timeout=WAIT).session(depth="f32")
    session.send(_frame(0, hw=(4, 4)))
    session.send(_frame(1, hw=(4, 4)))
    assert step.entered(0)
    deadline = time.monotonic() + WAIT
    while lanes.snapshot()["frames_queued"] < 1:  # frame 1 waits: step 1 is queued before step 0 is delivered
        assert time.monotonic() < deadline
        time.sleep(0.01)
    step.release(0)
    assert step.entered(1)
    released = threading.Timer(0.5, step.release, args=(1,))  # the step ends after the server's loop has closed
    released.start()
    server.stop()
    released.join()
    assert not lanes._thread.is_alive() and not thread_errors
    assert lanes.steps_total == 2  # both steps were read back (their messages had nowhere to go)
    session._abort()


def test_a_client_that_sends_and_closes_at_once_gets_every_result_and_metrics_count_them():
    """Through the real server and lane step: frames sent back to back and a clean close right after, so frames
    are in flight one step behind when the close arrives; the close still returns every result (equal to the
    solo run) and a summary counting them; ``/metrics`` and the snapshot count each frame and step once."""
    from fvkv.serve import Client
    from tests.test_serve import TOKEN, _assert_equal_to_solo, _server

    frames = _source(6, 13)
    with _server(lanes=2, queue_frames=8) as server:
        client = Client(server.url, token=TOKEN, timeout=WAIT)
        session = client.session(depth="f32")
        for frame in frames:
            session.send(frame)
        summary = session.close()
        text = client.metrics()
        stats = server.sessions.snapshot()
    assert summary == {"type": "closed", "frames": 6, "dropped": {"queue": 0, "rate": 0}}
    _assert_equal_to_solo(frames, session.pending)
    assert "fvkv_frames_total 6" in text and "fvkv_errors_total 0" in text
    assert stats["steps_total"] == stats["frames_total"] == 6 and stats["lanes_busy"] == 0
