"""The Python client of ``fvkv serve``: one :class:`Session` per stream, over a WebSocket (blocking calls)."""

from __future__ import annotations

import dataclasses
import json
from collections import deque
from collections.abc import Iterable, Iterator

import numpy as np

from fvkv.serve import protocol

#: The maps a result may carry (decoded to float32 arrays).
MAP_OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf")


class ServeError(RuntimeError):
    """An ``error`` message from the server: ``code`` (``"bad_frame"``, ``"busy"``, ...) and its ``seq`` (or None)."""

    def __init__(self, code: str, message: str, seq=None):
        super().__init__(f"{code}: {message}")
        self.code, self.seq = code, seq


@dataclasses.dataclass
class FrameResult:
    """One frame's result.

    Attributes
    ----------
    seq : int
        The number the frame was sent with.
    frame : int
        Its index in the session's stream (frames dropped before they ran are not counted).
    pose_enc : ndarray float32 [9]
    depth, depth_conf : ndarray float32 [H, W] (absent outputs are None)
    memory : list of int
        Stream indices of the frames the session's memory holds after this frame.
    dropped : dict
        ``{"queue": n, "rate": m}``: the session's frames dropped so far (drop-oldest; over the rate limit).
    server_ms : float
        From the frame's arrival to its result (queueing and the step).
    """

    seq: int
    frame: int
    pose_enc: np.ndarray | None
    depth: np.ndarray | None
    depth_conf: np.ndarray | None
    memory: list
    dropped: dict
    server_ms: float
    world_points: np.ndarray | None = None
    world_points_conf: np.ndarray | None = None

    def as_stream_output(self) -> dict:
        """The result as ``stream()`` yields it: torch tensors with a batch dimension of 1, plus ``frame``."""
        import torch

        out = {"frame": self.frame}
        for name in ("pose_enc", *MAP_OUTPUTS):
            value = getattr(self, name)
            if value is not None:
                out[name] = torch.from_numpy(np.asarray(value, dtype=np.float32))[None]
        return out


class Client:
    """Where a server listens, and its token.

    Parameters
    ----------
    url : str
        ``ws://host:port`` (what ``fvkv serve`` prints).
    token : str, optional
        Sent as ``Authorization: Bearer TOKEN``.
    timeout : float
        Seconds to wait for the server at connect and for each reply.
    """

    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0):
        if not isinstance(url, str) or not url.startswith(("ws://", "wss://")):
            raise ValueError(f"url must be ws://HOST:PORT or wss://HOST:PORT, got {url!r}")
        self.url, self.token, self.timeout = url.rstrip("/"), token, timeout

    def _headers(self) -> dict:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def session(self, *, depth: str = "f16") -> Session:
        """Open a session (waits while the server queues it); raises :class:`ServeError` if refused.

        ``depth``: how depth and confidence maps travel (``"f16"``, ``"f32"`` lossless, ``"png16"``).
        """
        from websockets.sync.client import connect

        if depth not in protocol.DEPTH_ENCODINGS:
            raise ValueError(f"depth must be one of {protocol.DEPTH_ENCODINGS}, got {depth!r}")
        ws = connect(
            self.url + "/v1/stream", additional_headers=self._headers(), open_timeout=self.timeout, max_size=None
        )
        from websockets.exceptions import ConnectionClosed

        session = Session(ws, self.timeout)
        try:
            try:
                ws.send(json.dumps({"type": "open", "depth": depth}))
            except ConnectionClosed:
                pass  # refused before the open message (a wrong token): the server's error is read below
            session._wait_ready()
        except BaseException:
            session._abort()
            raise
        return session

    def _http(self, path: str) -> bytes:
        import urllib.request

        http = "http" + self.url[2:]
        request = urllib.request.Request(http + path, headers=self._headers())
        with urllib.request.urlopen(request, timeout=self.timeout) as response:
            return response.read()

    def health(self) -> dict:
        """The server's ``/health``."""
        return json.loads(self._http("/health"))

    def metrics(self) -> str:
        """The server's ``/metrics`` (Prometheus text)."""
        return self._http("/metrics").decode()


class Session:
    """A stream on the server: :meth:`send` frames, :meth:`receive` results, :meth:`close` (or ``with``).

    Attributes
    ----------
    info : dict
        The server's ``ready`` message (lane, limits, the lanes' frame size once known).
    errors : list of ServeError
        Errors about single frames seen while waiting for results (:meth:`receive` raises them when
        ``raise_errors``).
    """

    def __init__(self, ws, timeout: float):
        self.ws, self.timeout = ws, timeout
        self.info: dict = {}
        self.errors: list[ServeError] = []
        self.summary: dict | None = None
        self._seq = 0

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc) -> None:
        if exc[0] is None:
            self.close()
        else:
            self._abort()

    def _next(self, timeout=None):
        from websockets.exceptions import ConnectionClosed

        try:
            return self.ws.recv(timeout=self.timeout if timeout is None else timeout)
        except TimeoutError:
            raise TimeoutError(f"no message from the server within {self.timeout} s") from None
        except ConnectionClosed as err:
            raise ServeError("closed", f"the server closed the session ({err})") from None

    def _wait_ready(self) -> None:
        while True:
            message = self._next()
            if isinstance(message, bytes):
                raise ServeError("protocol", "binary message before the session was ready")
            control = json.loads(message)
            if control["type"] == "ready":
                self.info = control
                return
            if control["type"] == "error":
                raise ServeError(control["code"], control["message"], control.get("seq"))

    def send(self, frame, seq: int | None = None) -> int:
        """Send one frame: JPEG/PNG bytes, or an array/tensor [3, H, W] (float32 in [0, 1], or uint8). Returns
        its ``seq`` (numbered from 0 unless given)."""
        seq = self._seq if seq is None else seq
        self._seq = seq + 1
        self.ws.send(protocol.encode_frame(frame, seq))
        return seq

    def send_bytes(self, message: bytes) -> None:
        """Send a binary message as is (for tests of the server's checks)."""
        self.ws.send(message)

    def receive(self, *, raise_errors: bool = True, timeout: float | None = None) -> FrameResult:
        """The next result; an ``error`` message about a frame raises :class:`ServeError` (or is kept in
        :attr:`errors` when ``raise_errors`` is False)."""
        while True:
            message = self._next(timeout)
            if isinstance(message, bytes):
                header, maps = protocol.decode_result(message, MAP_OUTPUTS)
                pose = header.get("pose_enc")
                return FrameResult(
                    seq=header["seq"],
                    frame=header["frame"],
                    pose_enc=None if pose is None else np.asarray(pose, dtype=np.float32),
                    memory=header["memory"],
                    dropped=header["dropped"],
                    server_ms=header["server_ms"],
                    **{name: maps.get(name) for name in MAP_OUTPUTS},
                )
            control = json.loads(message)
            if control["type"] == "error":
                error = ServeError(control["code"], control["message"], control.get("seq"))
                if raise_errors:
                    raise error
                self.errors.append(error)
            elif control["type"] == "closed":
                self.summary = control
                raise ServeError("closed", "the session is closed")

    def stream(self, frames: Iterable, *, window: int | None = None) -> Iterator[FrameResult]:
        """Send ``frames`` and yield their results, keeping up to ``window`` frames in flight.

        The default window is the server's per-session queue (``info["queue_frames"]``), which the server never
        overflows: no frame is dropped for the queue (the rate limit still applies).
        """
        window = window or int(self.info.get("queue_frames", 1))
        in_flight: deque[int] = deque()
        for frame in frames:
            if len(in_flight) >= window:
                yield self._result_for(in_flight)
            in_flight.append(self.send(frame))
        while in_flight:
            yield self._result_for(in_flight)

    def _result_for(self, in_flight: deque) -> FrameResult:
        result = self.receive()
        while in_flight and in_flight[0] != result.seq:
            in_flight.popleft()  # dropped by the server (its count is in result.dropped)
        if in_flight:
            in_flight.popleft()
        return result

    def close(self) -> dict:
        """Close cleanly: the frames already sent still run and their results are read (kept in
        :attr:`pending`); returns the server's summary (``frames``, ``dropped``)."""
        self.pending: list[FrameResult] = []
        if self.summary is not None:
            return self.summary
        try:
            self.ws.send(json.dumps({"type": "close"}))
            while self.summary is None:
                try:
                    self.pending.append(self.receive(raise_errors=False))
                except ServeError as err:
                    if err.code == "closed":
                        break
                    raise
        finally:
            self.ws.close()
        return self.summary or {}

    def _abort(self) -> None:
        """Drop the connection without a clean close (the server frees the lane)."""
        self.ws.close()
