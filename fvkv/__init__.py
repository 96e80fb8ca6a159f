"""fvkv: bounded frame-level KV memory (FrameVGGT) for streaming 3D vision transformers.

``from fvkv import FrameKVCache, FrameKVConfig, FrameStats``; ``fvkv.make_cache(cfg, device)`` builds the cache
class ``cfg.policy`` needs (frame- or token-level storage). The names are resolved on first use, so
``import fvkv`` is cheap and imports neither triton nor touches CUDA.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "FrameKVCache": "fvkv.cache",
    "FrameKVConfig": "fvkv.config",
    "FrameStats": "fvkv.config",
    "RetentionOptions": "fvkv.options",
    "TokenKVCache": "fvkv.token_cache",
    "make_cache": "fvkv.factory",
}

__all__ = [*_EXPORTS, "__version__"]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'fvkv' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    return sorted(__all__)
