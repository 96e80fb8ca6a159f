"""``fvkv serve``: StreamVGGT sessions as the lanes of one batched step, behind a WebSocket server.

``fvkv.serve.Client`` / ``Session`` talk to a running server (docs/serve.md has the wire protocol);
:mod:`fvkv.serve.server` and :mod:`fvkv.serve.sessions` are the server side; :mod:`fvkv.serve.ray` the Ray Serve
deployment (the ``serve`` extra). Nothing is imported until a name is used: ``import fvkv.serve`` loads no web
stack, no model and no CUDA.
"""

from __future__ import annotations

_NAMES = {
    "Client": "fvkv.serve.client",
    "Session": "fvkv.serve.client",
    "FrameResult": "fvkv.serve.client",
    "ServeError": "fvkv.serve.client",
    "Server": "fvkv.serve.server",
    "ServeOptions": "fvkv.serve.server",
    "LaneSessions": "fvkv.serve.sessions",
    "build_server": "fvkv.serve.build",
}

__all__ = sorted(_NAMES)


def __getattr__(name: str):
    if name in _NAMES:
        import importlib

        return getattr(importlib.import_module(_NAMES[name]), name)
    raise AttributeError(f"module 'fvkv.serve' has no attribute {name!r}")
