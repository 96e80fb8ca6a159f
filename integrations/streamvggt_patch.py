"""Patching an installed StreamVGGT model so its global attention and camera head use fvkv's bounded cache.

``apply_fvkv_to_streamvggt(model, **cache_options)`` replaces, on the model's own module instances, the
``forward`` of every global-attention ``attn`` and of the camera trunk's ``attn`` (and wraps the camera
head's ``trunk_fn``). The originals stay on the classes: ``revert_fvkv(model)`` deletes the instance
attributes and the model is bit-for-bit what it was. Code that drives the model with StreamVGGT's own
``past_key_values`` convention (``model.inference``, or ``model.aggregator`` / ``model.camera_head``
called with ``use_cache=True``) keeps working and is bounded:

- a cached global layer computes q/k/v of the new frame only, applies ``q_norm``/``k_norm`` and RoPE to it,
  stores post-RoPE keys in the compute dtype through ``FrameKVCache.update`` and runs SDPA on the returned
  view; the ``past_key_values`` entry it returns is a ``[B, H, P, N, D]`` view of the pool, so the
  aggregator's frame count (``shape[2] + 1``) picks the right camera/register tokens and stays constant;
- ``past_key_values[i] is None`` (the first frame of a stream) resets the cache;
- a frame is closed (``end_frame``) by ``handle.end_frame(stats)`` or, lazily, when the next frame starts;
- the camera head's cache keeps one entry per refinement iteration of the frames the last global layer
  retains (:mod:`fvkv.integrations.camera_cache`).

StreamVGGT is licensed CC BY-NC-SA: fvkv contains none of it and imports it only inside functions.
"""

from __future__ import annotations

import contextlib
import types

import torch
import torch.nn.functional as F

from fvkv.cache import FrameKVCache
from fvkv.config import FrameKVConfig, FrameStats
from fvkv.integrations.camera_cache import CameraFollowerCache
from fvkv.token_cache import TokenKVCache

_MARK = "_fvkv_handle"
# FrameKVConfig fields inferred from the model and the first frame, never passed as cache options.
_INFERRED = ("num_layers", "num_heads", "head_dim", "tokens_per_frame", "batch_size", "dtype")


def _check_layout(model) -> None:
    """Raise a ``ValueError`` naming what is missing when ``model`` is not laid out like StreamVGGT."""
    needed = {
        "model.aggregator": lambda: model.aggregator,
        "model.aggregator.global_blocks": lambda: model.aggregator.global_blocks,
        "model.aggregator.patch_start_idx": lambda: model.aggregator.patch_start_idx,
        "model.camera_head.trunk": lambda: model.camera_head.trunk,
        "model.camera_head.trunk_fn": lambda: model.camera_head.trunk_fn,
    }
    for name, get in needed.items():
        try:
            get()
        except AttributeError:
            raise ValueError(f"not a StreamVGGT layout: {name} is missing") from None
    blocks = list(model.aggregator.global_blocks) + list(model.camera_head.trunk)
    if not blocks:
        raise ValueError("not a StreamVGGT layout: model.aggregator.global_blocks is empty")
    for i, block in enumerate(blocks):
        attn = getattr(block, "attn", None)
        for attr in ("qkv", "proj", "num_heads", "head_dim", "q_norm", "k_norm"):
            if not hasattr(attn, attr):
                where = "global_blocks" if i < len(model.aggregator.global_blocks) else "camera_head.trunk"
                raise ValueError(f"not a StreamVGGT layout: {where} block attention has no '{attr}'")


class StreamVGGTHandle:
    """What :func:`apply_fvkv_to_streamvggt` returns: the caches and the frame protocol of a patched model.

    Attributes
    ----------
    cache : FrameKVCache or TokenKVCache or None
        The global layers' cache (allocated at the first frame, from its shapes and compute dtype;
        a TokenKVCache with ``policy="token_diversity"``, which bounds the aggregator only).
    camera : CameraFollowerCache or None
        The camera head's cache (allocated at the first camera-head call).
    options : dict
        The cache options given to ``apply``.
    """

    def __init__(self, model, options: dict):
        self.model = model
        self.options = dict(options)
        self.cache: FrameKVCache | None = None
        self.camera: CameraFollowerCache | None = None
        self.num_layers = len(model.aggregator.global_blocks)
        self.frame_open = False
        self._camera_iterations = 0
        self._camera_pending = False
        self._patched: list[tuple[object, str]] = []
        # Validate the options now (with placeholder shapes) so a typo fails at apply time.
        FrameKVConfig(num_layers=1, num_heads=1, head_dim=1, tokens_per_frame=1, **self.options)

    # -- frame protocol
    def reset(self) -> None:
        """Start a new stream (the next frame is frame 0)."""
        if self.cache is not None:
            self.cache.reset()
        if self.camera is not None:
            self.camera.reset()
        self.frame_open = False

    def end_frame(self, stats: FrameStats | None = None) -> None:
        """Close the current frame (promotion and selection for every layer); no-op if none is open."""
        if self.frame_open:
            self.cache.end_frame(stats)
            self.frame_open = False

    def _begin_layer(self, layer: int, x: torch.Tensor, value_dtype: torch.dtype, num_heads: int, head_dim: int,
                     new_stream: bool) -> FrameKVCache:
        if layer == 0:
            B, N = x.shape[0], x.shape[1]
            if new_stream or self.cache is None:
                self._allocate(B, N, num_heads, head_dim, value_dtype, x.device)
            elif self.frame_open:
                self.cache.end_frame(None)  # the caller did not close the previous frame: close it now
            self.frame_open = True
        elif self.cache is None or not self.frame_open:
            raise RuntimeError(f"global layer {layer} ran before global layer 0 in this frame")
        return self.cache

    def _allocate(self, B: int, N: int, H: int, D: int, dtype: torch.dtype, device: torch.device) -> None:
        cfg = FrameKVConfig(num_layers=self.num_layers, num_heads=H, head_dim=D, tokens_per_frame=N, batch_size=B,
                            dtype=dtype, **self.options)
        if self.cache is not None and self.cache.cfg == cfg and self.cache.device == torch.device(device):
            self.reset()
        else:
            # token_diversity keeps tokens, not frames: the same static [B, H, P*N, D] attention input.
            kind = TokenKVCache if cfg.policy == "token_diversity" else FrameKVCache
            self.cache = kind(cfg, device=device)
            self.camera = None
        self.frame_open = False

    def _camera_begin(self, iterations: int) -> None:
        """The camera head starts this frame's ``iterations`` refinement steps."""
        if self.cache is None or not self.frame_open:
            raise RuntimeError("the camera head's cache follows the global layers' cache: run the aggregator "
                               "for this frame before the camera head")
        self._camera_iterations = iterations
        self._camera_pending = True

    def _camera_for(self, attn, dtype: torch.dtype) -> CameraFollowerCache:
        if isinstance(self.cache, TokenKVCache):
            raise RuntimeError("policy='token_diversity' bounds the aggregator only: the camera head's cache "
                               "follows frame slots, which token-level retention does not have")
        if self._camera_pending:
            iterations = self._camera_iterations
            if self.camera is None or self.camera.dtype != dtype or self.camera.iterations != iterations \
                    or self.camera.frames is not self.cache:
                self.camera = CameraFollowerCache(self.cache, self.num_layers - 1, len(self.model.camera_head.trunk),
                                                  attn.num_heads, attn.head_dim, iterations, dtype)
            self.camera.begin_frame(iterations)
            self._camera_pending = False
        if self.camera is None:
            raise RuntimeError("the cached camera trunk ran outside camera_head.trunk_fn")
        return self.camera


def _new_frame_attention(attn, x: torch.Tensor, pos):
    """q, k, v of the new frame with q_norm/k_norm and RoPE applied to it alone; k in the compute dtype."""
    B, N, _ = x.shape
    q, k, v = attn.qkv(x).reshape(B, N, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
    q, k = attn.q_norm(q), attn.k_norm(k)
    rope = getattr(attn, "rope", None)
    if rope is not None and pos is not None:
        q, k = rope(q, pos), rope(k, pos)
    # Under bf16 autocast k_norm returns fp32 and SDPA would cast to bf16: storing the compute dtype
    # keeps exactly what SDPA receives, at half the size of the fp32 LayerNorm output.
    return q, k.to(v.dtype), v


def _finish(attn, out: torch.Tensor, B: int, N: int) -> torch.Tensor:
    out = out.transpose(1, 2).reshape(B, N, attn.num_heads * attn.head_dim)
    out = attn.proj(out)
    drop = getattr(attn, "proj_drop", None)
    return drop(out) if drop is not None else out


def _global_forward(handle: StreamVGGTHandle, layer: int):
    def forward(self, x, pos=None, attn_mask=None, past_key_values=None, use_cache=False):
        if not use_cache:
            return type(self).forward(self, x, pos=pos, attn_mask=attn_mask, past_key_values=past_key_values,
                                      use_cache=use_cache)
        B, N, _ = x.shape
        q, k, v = _new_frame_attention(self, x, pos)
        cache = handle._begin_layer(layer, x, v.dtype, self.num_heads, self.head_dim, past_key_values is None)
        k_all, v_all = cache.update(k, v, layer)
        out = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=cache.attn_mask())
        P = cache.cfg.num_slots
        view = (k_all.view(B, self.num_heads, P, N, self.head_dim), v_all.view(B, self.num_heads, P, N, self.head_dim))
        return _finish(self, out, B, N), view

    return forward


def _camera_forward(handle: StreamVGGTHandle, block: int):
    def forward(self, x, pos=None, attn_mask=None, past_key_values=None, use_cache=False):
        if not use_cache:
            return type(self).forward(self, x, pos=pos, attn_mask=attn_mask, past_key_values=past_key_values,
                                      use_cache=use_cache)
        B, N, _ = x.shape
        if N != 1:
            raise ValueError(f"the cached camera head expects one pose token per frame, got {N}")
        q, k, v = _new_frame_attention(self, x, pos)
        k_all, v_all, mask = handle._camera_for(self, v.dtype).update(block, k, v)
        out = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=mask)
        H, D = self.num_heads, self.head_dim
        return _finish(self, out, B, N), (k_all.view(B, H, -1, 1, D), v_all.view(B, H, -1, 1, D))

    return forward


def _trunk_fn(handle: StreamVGGTHandle, head):
    original = type(head).trunk_fn

    def trunk_fn(self, pose_tokens, num_iterations, past_key_values_camera, use_cache):
        if use_cache:
            handle._camera_begin(num_iterations)
            past_key_values_camera = list(past_key_values_camera or [None] * len(self.trunk))
        return original(self, pose_tokens, num_iterations, past_key_values_camera, use_cache)

    return trunk_fn


def _set(handle: StreamVGGTHandle, module, name: str, function) -> None:
    setattr(module, name, types.MethodType(function, module))
    handle._patched.append((module, name))


def apply_fvkv_to_streamvggt(model, **cache_options) -> StreamVGGTHandle:
    """Patch ``model`` (a StreamVGGT) in place to use a bounded frame-level cache.

    Parameters
    ----------
    model : StreamVGGT
        Anything laid out like StreamVGGT: ``aggregator.global_blocks[i].attn`` and ``camera_head.trunk``.
    **cache_options
        :class:`fvkv.FrameKVConfig` fields other than the shapes, batch size and dtype (inferred from the
        model and the first frame): ``mid_capacity``, ``num_anchors``, ``policy``, ``recent``, ``backend``, ...

    Returns
    -------
    StreamVGGTHandle
        ``handle.cache`` is the global layers' cache once the first frame has run. Applying again with the
        same options returns the same handle; other options raise (revert first).
    """
    existing = getattr(model, _MARK, None)
    if existing is not None:
        if existing.options != cache_options:
            raise ValueError(f"model is already patched with {existing.options}; call revert_fvkv(model) before "
                             f"patching it with {cache_options}")
        return existing
    bad = sorted(set(cache_options) & set(_INFERRED))
    if bad:
        raise ValueError(f"cache options {bad} are inferred from the model and the first frame; do not pass them")
    _check_layout(model)
    handle = StreamVGGTHandle(model, cache_options)
    for layer, block in enumerate(model.aggregator.global_blocks):
        _set(handle, block.attn, "forward", _global_forward(handle, layer))
    for idx, block in enumerate(model.camera_head.trunk):
        _set(handle, block.attn, "forward", _camera_forward(handle, idx))
    _set(handle, model.camera_head, "trunk_fn", _trunk_fn(handle, model.camera_head))
    setattr(model, _MARK, handle)
    return handle


def revert_fvkv(model) -> None:
    """Undo :func:`apply_fvkv_to_streamvggt`: the model's modules are exactly as before (no-op if unpatched)."""
    handle = getattr(model, _MARK, None)
    if handle is None:
        return
    for module, name in reversed(handle._patched):
        if name in vars(module):
            delattr(module, name)
    handle._patched.clear()
    delattr(model, _MARK)


@contextlib.contextmanager
def fvkv_streamvggt(model, **cache_options):
    """``with fvkv_streamvggt(model, mid_capacity=16) as handle: ...`` patches for the block, then reverts."""
    handle = apply_fvkv_to_streamvggt(model, **cache_options)
    try:
        yield handle
    finally:
        revert_fvkv(model)


def patched_handle(model) -> StreamVGGTHandle | None:
    """The handle of a patched model, or None."""
    return getattr(model, _MARK, None)
