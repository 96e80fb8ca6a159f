"""Headless Chromium for looking at a viewer page from a script: a screenshot and the rendered DOM.

Used by the tests and to refresh the README's screenshot; :func:`capture` takes both in one browser run.
WebGL runs on SwiftShader (software), which Chromium enables in headless mode only with
``--enable-unsafe-swiftshader``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from pathlib import Path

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


def _run(url: str, args: list[str], size: tuple[int, int], wait_ms: int, timeout: float) -> subprocess.CompletedProcess:
    exe = find_chromium()
    if exe is None:
        raise FileNotFoundError(f"no Chromium found ({', '.join(CHROMIUM_NAMES)}; or set FVKV_CHROMIUM)")
    with tempfile.TemporaryDirectory(prefix="fvkv-chromium-") as profile:
        cmd = [
            exe,
            *HEADLESS_FLAGS,
            f"--user-data-dir={profile}",
            f"--window-size={size[0]},{size[1]}",
            # Virtual time: the page's websocket traffic and rendering run for wait_ms, then Chromium acts.
            f"--virtual-time-budget={int(wait_ms)}",
            *args,
            url,
        ]
        return subprocess.run(cmd, capture_output=True, timeout=timeout, check=False)


def screenshot(url: str, path, *, size: tuple[int, int] = (1200, 800), wait_ms: int = 6000, timeout: float = 60):
    """Load ``url`` headless, let it run ``wait_ms`` of virtual time, write a PNG to ``path``; returns the Path."""
    path = Path(path)
    proc = _run(url, [f"--screenshot={path}"], size, wait_ms, timeout)
    if not path.is_file():
        raise RuntimeError(f"chromium wrote no screenshot (exit {proc.returncode}): {proc.stderr.decode()[-2000:]}")
    return path


def dump_dom(url: str, *, size: tuple[int, int] = (1200, 800), wait_ms: int = 6000, timeout: float = 60) -> str:
    """The page's DOM after ``wait_ms`` of virtual time, as HTML."""
    proc = _run(url, ["--dump-dom"], size, wait_ms, timeout)
    if proc.returncode != 0 and not proc.stdout:
        raise RuntimeError(f"chromium dumped no DOM (exit {proc.returncode}): {proc.stderr.decode()[-2000:]}")
    return proc.stdout.decode("utf-8", errors="replace")


def capture(
    url: str,
    path,
    *,
    size: tuple[int, int] = (1200, 800),
    wait_ms: int = 4000,
    timeout: float = 60,
    until=None,
    attempts: int = 3,
) -> str:
    """One browser run: write a PNG screenshot of ``url`` to ``path`` and return the page's DOM (HTML).

    ``until(dom) -> bool`` names what the page must show: while it is False the run is repeated with twice the
    virtual time, at most ``attempts`` runs in all (virtual time ends on a budget, and a loaded machine may not
    have delivered the page's websocket traffic by then). The last run's screenshot and DOM are returned either
    way; the caller's assertions decide.
    """
    if attempts < 1:
        raise ValueError(f"attempts must be >= 1, got {attempts}")
    path = Path(path)
    for attempt in range(attempts):
        proc = _run(url, [f"--screenshot={path}", "--dump-dom"], size, wait_ms << attempt, timeout)
        if not path.is_file() or not proc.stdout:
            raise RuntimeError(f"chromium captured nothing (exit {proc.returncode}): {proc.stderr.decode()[-2000:]}")
        dom = proc.stdout.decode("utf-8", errors="replace")
        if until is None or until(dom):
            break
    return dom
