"""The cache a configuration needs: the policy's storage kind picks the class.

The registry (:mod:`fvkv.policies`) says whether a policy keeps whole frames or single tokens;
:func:`make_cache` maps that kind to :class:`fvkv.FrameKVCache` or :class:`fvkv.token_cache.TokenKVCache`. It
is the one place in fvkv that chooses a cache class, so a new policy reaches every caller (the adapters, the
diagnostics, the command lines) through its registration alone.
"""

from __future__ import annotations

import importlib

import torch

from fvkv.config import FrameKVConfig
from fvkv.policies import FRAME, TOKEN, storage_kind

#: Storage kind -> (module, class) of the cache that stores it; imported when first built.
_CACHE_CLASSES = {
    FRAME: ("fvkv.cache", "FrameKVCache"),
    TOKEN: ("fvkv.token_cache", "TokenKVCache"),
}


def cache_class(policy: str) -> type:
    """The cache class the registered policy ``policy`` needs (``ValueError`` naming it when unknown)."""
    module, name = _CACHE_CLASSES[storage_kind(policy)]
    return getattr(importlib.import_module(module), name)


def make_cache(cfg: FrameKVConfig, device: torch.device | str = "cpu"):
    """Build the bounded KV cache that ``cfg.policy``'s storage kind needs.

    Parameters
    ----------
    cfg : FrameKVConfig
        Shapes, budget and policy; a frame-level policy (``kcenter``, ``fifo``, ...) gets a
        :class:`fvkv.FrameKVCache`, a token-level one (``token_diversity``) a
        :class:`fvkv.token_cache.TokenKVCache`.
    device : torch.device or str
        Where the pool lives.

    Returns
    -------
    FrameKVCache or TokenKVCache
        ``update(k_new, v_new, layer)`` with ``k_new, v_new`` [B, H, N, D] returns the pool views
        [B, H, P*N, D] of either.
    """
    if not isinstance(cfg, FrameKVConfig):
        raise TypeError(f"cfg must be a FrameKVConfig, got {type(cfg).__name__}")
    return cache_class(cfg.policy)(cfg, device=device)
