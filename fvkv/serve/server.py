"""The ``fvkv serve`` server: a Starlette app on uvicorn in front of one :class:`~fvkv.serve.sessions.LaneSessions`.

Routes: ``/v1/stream`` (WebSocket, one session per connection; the protocol is docs/serve.md), ``/health`` (JSON)
and ``/metrics`` (Prometheus text). The server binds the loopback address by default; any other address needs a
token (``Authorization: Bearer TOKEN`` on every request but ``/health``), and a token given on loopback is
required there too. Every malformed message is answered with an ``error`` message to its own session, which goes
on; only a wrong token, a refused session, a timeout or a message past the WebSocket size limit ends one.
"""

from __future__ import annotations

import asyncio
import dataclasses
import hmac
import ipaddress
import json
import socket
import threading
from collections.abc import Callable

import numpy as np

from fvkv._validate import integer
from fvkv.serve import protocol
from fvkv.serve.protocol import ProtocolError
from fvkv.serve.sessions import LaneSessions, LanesFull

#: WebSocket close codes the server uses (4000-4999: application codes).
CLOSE_UNAUTHORIZED, CLOSE_BUSY, CLOSE_TIMEOUT, CLOSE_PROTOCOL, CLOSE_FAILED = 4401, 4429, 4408, 4400, 4500


@dataclasses.dataclass(frozen=True)
class ServeOptions:
    """The limits and address of a server (the ``fvkv serve`` flags).

    Attributes
    ----------
    host, port : str, int
        Where to listen (port 0: a free port, see :attr:`Server.url`).
    token : str or None
        Required from every client when set; must be set for a host other than loopback.
    max_waiting : int
        Sessions that may wait for a lane; one more is refused.
    queue_frames : int
        Frames a session's inbox holds before the oldest is dropped.
    max_fps : float or None
        Frames per second a session may send; more are dropped and counted.
    max_frame_bytes : int
        Largest frame message accepted (a larger one is answered with ``frame_too_large``; past twice this the
        WebSocket layer closes the connection).
    max_pixels : int
        Largest H * W of a frame, checked before an image is decoded.
    session_timeout_s, wait_timeout_s : float
        A session that sends nothing this long is closed; one that waits this long for a lane is refused.
    """

    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    max_waiting: int = 8
    queue_frames: int = 2
    max_fps: float | None = 60.0
    max_frame_bytes: int = 8 * 1024 * 1024
    max_pixels: int = 4096 * 4096
    session_timeout_s: float = 60.0
    wait_timeout_s: float = 60.0

    def __post_init__(self):
        if not is_loopback(self.host) and not self.token:
            raise ValueError(
                f"host {self.host!r} is not a loopback address: a token is required (--token, or FVKV_SERVE_TOKEN)"
            )
        for name in ("max_waiting", "queue_frames", "max_frame_bytes", "max_pixels"):
            value = getattr(self, name)
            low = 0 if name == "max_waiting" else 1
            integer(name, value, minimum=low)
        if self.max_fps is not None and not self.max_fps > 0:
            raise ValueError(f"max_fps must be > 0 or None, got {self.max_fps!r}")
        for name in ("session_timeout_s", "wait_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")


def is_loopback(host: str) -> bool:
    """Whether ``host`` names the loopback interface (``localhost``, 127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _authorized(headers, token: str | None) -> bool:
    if not token:
        return True
    given = headers.get("authorization", "")
    scheme, _, value = given.partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(value.strip().encode(), token.encode())


def _prometheus(stats: dict, memory: dict) -> str:
    lines = []

    def metric(name, value, help_text, kind="gauge", labels=""):
        if value is None:
            return
        lines.extend([f"# HELP fvkv_{name} {help_text}", f"# TYPE fvkv_{name} {kind}", f"fvkv_{name}{labels} {value}"])

    metric("lanes", stats["lanes"], "Lanes of the batched step.")
    metric("lanes_busy", stats["lanes_busy"], "Lanes held by a session.")
    metric("sessions_waiting", stats["sessions_waiting"], "Sessions queued for a lane.")
    metric("frames_queued", stats["frames_queued"], "Frames waiting in the sessions' inboxes.")
    metric("frames_total", stats["frames_total"], "Frames run.", "counter")
    metric("frames_per_second", stats["frames_per_s_10s"], "Frames run per second over the last 10 s.")
    metric("step_ms_mean", stats["mean_step_ms"], "Mean batched step time (ms).")
    lines.append("# HELP fvkv_dropped_frames_total Frames dropped (queue: drop-oldest; rate: over max_fps).")
    lines.append("# TYPE fvkv_dropped_frames_total counter")
    lines.append(f'fvkv_dropped_frames_total{{reason="queue"}} {stats["dropped_queue_total"]}')
    lines.append(f'fvkv_dropped_frames_total{{reason="rate"}} {stats["dropped_rate_total"]}')
    metric("errors_total", stats["errors_total"], "Error messages sent to sessions.", "counter")
    metric("sessions_total", stats["sessions_total"], "Sessions opened.", "counter")
    metric(
        "sessions_refused_total", stats["sessions_refused_total"], "Sessions refused (lanes and queue full).", "counter"
    )
    for name, value in memory.items():
        metric(name, value, f"Memory: {name.replace('_', ' ')}.")
    return "\n".join(lines) + "\n"


class Server:
    """The ASGI app and its uvicorn server around ``sessions``.

    Parameters
    ----------
    sessions : LaneSessions
        Started and stopped with the server.
    options : ServeOptions
    prepare : callable
        ``prepare(float32 [3, H, W]) -> float32 [3, H', W']``: what a decoded frame goes through before its lane
        (the model's frame size rules); a ``ValueError`` it raises is answered to that session.
    memory_bytes : callable, optional
        ``() -> {name: bytes}`` for ``/metrics`` (cache, process, GPU).
    """

    def __init__(self, sessions: LaneSessions, options: ServeOptions, prepare: Callable, memory_bytes=None):
        self.sessions, self.options, self.prepare = sessions, options, prepare
        self.memory_bytes = memory_bytes or (lambda: {})
        self.app = self._build_app()
        self._uvicorn = None
        self._thread: threading.Thread | None = None
        self._socket: socket.socket | None = None

    # ------------------------------------------------------------------ app
    def _build_app(self):
        from starlette.applications import Starlette
        from starlette.responses import JSONResponse, PlainTextResponse
        from starlette.routing import Route, WebSocketRoute

        async def health(request):
            stats = self.sessions.snapshot()
            status = "failing" if self.sessions.failure else "ok"
            keys = ("lanes", "lanes_busy", "sessions_waiting")
            return JSONResponse({"status": status, **{k: stats[k] for k in keys}})

        async def metrics(request):
            if not _authorized(request.headers, self.options.token):
                return PlainTextResponse("unauthorized: send Authorization: Bearer TOKEN\n", status_code=401)
            return PlainTextResponse(_prometheus(self.sessions.snapshot(), self.memory_bytes()))

        routes = [
            Route("/health", health),
            Route("/metrics", metrics),
            WebSocketRoute("/v1/stream", self._session),
        ]
        return Starlette(routes=routes)

    async def _session(self, ws) -> None:
        await ws.accept()
        if not _authorized(ws.headers, self.options.token):
            await _send_error(ws, "unauthorized", "missing or wrong token (send Authorization: Bearer TOKEN)")
            await ws.close(CLOSE_UNAUTHORIZED)
            return
        try:
            first = await asyncio.wait_for(ws.receive(), self.options.session_timeout_s)
        except asyncio.TimeoutError:
            await _send_error(ws, "timeout", "no open message")
            await ws.close(CLOSE_TIMEOUT)
            return
        if first.get("type") == "websocket.disconnect":
            return
        try:
            opened = protocol.parse_control(first.get("text") or "")
            if opened["type"] != "open":
                raise ProtocolError("bad_open", 'the first message must be {"type": "open", ...}')
            encoding = opened.get("depth", "f16")
            if encoding not in protocol.DEPTH_ENCODINGS:
                raise ProtocolError("bad_open", f"depth must be one of {list(protocol.DEPTH_ENCODINGS)}")
        except ProtocolError as err:
            await _send_error(ws, err.code, str(err))
            await ws.close(CLOSE_PROTOCOL)
            return
        loop = asyncio.get_running_loop()
        outbox: asyncio.Queue = asyncio.Queue()

        def deliver(kind, payload):
            try:
                loop.call_soon_threadsafe(outbox.put_nowait, (kind, payload))
            except RuntimeError:
                # The event loop has closed (the server stopped while a step of this session was in flight):
                # nobody reads this session any more, and raising here would kill the lanes' worker thread.
                pass

        try:
            session, position = self.sessions.open(deliver)
        except LanesFull as err:
            await _send_error(ws, "busy", str(err))
            await ws.close(CLOSE_BUSY)
            return
        if position == 0:
            deliver("ready", session.lane)
        else:
            deliver("queued", position)
        sender = asyncio.create_task(self._send_loop(ws, session, outbox, encoding))
        try:
            await self._receive_loop(ws, session, sender)
        finally:
            if not session.closing:
                self.sessions.close(session, drain=False)
            if not sender.done():
                sender.cancel()
            await asyncio.gather(sender, return_exceptions=True)

    async def _receive_loop(self, ws, session, sender) -> None:
        options = self.options
        loop = asyncio.get_running_loop()
        ready_by = loop.time() + options.wait_timeout_s
        while not sender.done():
            timeout = options.session_timeout_s
            if session.lane is None:
                timeout = min(timeout, max(0.01, ready_by - loop.time()))
            receive = asyncio.ensure_future(ws.receive())
            done, _ = await asyncio.wait({receive, sender}, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
            if receive not in done:
                receive.cancel()
                if sender.done():
                    return
                waiting = session.lane is None
                self.sessions.close(session, drain=False)
                code, why = ("busy", "no lane came free in time") if waiting else ("timeout", "session idle too long")
                await _send_error(ws, code, why)
                await ws.close(CLOSE_BUSY if waiting else CLOSE_TIMEOUT)
                return
            message = receive.result()
            if message.get("type") == "websocket.disconnect":
                self.sessions.close(session, drain=False)  # a client that vanished: its lane is freed now
                return
            if message.get("bytes") is not None:
                await self._frame(ws, session, message["bytes"])
                continue
            try:
                control = protocol.parse_control(message.get("text") or "")
                if control["type"] != "close":
                    raise ProtocolError("bad_type", f"unknown message type {control['type']!r} (expected 'close')")
            except ProtocolError as err:
                self.sessions.errors_total += 1
                await _send_error(ws, err.code, str(err))
                continue
            self.sessions.close(session, drain=True)  # its queued frames still run; the sender then says "closed"
            await sender
            return

    async def _frame(self, ws, session, data: bytes) -> None:
        options = self.options
        seq = None
        try:
            if len(data) > options.max_frame_bytes:
                raise ProtocolError(
                    "frame_too_large", f"frame message of {len(data)} bytes exceeds {options.max_frame_bytes}"
                )
            header, payload = protocol.unpack(data)
            seq = header.get("seq")
            try:
                seq = integer('header field "seq"', seq)
            except TypeError as err:
                raise ProtocolError("bad_header", str(err)) from None
            loop = asyncio.get_running_loop()
            image = await loop.run_in_executor(None, self._decode, header, payload)
        except ProtocolError as err:
            self.sessions.errors_total += 1
            await _send_error(ws, err.code, str(err), seq)
            return
        self.sessions.submit(session, seq, image)

    def _decode(self, header, payload) -> np.ndarray:
        image = protocol.decode_frame(header, payload, self.options.max_pixels)
        try:
            return np.ascontiguousarray(self.prepare(image), dtype=np.float32)
        except ValueError as err:
            raise ProtocolError("bad_frame", " ".join(str(err).split())) from None

    async def _send_loop(self, ws, session, outbox: asyncio.Queue, encoding: str) -> None:
        loop = asyncio.get_running_loop()
        while True:
            kind, payload = await outbox.get()
            if kind == "result":
                message = await loop.run_in_executor(None, _encode_result, payload, encoding)
                await ws.send_bytes(message)
            elif kind == "ready":
                hw = self.sessions.image_hw
                await ws.send_text(
                    json.dumps(
                        {
                            "type": "ready",
                            "session": session.id,
                            "lane": payload,
                            "lanes": self.sessions.lanes,
                            "protocol": protocol.PROTOCOL_VERSION,
                            "image_hw": list(hw) if hw else None,
                            "queue_frames": self.options.queue_frames,
                            "max_fps": self.options.max_fps,
                            "max_frame_bytes": self.options.max_frame_bytes,
                            "outputs": list(self.sessions.outputs),
                        }  # fmt: skip
                    )
                )
            elif kind == "queued":
                await ws.send_text(json.dumps({"type": "queued", "position": payload}))
            elif kind in ("error", "fatal"):
                code, text, seq = payload
                await _send_error(ws, code, text, seq)
                if kind == "fatal":
                    self.sessions.close(session, drain=False)
                    await ws.close(CLOSE_FAILED)
                    return
            elif kind == "drained":
                summary = {"type": "closed", "frames": session.frames, "dropped": dict(session.dropped)}
                await ws.send_text(json.dumps(summary))
                await ws.close(1000)
                return

    # ------------------------------------------------------------------ running
    def _bind(self) -> socket.socket:
        host = self.options.host
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, self.options.port))
        sock.listen(128)
        sock.setblocking(False)
        return sock

    @property
    def url(self) -> str:
        """``ws://host:port`` of the listening socket (after :meth:`start` or inside :meth:`run`)."""
        host, port = self._socket.getsockname()[:2]
        return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"

    def _config(self):
        import uvicorn

        return uvicorn.Config(
            self.app, log_level="warning", ws="websockets-sansio", ws_max_size=2 * self.options.max_frame_bytes,
            lifespan="off", ws_ping_interval=20.0, ws_ping_timeout=20.0,
        )  # fmt: skip

    def run(self, on_ready: Callable[[str], None] | None = None) -> None:
        """Serve until interrupted (the CLI); ``on_ready(url)`` once listening."""
        import uvicorn

        self._socket = self._bind()
        self.sessions.start()
        self._uvicorn = uvicorn.Server(self._config())
        if on_ready is not None:
            on_ready(self.url)
        try:
            asyncio.run(self._uvicorn.serve(sockets=[self._socket]))
        finally:
            self.sessions.stop()
            self._socket.close()

    def start(self) -> str:
        """Serve from a background thread (tests, benchmarks); returns :attr:`url` once accepting."""
        import uvicorn

        self._socket = self._bind()
        self.sessions.start()
        self._uvicorn = uvicorn.Server(self._config())
        self._uvicorn.install_signal_handlers = lambda: None  # not the main thread: the caller owns signals

        def serve():
            asyncio.run(self._uvicorn.serve(sockets=[self._socket]))

        self._thread = threading.Thread(target=serve, name="fvkv-serve-http", daemon=True)
        self._thread.start()
        import time

        deadline = time.monotonic() + 30.0
        while not self._uvicorn.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the fvkv server did not start")
            time.sleep(0.01)
        return self.url

    def stop(self) -> None:
        """Stop a server started with :meth:`start` (open sessions are closed)."""
        if self._uvicorn is not None:
            self._uvicorn.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=30.0)
        self.sessions.stop()
        if self._socket is not None:
            self._socket.close()

    def __enter__(self) -> Server:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


async def _send_error(ws, code: str, message: str, seq=None) -> None:
    await ws.send_text(json.dumps({"type": "error", "code": code, "message": message, "seq": seq}))


def _encode_result(result: dict, encoding: str) -> bytes:
    outputs = result["outputs"]
    header = {k: v for k, v in result.items() if k != "outputs"}
    header["type"] = "result"
    if "pose_enc" in outputs:
        header["pose_enc"] = [float(x) for x in outputs["pose_enc"].reshape(-1)]
    maps = {name: value for name, value in outputs.items() if name != "pose_enc"}
    return protocol.encode_result(header, maps, encoding)
