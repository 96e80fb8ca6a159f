"""Patching an installed StreamVGGT model so its global attention and camera head use fvkv's bounded cache.

``apply_fvkv_to_streamvggt(model, retention, **overrides)`` replaces, on the model's own module instances,
the ``forward`` of every global-attention ``attn`` and of the camera trunk's ``attn`` (and wraps the camera
head's ``trunk_fn``). The originals stay on the classes: ``revert_fvkv(model)`` puts back what each instance
had and the model is bit-for-bit what it was. Code that drives the model with StreamVGGT's own
``past_key_values`` convention (``model.inference``, or ``model.aggregator`` / ``model.camera_head``
called with ``use_cache=True``) keeps working and is bounded:

- a cached global layer computes q/k/v of the new frame only (:func:`new_frame_qkv`), stores post-RoPE keys
  in the compute dtype through ``FrameKVCache.update`` and attends over the returned view; the
  ``past_key_values`` entry it returns is a ``[B, H, P, N, D]`` view of the pool (the attention is SDPA or
  fvkv's pool-attention kernel, which skips empty slots: see :attr:`StreamVGGTHandle.attention`), so the
  aggregator's frame
  count (``shape[2] + 1``) picks the right camera/register tokens and stays constant;
- ``past_key_values[i] is None`` (the first frame of a stream) resets the cache;
- a frame is closed (``end_frame``) by ``handle.end_frame(stats)`` or, lazily, when the next frame starts;
- the camera head's cache keeps one entry per refinement iteration of the frames the last global layer
  retains (:mod:`fvkv.integrations.streamvggt.camera_cache`).

``docs/streamvggt.md`` describes the host model's cache protocol this relies on. StreamVGGT is licensed
CC BY-NC-SA: fvkv contains none of it and imports it only inside functions.
"""

from __future__ import annotations

import collections
import contextlib
from collections.abc import Callable, Iterator

import torch
import torch.nn.functional as F
from torch.utils.hooks import RemovableHandle

from fvkv import reference
from fvkv._validate import integer
from fvkv.cache import FrameKVCache
from fvkv.config import FrameKVConfig, FrameStats
from fvkv.factory import make_cache
from fvkv.integrations._adapter import AdapterHandle, patching, resolve_adapter_retention, revert_adapter
from fvkv.integrations.streamvggt.camera_cache import CameraFollowerCache
from fvkv.options import RetentionOptions
from fvkv.token_cache import TokenKVCache

AttentionHook = Callable[[int, torch.Tensor, torch.Tensor, torch.Tensor, "torch.Tensor | None"], None]
#: What the patched global attention runs: see :attr:`StreamVGGTHandle.attention`.
ATTENTION_CHOICES = ("auto", "sdpa", "pool")
#: Whether ``attention="auto"`` may run the pool-attention kernel on CUDA + Triton (where
#: :func:`auto_prefers_pool_kernel` says it is faster). True since the adapter's in-model fp32 GPU test of the
#: kernel passed on an H200 (2026-12-21); benchmarks flip it to compare (``--auto-pool-kernel``).
AUTO_USES_POOL_KERNEL = True
#: The largest batch (lanes) at which the pool kernel was measured against cuDNN's SDPA.
POOL_KERNEL_MEASURED_BATCH = 8


def auto_prefers_pool_kernel(batch: int, masked: bool) -> bool:
    """Whether the pool kernel beat cuDNN's SDPA at this shape on the GPU measured (an H200, 24 layers, 26 slots).

    With empty slots (``masked``: warm-up, an anchor tier not yet full, a lane restarting) SDPA pays for a mask
    over the whole pool and the kernel skips the slots: 2.7-4.6x faster at 1 to 8 streams. Over full pools,
    with the split counts of :func:`fvkv.kernels.pool_attention.num_splits` (the 2026-12-21 sweep's), it took
    0.335 / 0.657 / 1.270 / 2.468 ms per layer at 1 / 2 / 4 / 8 streams against cuDNN's 0.529 / 0.790 / 1.310 /
    2.530: faster or level at every batch measured. Past 8 streams nothing was measured, and cuDNN keeps it.
    """
    return masked or batch <= POOL_KERNEL_MEASURED_BATCH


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
    if hasattr(model.aggregator, "scale_token") and hasattr(model.aggregator, "kv_cache"):
        raise ValueError(
            "not a StreamVGGT layout: model.aggregator has LingBot-Map's scale_token and kv_cache; "
            "patch it with fvkv.integrations.lingbot_map"
        )
    blocks = list(model.aggregator.global_blocks) + list(model.camera_head.trunk)
    if not blocks:
        raise ValueError("not a StreamVGGT layout: model.aggregator.global_blocks is empty")
    for i, block in enumerate(blocks):
        attn = getattr(block, "attn", None)
        for attr in ("qkv", "proj", "num_heads", "head_dim", "q_norm", "k_norm"):
            if not hasattr(attn, attr):
                where = "global_blocks" if i < len(model.aggregator.global_blocks) else "camera_head.trunk"
                raise ValueError(f"not a StreamVGGT layout: {where} block attention has no '{attr}'")


class StreamVGGTHandle(AdapterHandle):
    """What :func:`apply_fvkv_to_streamvggt` returns: the caches and the frame protocol of a patched model.

    Attributes
    ----------
    model : StreamVGGT
        The patched model.
    retention : RetentionOptions
        The retention the model was patched with (bounded: a concrete capacity).
    cache : FrameKVCache or TokenKVCache or None
        The global layers' cache (allocated at the first frame, from its shapes and compute dtype;
        a TokenKVCache with ``policy="token_diversity"``, which bounds the aggregator only).
    camera : CameraFollowerCache or None
        The camera head's cache (allocated at the first camera-head call).
    num_layers : int
        Global attention layers of the aggregator.
    frame_open : bool
        True between a frame's first global layer and its :meth:`end_frame`.
    attention : str
        The global layers' attention over the pool (settable between frames): ``"sdpa"``
        (``F.scaled_dot_product_attention`` with the cache's mask), ``"pool"`` (:func:`fvkv.ops.pool_attention`:
        the Triton kernel on the Triton backend, which splits the keys over the SMs and skips empty slots,
        its torch reference otherwise) or ``"auto"`` (default: the choice measured to be faster, see
        :data:`AUTO_USES_POOL_KERNEL`; ``"sdpa"`` off the Triton backend, off CUDA and for the token-level cache).
    """

    MARK = "_fvkv_handle"

    def __init__(self, model, retention: RetentionOptions):
        if retention.is_unbounded:
            raise ValueError("retention must be bounded here: call retention.for_length(frames) first")
        super().__init__(model)
        self.retention = retention
        self.cache: FrameKVCache | TokenKVCache | None = None
        self.camera: CameraFollowerCache | None = None
        self.num_layers = len(model.aggregator.global_blocks)
        self.frame_open = False
        self._attention = "auto"
        self._all_slots: torch.Tensor | None = None  # slot_valid of a full pool, made at allocation
        self._camera_iterations = 0
        self._camera_pending = False
        # An OrderedDict because RemovableHandle keeps a weak reference to it (a plain dict has none).
        self._attention_hooks: collections.OrderedDict[int, AttentionHook] = collections.OrderedDict()

    def applied_with(self) -> tuple:
        return (self.retention,)

    @property
    def attention(self) -> str:
        return self._attention

    @attention.setter
    def attention(self, value: str) -> None:
        if value not in ATTENTION_CHOICES:
            raise ValueError(f"attention must be one of {ATTENTION_CHOICES}, got {value!r}")
        if self.frame_open:
            raise RuntimeError("attention cannot change inside an open frame: set it between frames")
        self._attention = value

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

    @contextlib.contextmanager
    def rehearsal(self, *, full: bool | None = None) -> Iterator[StreamVGGTHandle]:
        """Frames run inside are undone on exit: the cache's state (:meth:`fvkv.FrameKVCache.rehearsal`) and
        the handle's frame bookkeeping (the open-frame flag, the camera head's pending iteration count).

        Parameters
        ----------
        full : bool, optional
            Rehearse the steady phase (True) or the warm-up (False); default: the cache's current phase.

        Raises
        ------
        RuntimeError
            Before the first frame of a stream (no cache yet), or while a frame is open.
        """
        if self.cache is None:
            raise RuntimeError("rehearsal() needs a started stream: run the first frame first")
        if self.frame_open:
            raise RuntimeError("rehearsal() inside an open frame: close it first (handle.end_frame)")
        saved = (self.frame_open, self._camera_pending, self._camera_iterations)
        try:
            with self.cache.rehearsal(full=full):
                yield self
        finally:
            self.frame_open, self._camera_pending, self._camera_iterations = saved

    # -- resuming a stream
    #: The ``"format"`` and ``"version"`` of :meth:`state_dict`'s result.
    STATE_FORMAT, STATE_VERSION = "fvkv.streamvggt.handle", 1

    def state_dict(self) -> dict:
        """Everything a stream needs to continue, as copies: resume it with :meth:`load_state_dict`.

        Take it between frames: after a frame's result came back (``stream()`` yields it once the frame is closed;
        a replayed CUDA-graph frame has booked its replay by then), never inside an open frame or a capture.

        Returns
        -------
        dict
            ``format``, ``version``; ``model``: the model's fingerprint
            (:func:`fvkv.integrations._resume.model_fingerprint`); ``retention``: the options' stream-defining
            fields; ``frames``: frames the stream has run (the next one is frame ``frames``); ``cache``: the global
            layers' cache (``FrameKVCache.state_dict()``: K/V, slot tables, tiers, anchor tier and its statistics
            window, frame counters), ``camera``: the camera head's cache (its entries per refinement iteration);
            both None before the stream's first frame.

        Raises
        ------
        RuntimeError
            Inside an open frame, or while a CUDA graph is being captured.
        """
        from fvkv.integrations._resume import model_fingerprint, retention_state

        if self.frame_open:
            raise RuntimeError("state_dict() inside an open frame: take it between frames (after handle.end_frame)")
        device = self.cache.device if self.cache is not None else torch.device("cpu")
        if device.type == "cuda" and torch.cuda.is_current_stream_capturing():
            raise RuntimeError("state_dict() during CUDA-graph capture: take it between replays")
        return {
            "format": self.STATE_FORMAT,
            "version": self.STATE_VERSION,
            "model": model_fingerprint(self.model),
            "retention": retention_state(self.retention),
            "frames": 0 if self.cache is None else self.cache.frames_seen,
            "cache": None if self.cache is None else self.cache.state_dict(),
            "camera": None if self.camera is None else self.camera.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue the stream :meth:`state_dict` snapshotted: the next frame run is its frame ``state["frames"]``.

        Everything is checked before anything changes (the format, the model's fingerprint, the retention, the
        shapes, the cache's and the camera cache's whole state), so a load that raises leaves the handle exactly as
        it was. The cache is loaded in place when it has the state's configuration (views and captured graphs stay
        valid), else made anew on the model's device. Call it between frames. A caller driving the model itself
        with StreamVGGT's ``past_key_values`` must pass non-None pasts on the next frame (None starts a new
        stream); :func:`fvkv.integrations.streamvggt.stream` with ``resume=`` does this.

        Raises
        ------
        TypeError, ValueError
            Naming what is missing, malformed or made for another model, other options or other shapes.
        RuntimeError
            Inside an open frame.
        """
        from fvkv.integrations._resume import cache_for_state, check_handle_state

        keys = {"format", "version", "model", "retention", "frames", "cache", "camera"}
        check_handle_state(state, kind=self.STATE_FORMAT, version=self.STATE_VERSION, keys=keys, model=self.model,
                           retention=self.retention, frame_open=self.frame_open)  # fmt: skip
        if state["cache"] is None:
            if state["camera"] is not None or state["frames"] != 0:
                raise ValueError("state has no cache but a camera cache or frames: not made by state_dict()")
            self.reset()
            return
        cache = cache_for_state(self.cache, state["cache"], self.retention, self.model)
        device = cache.device
        if state["frames"] != state["cache"].get("frames_seen"):
            raise ValueError(f"state['frames'] ({state['frames']!r}) is not its cache's frames_seen")
        camera = self._camera_for_state(cache, state["camera"])
        cache.load_state_dict(state["cache"])  # validates the whole cache state first: nothing changed if it raises
        if camera is not None:
            camera.load_state_dict(state["camera"])  # checked above: cannot raise now
        if cache is not self.cache:
            self.cache = cache
            self._all_slots = torch.ones(cache.cfg.batch_size, cache.cfg.num_slots, dtype=torch.bool, device=device)
        self.camera = camera
        self._camera_iterations = 0 if camera is None else camera.iterations
        self._camera_pending = False
        self.frame_open = False

    def _camera_for_state(self, cache, camera_state) -> CameraFollowerCache | None:
        """The camera cache ``camera_state`` loads into (reused when it matches, else made), checked; or None."""
        if camera_state is None:
            return None
        if isinstance(cache, TokenKVCache):
            raise ValueError("state has a camera cache, but a token-level cache has no frame slots for it to follow")
        if not isinstance(camera_state, dict) or not isinstance(camera_state.get("k_pool"), torch.Tensor):
            raise ValueError("state['camera'] must be a CameraFollowerCache.state_dict(), or None")
        iterations, dtype = camera_state.get("iterations"), camera_state["k_pool"].dtype
        integer("state['camera']['iterations']", iterations, minimum=1)
        if not dtype.is_floating_point:
            raise ValueError(f"state['camera']['k_pool'] must be a float tensor, got {dtype}")
        camera = self.camera
        if camera is None or camera.frames is not cache or camera.iterations != iterations or camera.dtype != dtype:
            attn = self.model.camera_head.trunk[0].attn
            blocks = len(self.model.camera_head.trunk)
            camera = CameraFollowerCache(
                cache, self.num_layers - 1, blocks, attn.num_heads, attn.head_dim, iterations, dtype
            )
        camera.check_state_dict(camera_state)
        return camera

    # -- extension points
    def register_attention_hook(self, fn: AttentionHook) -> RemovableHandle:
        """Call ``fn`` in every cached global layer, right after ``cache.update``, before SDPA.

        Parameters
        ----------
        fn : callable ``fn(layer, q, k_all, v_all, mask) -> None``
            ``layer`` (int) is the global layer index; ``q`` Tensor[B, H, N, D] the new frame's post-norm,
            post-RoPE queries, the very tensor SDPA gets; ``k_all``, ``v_all`` Tensor[B, H, T, D] the views
            ``cache.update`` returned (a live view of the pool: do not write, copy what you keep);
            ``mask`` the ``cache.attn_mask()`` SDPA gets (None or bool [B, 1, 1, T], True = attend).
            Called once per global layer per frame, in layer order, on the cached path only (not for
            ``use_cache=False`` calls, not for the camera trunk).

        Returns
        -------
        torch.utils.hooks.RemovableHandle
            ``.remove()`` unregisters ``fn``.

        Notes
        -----
        With no hook registered the patched attention does no extra work, so a frame step stays
        capturable as a CUDA graph. A hook is Python, which a graph replay would skip: while one is
        registered, ``stream(..., cuda_graph=True)`` runs its frames eagerly.
        """
        if not callable(fn):
            raise TypeError(f"fn must be callable, got {type(fn).__name__}")
        hook = RemovableHandle(self._attention_hooks)
        self._attention_hooks[hook.id] = fn
        return hook

    @property
    def has_attention_hooks(self) -> bool:
        """Whether an attention hook is registered (:meth:`register_attention_hook`)."""
        return bool(self._attention_hooks)

    # -- called by the patched forwards of this module
    def _begin_layer(self, layer: int, v: torch.Tensor, new_stream: bool) -> FrameKVCache | TokenKVCache:
        """The cache for global layer ``layer`` of this frame, whose new values are ``v`` [B, H, N, D]."""
        if layer == 0:
            B, H, N, D = v.shape
            if new_stream or self.cache is None:
                self._allocate(B, N, H, D, v.dtype, v.device)
            elif self.frame_open:
                self.cache.end_frame(None)  # the caller did not close the previous frame: close it now
            self.frame_open = True
        elif self.cache is None or not self.frame_open:
            raise RuntimeError(f"global layer {layer} ran before global layer 0 in this frame")
        return self.cache

    def _allocate(self, B: int, N: int, H: int, D: int, dtype: torch.dtype, device: torch.device) -> None:
        cfg = FrameKVConfig.from_retention(
            self.retention,
            num_layers=self.num_layers,
            num_heads=H,
            head_dim=D,
            tokens_per_frame=N,
            batch_size=B,
            dtype=dtype,
        )
        if self.cache is not None and self.cache.cfg == cfg and self.cache.device == torch.device(device):
            self.reset()
        else:
            # token_diversity keeps tokens, not frames: the same static [B, H, P*N, D] attention input.
            self.cache = make_cache(cfg, device)
            self.camera = None
        self._all_slots = torch.ones(B, cfg.num_slots, dtype=torch.bool, device=device)
        self.frame_open = False

    def cached_attention(self, layer: int, q, k, v, *, new_stream: bool = False):
        """Global layer ``layer``'s attention of the new frame over the cache (package-internal).

        Writes ``k``, ``v`` [B, H, N, D] (post-RoPE keys, values, in the compute dtype) into the cache
        (``new_stream`` at layer 0 starts a new stream), runs the attention hooks and attends ``q`` [B, H, N, D]
        over the pool. Returns ``(out [B, H, N, D], (k_all, v_all))``, the latter the pool views
        ``cache.update`` returned. The patched global attention and the segmented frame step both call it.
        """
        cache = self._begin_layer(layer, v, new_stream)
        k_all, v_all = cache.update(k, v, layer)
        mask = cache.attn_mask()
        if self._attention_hooks:  # a Python check only: nothing is recorded when no hook is registered
            self._run_attention_hooks(layer, q, k_all, v_all, mask)
        return self._attend(q, k_all, v_all, mask), (k_all, v_all)

    def _attend(self, q: torch.Tensor, k_all: torch.Tensor, v_all: torch.Tensor, mask) -> torch.Tensor:
        """q [B, H, N, D] over the layer's pool view k_all, v_all [B, H, P*N, D] -> [B, H, N, D]."""
        cache = self.cache
        choice = self._attention
        if choice == "auto":
            on_kernel = isinstance(cache, FrameKVCache) and cache.backend == "triton" and q.device.type == "cuda"
            prefers = AUTO_USES_POOL_KERNEL and auto_prefers_pool_kernel(q.shape[0], mask is not None)
            choice = "pool" if on_kernel and prefers else "sdpa"
        if choice == "sdpa":
            return F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=mask)
        if not isinstance(cache, FrameKVCache):
            raise ValueError(
                f"attention='pool' needs frame slots; policy={cache.cfg.policy!r} keeps tokens: use 'sdpa' or 'auto'"
            )
        N = cache.cfg.tokens_per_frame
        # The mask marks whole slots: its first token per slot is the slot's flag (a view, no copy).
        valid = self._all_slots if mask is None else mask.view(mask.shape[0], -1, N)[:, :, 0]
        # Under autocast SDPA would compute in the compute dtype; the kernel takes one dtype for q, k and v.
        q = q.to(v_all.dtype)
        if cache.backend == "triton":
            # The kernel checks metadata only: no host sync (a pool row always holds the current frame, so
            # the no-valid-slot check of fvkv.ops.pool_attention, a read-back on CUDA, is not needed).
            from fvkv.kernels.pool_attention import pool_attention as kernel

            return kernel(q, k_all, v_all, valid, N)
        return reference.pool_attention(q, k_all, v_all, valid, N)

    def _run_attention_hooks(self, layer: int, q, k_all, v_all, mask) -> None:
        for fn in list(self._attention_hooks.values()):
            fn(layer, q, k_all, v_all, mask)

    def _camera_begin(self, iterations: int) -> None:
        """The camera head starts this frame's ``iterations`` refinement steps."""
        if self.cache is None or not self.frame_open:
            raise RuntimeError(
                "the camera head's cache follows the global layers' cache: run the aggregator "
                "for this frame before the camera head"
            )
        self._camera_iterations = iterations
        self._camera_pending = True

    def _camera_for(self, attn, dtype: torch.dtype) -> CameraFollowerCache:
        if isinstance(self.cache, TokenKVCache):
            raise RuntimeError(
                "policy='token_diversity' bounds the aggregator only: the camera head's cache "
                "follows frame slots, which token-level retention does not have"
            )
        if self._camera_pending:
            iterations = self._camera_iterations
            if (
                self.camera is None
                or self.camera.dtype != dtype
                or self.camera.iterations != iterations
                or self.camera.frames is not self.cache
            ):
                self.camera = CameraFollowerCache(
                    self.cache,
                    self.num_layers - 1,
                    len(self.model.camera_head.trunk),
                    attn.num_heads,
                    attn.head_dim,
                    iterations,
                    dtype,
                )
            self.camera.begin_frame(iterations)
            self._camera_pending = False
        if self.camera is None:
            raise RuntimeError("the cached camera trunk ran outside camera_head.trunk_fn")
        return self.camera


def new_frame_qkv(attn, x: torch.Tensor, pos: torch.Tensor | None, rotate=None):
    """q, k, v of one frame's tokens, with ``q_norm``/``k_norm`` and RoPE applied to this frame alone.

    What the patched attention computes before ``cache.update``: StreamVGGT normalises and rotates the
    whole concatenated cache at every step; positions are the same for every frame, so doing it once per
    frame on the new tokens gives the same keys.

    Parameters
    ----------
    attn : StreamVGGT ``Attention``
        A block's attention module (``qkv``, ``num_heads``, ``head_dim``, ``q_norm``, ``k_norm``, optional
        ``rope``).
    x : Tensor[B, N, C]
        The frame's tokens as the attention module receives them (after the block's ``norm1``).
    pos : LongTensor[B, N, 2] or None
        The tokens' (y, x) positions; None (or a module without ``rope``) skips RoPE.
    rotate : callable, optional
        ``rotate(t) -> t`` in place of ``attn.rope(t, pos)`` (the frame step's RoPE from tables gathered once).

    Returns
    -------
    q : Tensor[B, H, N, D]
        Post-norm, post-RoPE queries (the dtype ``q_norm`` returns: fp32 under bf16 autocast).
    k : Tensor[B, H, N, D]
        Post-norm, post-RoPE keys in ``v``'s dtype.
    v : Tensor[B, H, N, D]
        Values, in the compute dtype.
    """
    B, N, _ = x.shape
    q, k, v = attn.qkv(x).reshape(B, N, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
    q, k = attn.q_norm(q), attn.k_norm(k)
    rope = getattr(attn, "rope", None)
    if rope is not None and rotate is not None:
        q, k = rotate(q), rotate(k)
    elif rope is not None and pos is not None:
        q, k = rope(q, pos), rope(k, pos)
    # Under bf16 autocast k_norm returns fp32 and SDPA would cast to bf16: storing the compute dtype
    # keeps exactly what SDPA receives, at half the size of the fp32 LayerNorm output.
    return q, k.to(v.dtype), v


def finish_attention(attn, out: torch.Tensor, B: int, N: int) -> torch.Tensor:
    """The attention module's output projection of ``out`` [B, H, N, D] -> [B, N, C]."""
    out = out.transpose(1, 2).reshape(B, N, attn.num_heads * attn.head_dim)
    out = attn.proj(out)
    drop = getattr(attn, "proj_drop", None)
    return drop(out) if drop is not None else out


def _global_forward(handle: StreamVGGTHandle, layer: int):
    def forward(self, x, pos=None, attn_mask=None, past_key_values=None, use_cache=False):
        if not use_cache:
            return type(self).forward(
                self, x, pos=pos, attn_mask=attn_mask, past_key_values=past_key_values, use_cache=use_cache
            )
        B, N, _ = x.shape
        q, k, v = new_frame_qkv(self, x, pos)
        out, (k_all, v_all) = handle.cached_attention(layer, q, k, v, new_stream=past_key_values is None)
        P = handle.cache.cfg.num_slots
        view = (k_all.view(B, self.num_heads, P, N, self.head_dim), v_all.view(B, self.num_heads, P, N, self.head_dim))
        return finish_attention(self, out, B, N), view

    return forward


def _camera_forward(handle: StreamVGGTHandle, block: int):
    def forward(self, x, pos=None, attn_mask=None, past_key_values=None, use_cache=False):
        if not use_cache:
            return type(self).forward(
                self, x, pos=pos, attn_mask=attn_mask, past_key_values=past_key_values, use_cache=use_cache
            )
        B, N, _ = x.shape
        if N != 1:
            raise ValueError(f"the cached camera head expects one pose token per frame, got {N}")
        q, k, v = new_frame_qkv(self, x, pos)
        k_all, v_all, mask = handle._camera_for(self, v.dtype).update(block, k, v)
        out = F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=mask)
        H, D = self.num_heads, self.head_dim
        return finish_attention(self, out, B, N), (k_all.view(B, H, -1, 1, D), v_all.view(B, H, -1, 1, D))

    return forward


def _trunk_fn(handle: StreamVGGTHandle, head):
    original = type(head).trunk_fn

    def trunk_fn(self, pose_tokens, num_iterations, past_key_values_camera, use_cache):
        if use_cache:
            handle._camera_begin(num_iterations)
            past_key_values_camera = list(past_key_values_camera or [None] * len(self.trunk))
        return original(self, pose_tokens, num_iterations, past_key_values_camera, use_cache)

    return trunk_fn


def apply_fvkv_to_streamvggt(model, retention: RetentionOptions | None = None, **overrides) -> StreamVGGTHandle:
    """Patch ``model`` (a StreamVGGT) in place to use a bounded frame-level cache.

    Parameters
    ----------
    model : StreamVGGT
        Anything laid out like StreamVGGT: ``aggregator.global_blocks[i].attn`` and ``camera_head.trunk``.
    retention : RetentionOptions, optional
        Budget and policy (default ``RetentionOptions()``: M = 16, k-center). It must be bounded: the pool
        is allocated at the first frame, before the stream's length is known, so
        ``RetentionOptions.unbounded()`` raises ``ValueError`` here; pass ``retention.for_length(n)`` for
        a stream of ``n`` frames, or hand the unbounded options to :func:`stream`, which resolves them
        from the frames' length.
    **overrides
        :class:`fvkv.RetentionOptions` fields applied on top of ``retention`` (``mid_capacity=16,
        num_anchors=4``, ``policy``, ``recent``, ``backend``, ...). The shapes, batch size and dtype are
        inferred from the model and the first frame: passing them raises ``ValueError``; an unknown name
        raises ``TypeError``.

    Returns
    -------
    StreamVGGTHandle
        ``handle.cache`` is the global layers' cache once the first frame has run. Applying again with equal
        options (compared as ``RetentionOptions``) returns the same handle; other options raise ``ValueError``
        (revert first).
    """
    return apply_resolved(model, resolve_adapter_retention(retention, overrides))


def apply_resolved(model, options: RetentionOptions) -> StreamVGGTHandle:
    """:func:`apply_fvkv_to_streamvggt` with options already resolved (package-internal: a run resolves once)."""
    if options.is_unbounded:
        raise ValueError(
            "retention is unbounded, but the adapter allocates its pool at the first frame, before "
            "the stream's length is known: pass retention.for_length(n) for a stream of n frames, "
            "or call stream(model, frames, retention=...) with frames whose length is known"
        )
    existing = StreamVGGTHandle.reusable(model, (options,))
    if existing is not None:
        return existing
    _check_layout(model)
    handle = StreamVGGTHandle(model, options)
    for layer, block in enumerate(model.aggregator.global_blocks):
        handle.patch_method(block.attn, "forward", _global_forward(handle, layer))
    for idx, block in enumerate(model.camera_head.trunk):
        handle.patch_method(block.attn, "forward", _camera_forward(handle, idx))
    handle.patch_method(model.camera_head, "trunk_fn", _trunk_fn(handle, model.camera_head))
    handle.attach()
    return handle


def revert_fvkv(model) -> None:
    """Undo :func:`apply_fvkv_to_streamvggt`: the model's modules are exactly as before (no-op if unpatched)."""
    revert_adapter(model, StreamVGGTHandle)


def fvkv_streamvggt(
    model, retention: RetentionOptions | None = None, **overrides
) -> contextlib.AbstractContextManager[StreamVGGTHandle]:
    """``with fvkv_streamvggt(model, mid_capacity=16) as handle: ...`` patches for the block, then reverts.

    ``retention`` and ``overrides`` as in :func:`apply_fvkv_to_streamvggt`. A model already patched with equal
    options is used as it is and stays patched after the block (the block reverts only what it patched).
    """
    return patching(StreamVGGTHandle, apply_fvkv_to_streamvggt, model, retention, **overrides)


def patched_handle(model) -> StreamVGGTHandle | None:
    """The handle of a patched model, or None."""
    return StreamVGGTHandle.of(model)
