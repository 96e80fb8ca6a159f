"""What both adapters' handle states share: a format tag, the model's fingerprint, the options and the cache.

A handle's ``state_dict()`` is ``{"format", "version", "model", "retention", "cache", ...}``; its
``load_state_dict(state)`` checks the tag, the fingerprint and the options here (:func:`check_handle_state`)
before it touches anything, and builds or reuses the frame cache the state's ``"cache"`` entry loads into
(:func:`cache_for_state`), so that a state from another model, other options or other shapes is refused with
an error naming what differs, and a load that fails leaves the handle as it was.
"""

from __future__ import annotations

import hashlib

import torch

from fvkv.cache import FrameKVCache
from fvkv.config import FrameKVConfig
from fvkv.factory import make_cache
from fvkv.options import RetentionOptions
from fvkv.token_cache import TokenKVCache

#: Retention fields that are host-side policy, not stream state: a state made under one value loads under another
#: (as :attr:`fvkv._pooled.PooledKVCache._HOST_POLICY_FIELDS` for the cache's own state).
HOST_POLICY_FIELDS = ("backend", "check_finite", "nonfinite_stats")


def model_fingerprint(model: torch.nn.Module) -> str:
    """A digest of ``model``'s class and of its state dict's names, shapes and dtypes (not its values).

    Two models of one architecture and size share it; another architecture, size or layer count does not. The
    weights' values are not hashed (reading a billion parameters at every checkpoint would cost seconds): a
    state resumed on other weights of the same architecture is the caller's to avoid (``fvkv stream --resume``
    records the checkpoint it ran with).
    """
    digest = hashlib.sha256(type(model).__qualname__.encode())
    for name, tensor in model.state_dict().items():
        digest.update(f"{name}:{list(tensor.shape)}:{tensor.dtype};".encode())
    return digest.hexdigest()[:16]


def retention_state(retention: RetentionOptions) -> dict:
    """The stream-defining part of ``retention`` as plain fields (what a handle state records)."""
    return {k: v for k, v in retention.to_dict().items() if k not in HOST_POLICY_FIELDS}


def check_handle_state(
    state, *, kind: str, version: int, keys: set, model: torch.nn.Module, retention: RetentionOptions, frame_open: bool
) -> None:
    """Raise ``TypeError``/``ValueError`` unless ``state`` is a ``kind`` handle state of ``version`` with exactly
    ``keys``, made for a model of ``model``'s architecture with ``retention`` (host-policy fields aside); the
    entries besides these are the caller's to check. ``RuntimeError`` when the handle has a ``frame_open``."""
    if frame_open:
        raise RuntimeError("load_state_dict() inside an open frame: load between frames")
    if not isinstance(state, dict):
        raise TypeError(f"state must be a dict made by a {kind} handle's state_dict(), got {type(state).__name__}")
    if state.get("format") != kind:
        raise ValueError(f"state is not a {kind} handle state (its 'format' is {state.get('format')!r})")
    if state.get("version") != version:
        raise ValueError(
            f"state has format version {state.get('version')!r}; this fvkv reads version {version} of {kind} states"
        )
    if set(state) != set(keys):
        raise ValueError(f"state has the keys {sorted(map(str, state))}, not those of a {kind} state ({sorted(keys)})")
    mine = model_fingerprint(model)
    if state.get("model") != mine:
        raise ValueError(
            f"state was made with another model (fingerprint {state.get('model')!r}, this model's is {mine!r}: "
            "another architecture, size or layer count)"
        )
    theirs, ours = state.get("retention"), retention_state(retention)
    if not isinstance(theirs, dict) or theirs != ours:
        diff = sorted(k for k in set(ours) | set(theirs or {}) if (theirs or {}).get(k) != ours.get(k))
        raise ValueError(
            f"state was made with other retention options (differs in {diff}); patch the model with the options "
            "the state was made with"
        )


def cache_for_state(
    current: FrameKVCache | TokenKVCache | None, cache_state, retention: RetentionOptions, model: torch.nn.Module
) -> FrameKVCache | TokenKVCache:
    """The cache ``cache_state`` (a cache's ``state_dict()``) loads into: ``current`` when its configuration is the
    state's, else a new one on the model's device. Nothing is loaded here.

    The configuration fields the model fixes (``num_layers``, ``num_heads``, ``head_dim`` of
    ``model.aggregator.global_blocks``, as both host models lay them out) must be the state's; the others come from
    the state (``tokens_per_frame``, ``batch_size``, ``dtype``: those of the stream's first frame). A state taken
    inside an open frame (some layer updated) is refused: a handle's state is taken between frames.
    """
    blocks = model.aggregator.global_blocks
    shapes = dict(num_layers=len(blocks), num_heads=blocks[0].attn.num_heads, head_dim=blocks[0].attn.head_dim)
    device = next(model.parameters()).device
    if not isinstance(cache_state, dict) or not isinstance(cache_state.get("config"), dict):
        raise ValueError("state['cache'] must be a cache's state_dict() (with its 'config'), or None")
    if any(cache_state.get("updated") or ()):
        raise ValueError("state was taken inside an open frame (some layer updated): take it between frames")
    config = cache_state["config"]
    for name, value in shapes.items():
        if config.get(name) != value:
            raise ValueError(f"state['cache'] was made for {name}={config.get(name)!r}; this model has {value}")
    dtype = getattr(torch, str(config.get("dtype")), None)
    if not isinstance(dtype, torch.dtype):
        raise ValueError(f"state['cache']['config'] names no torch dtype: {config.get('dtype')!r}")
    try:
        cfg = FrameKVConfig.from_retention(
            retention,
            tokens_per_frame=config.get("tokens_per_frame"),
            batch_size=config.get("batch_size"),
            dtype=dtype,
            **shapes,
        )
    except (TypeError, ValueError) as err:
        raise ValueError(f"state['cache']['config'] is not a valid configuration: {err}") from None
    if current is not None and current.cfg == cfg and current.device == torch.device(device):
        return current
    return make_cache(cfg, device)
