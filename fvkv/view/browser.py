"""Headless Chromium for looking at a viewer page from a script: a screenshot and the rendered DOM.

Used by the tests and to refresh the README's screenshot (``python -m fvkv.view.demo --screenshot``).
:func:`capture` drives Chromium over the DevTools Protocol (``--remote-debugging-pipe``) and polls the page in
real time until it shows what the caller asks for. Chromium's own ``--virtual-time-budget`` does not wait for
websocket traffic, and viser's page gets its GUI panel over a websocket: on a slow machine any budget could end
before the panel arrived.
WebGL runs on SwiftShader (software), which Chromium enables in headless mode only with
``--enable-unsafe-swiftshader``.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from fvkv._files import write_bytes
from fvkv._validate import integer

#: Names Chromium goes by on Debian/Ubuntu and elsewhere; ``FVKV_CHROMIUM`` overrides.
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
HEADLESS_FLAGS = (
    "--headless",
    "--no-sandbox",  # root in a container has no user namespace for the sandbox
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--hide-scrollbars",
    "--no-first-run",
    "--mute-audio",
)


def find_chromium() -> str | None:
    """Path of a Chromium executable (``$FVKV_CHROMIUM`` first), or None."""
    named = os.environ.get("FVKV_CHROMIUM")
    if named:
        return shutil.which(named) or (named if Path(named).is_file() else None)
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


#: How long a DevTools call may run past :func:`capture`'s deadline: the last screenshot is taken after it.
_GRACE_S = 15.0
#: How long closing the browser may take before it is killed.
_CLOSE_S = 5.0


class _DevTools:
    """A Chromium started with ``--remote-debugging-pipe``, spoken to in the Chrome DevTools Protocol.

    Chromium reads commands from its file descriptor 3 and writes answers and events to 4; each message is JSON
    ended by a NUL byte. Reads wait in ``select`` up to a deadline, so a hung Chromium raises instead of hanging
    the caller. Used as a context manager: leaving it closes the browser, killing it if it does not exit.
    """

    def __init__(self, cmd: list[str], stderr_path: Path):
        self._stderr_path = stderr_path
        self._buf = bytearray()
        self._id = 0
        child_in, self._out = os.pipe()
        self._in, child_out = os.pipe()
        # Copies at 5 and up, so that placing them at 3 and 4 in the child cannot overwrite one with the other.
        # The originals stay open until Chromium runs: the lowest free descriptors are taken first, so 3 and 4
        # are then open here, which pass_fds needs.
        high_in = fcntl.fcntl(child_in, fcntl.F_DUPFD_CLOEXEC, 5)
        high_out = fcntl.fcntl(child_out, fcntl.F_DUPFD_CLOEXEC, 5)

        # Runs in the child between fork and exec (subprocess passes descriptors on under their own numbers); two
        # dup2 calls and nothing else, so the threads of the caller (viser's server) cannot leave a lock held.
        def to_3_and_4():
            os.dup2(high_in, 3)
            os.dup2(high_out, 4)

        try:
            with open(stderr_path, "wb") as stderr:
                self.proc = subprocess.Popen(
                    cmd,
                    stdin=subprocess.DEVNULL,
                    stdout=stderr,
                    stderr=stderr,
                    pass_fds=(3, 4),
                    preexec_fn=to_3_and_4,
                )
        except BaseException:
            os.close(self._in)
            os.close(self._out)
            raise
        finally:
            for fd in (child_in, child_out, high_in, high_out):
                os.close(fd)

    def __enter__(self) -> _DevTools:
        return self

    def __exit__(self, *exc) -> None:
        try:
            try:
                if self.proc.poll() is None:
                    self.call("Browser.close", deadline=time.monotonic() + _CLOSE_S)
            except (RuntimeError, OSError):
                pass  # gone already, or hung: waited for below, then killed
            self.proc.wait(_CLOSE_S)
        except subprocess.TimeoutExpired:
            pass
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait()
            os.close(self._in)
            os.close(self._out)

    def failed(self, what: str) -> RuntimeError:
        """The error to raise for ``what`` went wrong, with Chromium's state and the tail of its output."""
        code = self.proc.poll()
        state = "running" if code is None else f"exit {code}"
        try:
            with open(self._stderr_path, "rb") as f:
                f.seek(max(0, os.fstat(f.fileno()).st_size - 2000))
                tail = f.read().decode("utf-8", errors="replace")
        except OSError:
            tail = ""
        return RuntimeError(f"chromium {what} ({state}): {tail}")

    def _message(self, method: str, deadline: float) -> dict:
        while (end := self._buf.find(b"\0")) < 0:
            left = deadline - time.monotonic()
            if left <= 0:
                raise self.failed(f"did not answer {method} in time")
            readable, _, _ = select.select([self._in], [], [], left)
            if readable:
                chunk = os.read(self._in, 1 << 20)
                if not chunk:
                    raise self.failed(f"exited before answering {method}")  # or closed its DevTools pipe
                self._buf += chunk
        message = json.loads(self._buf[:end])
        del self._buf[: end + 1]
        return message

    def call(self, method: str, params: dict | None = None, *, session: str | None = None, deadline: float) -> dict:
        """Send one command (to a page when ``session`` is given) and return its result; events are skipped."""
        self._id += 1
        request = {"id": self._id, "method": method, "params": params or {}}
        if session is not None:
            request["sessionId"] = session
        data = memoryview(json.dumps(request).encode() + b"\0")
        try:
            while data:
                data = data[os.write(self._out, data) :]
        except BrokenPipeError:
            raise self.failed(f"exited before answering {method}") from None
        while True:
            reply = self._message(method, deadline)
            if reply.get("id") == self._id:  # events carry no id
                break
        if "error" in reply:
            raise self.failed(f"refused {method}: {reply['error']}")
        return reply.get("result", {})


def capture(
    url: str,
    path,
    *,
    size: tuple[int, int] = (1200, 800),
    timeout: float = 60.0,
    until: Callable[[str], bool] | None = None,
    until_image: Callable[[Path], bool] | None = None,
    poll_s: float = 0.25,
) -> str:
    """One browser run: write a PNG screenshot of ``url`` to ``path`` and return the page's DOM (HTML).

    The page is polled every ``poll_s`` seconds of real time, for at most ``timeout`` seconds, until it shows
    what the caller asks for: ``until(dom) -> bool`` on its HTML (without it, until the document has loaded),
    then ``until_image(path) -> bool`` on a screenshot just written to ``path`` (e.g. that a WebGL canvas has
    drawn). Past the deadline the last screenshot and DOM are returned all the same; the caller's assertions
    decide. Raises RuntimeError, with the tail of Chromium's output, when Chromium exits, fails to load
    ``url`` or stops answering.
    """
    if not timeout > 0:
        raise ValueError(f"timeout must be > 0 seconds, got {timeout}")
    if not poll_s > 0:
        raise ValueError(f"poll_s must be > 0 seconds, got {poll_s}")
    if len(size) != 2:
        raise ValueError(f"size must be two positive ints (width, height), got {size}")
    for label, n in zip(("width", "height"), size):
        integer(f"size's {label}", n, minimum=1)
    exe = find_chromium()
    if exe is None:
        raise FileNotFoundError(f"no Chromium found ({', '.join(CHROMIUM_NAMES)}; or set FVKV_CHROMIUM)")
    path = Path(path)
    deadline = time.monotonic() + timeout
    with tempfile.TemporaryDirectory(prefix="fvkv-chromium-", ignore_cleanup_errors=True) as profile:
        cmd = [
            exe,
            *HEADLESS_FLAGS,
            f"--user-data-dir={profile}",
            f"--window-size={size[0]},{size[1]}",
            "--remote-debugging-pipe",
            "about:blank",  # url is loaded below, so that a failed load is reported rather than screenshotted
        ]
        with _DevTools(cmd, Path(profile) / "chromium.log") as chrome:

            def page(method: str, params: dict | None = None) -> dict:
                return chrome.call(method, params, session=session, deadline=max(deadline, time.monotonic()) + _GRACE_S)

            session = None
            while session is None:  # the first tab may not be listed yet just after the start
                targets = chrome.call("Target.getTargets", deadline=deadline + _GRACE_S)["targetInfos"]
                tab = next((t for t in targets if t.get("type") == "page"), None)
                if tab is not None:
                    session = chrome.call(
                        "Target.attachToTarget",
                        {"targetId": tab["targetId"], "flatten": True},
                        deadline=deadline + _GRACE_S,
                    )["sessionId"]
                elif time.monotonic() > deadline + _GRACE_S:  # a slow start is not the page's fault
                    raise chrome.failed("opened no page")
                else:
                    time.sleep(poll_s)
            # The screenshot is then exactly ``size``, whatever the headless window counts as its frame.
            page(
                "Emulation.setDeviceMetricsOverride",
                {"width": size[0], "height": size[1], "deviceScaleFactor": 1, "mobile": False},
            )
            error = page("Page.navigate", {"url": url}).get("errorText")
            if error:
                raise chrome.failed(f"could not load {url}: {error}")

            def shoot() -> None:
                png = base64.b64decode(page("Page.captureScreenshot", {"format": "png"}).get("data", ""))
                if not png:
                    raise chrome.failed("captured an empty screenshot")
                write_bytes(path, png)

            shot = False
            while True:
                state = page(
                    "Runtime.evaluate",
                    {"expression": "[document.readyState, document.documentElement.outerHTML]", "returnByValue": True},
                )
                value = state.get("result", {}).get("value")
                # No list while a navigation has just committed: the new document has no root element yet.
                loaded, dom = value if isinstance(value, list) else (None, "")
                ready = until(dom) if until is not None else loaded == "complete"
                if ready:
                    shoot()
                    shot = True
                    if until_image is None or until_image(path):
                        break
                if time.monotonic() + poll_s > deadline:
                    break
                time.sleep(poll_s)
            if not shot:  # never ready: the caller judges the page as it is now
                shoot()
            return dom
