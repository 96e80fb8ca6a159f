"""Patching an installed LingBot-Map model (``GCTStream``) so its global attention uses fvkv's bounded memory.

``apply_fvkv_to_lingbot_map(model, retention, **options)`` replaces, on the model's own module instances:

- ``forward`` of every global block (``SDPABlock`` or ``FlashInferBlock``): q/k/v of the new frame(s), norm and
  RoPE (2-D, or LingBot-Map's 3-D video RoPE when the aggregator passes it) applied once, keys stored in the
  compute dtype; the first ``F`` frames of a stream go to the fixed tier, later ones to a
  :class:`fvkv.FrameKVCache`, the special tokens of what that cache evicts to a bounded ring
  (:mod:`fvkv.integrations.lingbot_map.tiers`);
- ``aggregator._prepare_special_tokens``: the same camera/register/scale token choice as LingBot-Map, from the
  number of frames stored in fvkv's memory rather than the shape of LingBot-Map's own cache;
- ``aggregator.clean_kv_cache``: also starts a new fvkv stream;
- ``aggregator._get_flashinfer_manager``: returns None, so a FlashInfer-built model allocates no paged cache.

- with ``camera="bounded"`` (default), ``forward`` of each camera trunk block's attention: its cache follows the
  frames the last global layer retains (:mod:`fvkv.integrations.lingbot_map.camera`).

LingBot-Map's own ``inference_streaming``, ``forward`` and keyframe switch (``_set_skip_append``) keep working.
``revert_fvkv(model)`` puts back exactly what each instance had.
``docs/lingbot-map.md`` describes the host's cache protocol; LingBot-Map is Apache-2.0 and fvkv contains none
of its code. This module never imports it (the patched functions reach the host's helpers through the model
instance); only :func:`fvkv.integrations.lingbot_map.load_lingbot_map` does, inside the function.
"""

from __future__ import annotations

import contextlib
import sys

import torch
import torch.nn.functional as F

from fvkv.cache import FrameKVCache
from fvkv.config import FrameKVConfig, FrameStats
from fvkv.integrations._adapter import AdapterHandle, patching, revert_adapter
from fvkv.integrations.lingbot_map.camera import CameraPool, camera_forward, camera_mask, write_and_attend
from fvkv.integrations.lingbot_map.compile import GlobalParts
from fvkv.integrations.lingbot_map.options import LingBotOptions, split_options
from fvkv.integrations.lingbot_map.tiers import SideTiers
from fvkv.options import RetentionOptions


def _check_layout(model) -> None:
    """Raise a ``ValueError`` naming what is missing when ``model`` is not laid out like LingBot-Map's GCTStream."""
    agg = getattr(model, "aggregator", None)
    if agg is None:
        raise ValueError("not a LingBot-Map layout: model.aggregator is missing")
    for name in (
        "global_blocks",
        "_prepare_special_tokens",
        "clean_kv_cache",
        "camera_token",
        "scale_token",
        "kv_cache",
    ):
        if not hasattr(agg, name):
            raise ValueError(f"not a LingBot-Map layout: model.aggregator.{name} is missing")
    if not len(agg.global_blocks):
        raise ValueError("not a LingBot-Map layout: model.aggregator.global_blocks is empty")
    for block in agg.global_blocks:
        for name in ("norm1", "ls1", "norm2", "mlp", "ls2", "attn"):
            if not hasattr(block, name):
                raise ValueError(f"not a LingBot-Map layout: a global block has no '{name}'")
        for name in ("qkv", "proj", "num_heads", "head_dim", "q_norm", "k_norm"):
            if not hasattr(block.attn, name):
                raise ValueError(f"not a LingBot-Map layout: a global block's attention has no '{name}'")


def _check_camera_layout(head) -> None:
    """Raise a ``ValueError`` naming what the camera head lacks for ``camera="bounded"``."""
    for name in ("trunk", "kv_cache"):
        if not hasattr(head, name):
            raise ValueError(f"not a LingBot-Map layout: model.camera_head.{name} is missing (or pass camera='host')")
    for block in head.trunk:
        for name in ("qkv", "proj", "proj_drop", "num_heads", "head_dim", "q_norm", "k_norm", "rope", "gate_proj"):
            if not hasattr(getattr(block, "attn", None), name):
                raise ValueError(
                    f"not a LingBot-Map layout: a camera trunk attention has no '{name}' (or pass camera='host')"
                )


class LingBotMapHandle(AdapterHandle):
    """What :func:`apply_fvkv_to_lingbot_map` returns: the memory and frame protocol of a patched model.

    Attributes
    ----------
    model : GCTStream
    retention : RetentionOptions
        The frame pool's budget and policy (bounded).
    options : LingBotOptions
        Fixed tier and special tokens (resolved against the model).
    cache : FrameKVCache or None
        The pool of frames after the scale frames (allocated at the first frame).
    tiers : SideTiers or None
        Fixed tier and special-token ring (allocated at the first frame).
    stored : int
        Frames stored since the stream started (keyframes; LingBot-Map's frame count).
    frame_open : bool
        True between a frame's first global layer and its :meth:`end_frame`.
    parts : GlobalParts
        What each patched global block runs before the cache and after the attention: eager functions, or
        compiled ones during a ``stream(..., compile=...)`` (:mod:`fvkv.integrations.lingbot_map.compile`).
    """

    MARK = "_fvkv_lingbot_handle"

    def __init__(self, model, retention: RetentionOptions, options: LingBotOptions):
        if retention.is_unbounded:
            raise ValueError("retention must be bounded here: call retention.for_length(frames) first")
        super().__init__(model)
        self.retention = retention
        self.options = options
        self.cache: FrameKVCache | None = None
        self.tiers: SideTiers | None = None
        self.num_layers = len(model.aggregator.global_blocks)
        self.stored = 0
        self.frame_open = False
        self._kind = "pool"  # of the open frame: "fixed", "pool" or "block" (a multi-frame call)
        self._keyframe = True
        self._evicts = False
        self._pending: list = []
        self._pending_frames = 0
        self.camera: CameraPool | None = None
        self._shapes: tuple | None = None
        self.parts = GlobalParts()  # the global blocks' segments around the memory; compiled ones while streamed

    # -- frame protocol
    def reset(self) -> None:
        """Start a new stream (the next frame is frame 0)."""
        if self.cache is not None:
            self.cache.reset()
        if self.tiers is not None:
            self.tiers.reset()
        self.stored = 0
        self.frame_open = False
        self._pending = []

    def end_frame(self, stats: FrameStats | None = None) -> None:
        """Close the current frame (selection, eviction, special tokens kept); no-op if none is open.

        ``stats`` feeds the anchor tier (None: the frame is not eligible). A non-keyframe
        (LingBot-Map's ``_skip_append``) is attended but not stored.
        """
        if not self.frame_open:
            return
        self.frame_open = False
        if self._kind == "fixed":
            if self._keyframe:
                self.tiers.fixed_count += 1
                self.stored += 1
        elif self._keyframe:
            self.tiers.before_end_frame(self.cache)
            self.cache.end_frame(stats)
            self.tiers.capture_evicted(self.cache, known=self._evicts)
            self.stored += 1
        else:
            self.cache.restart_frame()

    def nbytes(self) -> int:
        """Bytes of the preallocated memory: frame pool, fixed tier, special ring, attention buffer."""
        parts = (self.cache, self.tiers, self.camera)
        return sum(p.nbytes() for p in parts if p is not None)

    def applied_with(self) -> tuple:
        return (self.retention, self.options)

    # -- called by the patched forwards
    def _open(self, layer: int, frames: int, x: torch.Tensor, v: torch.Tensor, attn) -> None:
        if layer != 0:
            if not self.frame_open:
                raise RuntimeError(f"global layer {layer} ran before global layer 0 in this frame")
            return
        B, N = x.shape[0], x.shape[1] // frames
        if self._shapes is not None and (self.stored or self.frame_open) and N != self._shapes[1]:
            # A new memory here would desynchronise LingBot-Map's own RoPE positions and camera frame index.
            raise ValueError(
                f"a frame of {N} tokens after frames of {self._shapes[1]} in this stream (an image of another "
                "size): every frame of a stream must have one size; call model.clean_kv_cache() to start a new one"
            )
        self.end_frame(None)  # the caller did not close the previous frame: close it now
        self._allocate(B, N, attn.num_heads, attn.head_dim, v.dtype, x.device)
        if frames > 1:
            if self.stored:
                raise RuntimeError(
                    f"a {frames}-frame call after {self.stored} stored frames: LingBot-Map's multi-frame call is "
                    "the scale phase of a new stream; call model.clean_kv_cache() first"
                )
            self._kind = "block"
            self._pending = [None] * self.num_layers
        else:
            self._kind = "fixed" if self.stored < self.options.scale_frames else "pool"
        self._keyframe = not bool(self.model.aggregator.kv_cache.get("_skip_append", False))
        self.frame_open = True

    def _allocate(self, B: int, N: int, H: int, D: int, dtype: torch.dtype, device: torch.device) -> None:
        key = (B, N, H, D, dtype, torch.device(device))
        if self.cache is not None and key == self._shapes:
            return  # every frame of a stream: nothing to build
        self._shapes = key
        cfg = FrameKVConfig.from_retention(
            self.retention, num_layers=self.num_layers, num_heads=H, head_dim=D, tokens_per_frame=N,
            batch_size=B, dtype=dtype,
        )  # fmt: skip
        if self.cache is not None and self.cache.cfg == cfg and self.cache.device == torch.device(device):
            return
        self.cache = FrameKVCache(cfg, device=device)
        opts = self.options
        n_special = int(self.model.aggregator.num_special_tokens)
        index = slice(0, 1) if opts.special_tokens == "camera" else slice(0, n_special)
        ring = 0 if opts.special_tokens == "none" else opts.special_capacity
        self.tiers = SideTiers(
            self.num_layers, B, H, N, D, opts.scale_frames, index, ring, cfg.num_slots, dtype, device
        )
        self.stored = 0

    def _camera_pool(self, iterations: int, blocks: int, B: int, H: int, D: int, dtype, device) -> CameraPool:
        if self.cache is None:
            raise RuntimeError("the camera head ran before the aggregator in this stream")
        F_, P = self.options.scale_frames, self.cache.cfg.num_slots
        pool = self.camera
        if pool is None or not pool.matches(iterations, blocks, B, H, D, dtype) or pool.k.shape[4] != F_ + P:
            self.camera = pool = CameraPool(iterations, blocks, B, H, D, F_, P, dtype, device)
        return pool

    def _camera_begin(self, pool: CameraPool) -> None:
        fixed_visible = self.stored + 1 if self._kind == "fixed" else self.tiers.fixed_count
        camera_mask(pool, self._kind, fixed_visible, self.cache, self.num_layers - 1)

    def _camera_attend(self, pool: CameraPool, it: int, block: int, q, k, v):
        return write_and_attend(pool, it, block, q, k, v, self._kind, self.stored, self.cache, self.num_layers - 1)

    def _finish_block(self) -> None:
        """After the last layer of the scale phase: scale frames counted, the rest fed to the pool frame by frame."""
        frames = self._pending_frames
        fixed = min(frames, self.options.scale_frames)
        self.tiers.fixed_count = fixed
        N = self.cache.cfg.tokens_per_frame
        for j in range(frames - fixed):
            for layer, (k, v) in enumerate(self._pending):
                self.cache.update(k[:, :, j * N : (j + 1) * N], v[:, :, j * N : (j + 1) * N], layer)
            evicts = self.cache.attn_mask() is None
            self.tiers.before_end_frame(self.cache)
            self.cache.end_frame(None)
            self.tiers.capture_evicted(self.cache, known=evicts)
        self.stored = frames
        self._pending = []
        self.frame_open = False


def _rope_3d(attn):
    """LingBot-Map's 3-D RoPE helper, which lives in its attention module; reached through the instance."""
    apply = getattr(sys.modules[type(attn).__module__], "apply_rotary_emb", None)
    if apply is None:
        raise RuntimeError(f"3-D RoPE requested but {type(attn).__module__} has no apply_rotary_emb")
    return apply


def _qkv(block, x: torch.Tensor, pos, enable_3d_rope: bool, parts: GlobalParts):
    """q, k, v [B, H, T, D] of the block input ``x`` [B, T, C]: norm1, q_norm/k_norm and RoPE, as LingBot-Map's
    attention computes them; ``parts.before`` does all but the 3-D RoPE (compiled or not)."""
    rope_2d = getattr(block.attn, "rope", None) is not None and not enable_3d_rope
    # The 3-D positions (complex) never enter the compiled segment, not even as an unused argument.
    q, k, v = parts.before(block, x, pos if rope_2d else None, rope_2d)
    has_rope = getattr(block.attn, "rope", None) is not None
    if has_rope and enable_3d_rope:
        # Eager: its positions are a complex tensor, which inductor does not take as a graph input.
        apply = _rope_3d(block.attn)
        q, k = apply(q, pos), apply(k, pos)
    return q, k.to(v.dtype), v


def _global_forward(handle: LingBotMapHandle, layer: int):
    def forward(
        self,
        x,
        pos=None,
        num_patches=None,
        num_special=None,
        num_frames=None,
        enable_3d_rope=False,
        kv_cache=None,
        global_idx=0,
        num_frame_per_block=1,
        num_frame_for_scale=-1,
        num_register_tokens=4,
    ):
        frames = int(num_frames) if num_frames else 1
        B, T, _ = x.shape
        q, k, v = _qkv(self, x, pos, enable_3d_rope, handle.parts)
        handle._open(layer, frames, x, v, self.attn)
        tiers = handle.tiers
        if handle._kind == "block":
            out = F.scaled_dot_product_attention(q, k, v)  # the scale phase attends to itself, both ways
            N = T // frames
            fixed = min(frames, handle.options.scale_frames)
            if fixed:
                tiers.write_fixed(layer, 0, k[:, :, : fixed * N], v[:, :, : fixed * N])
            handle._pending[layer] = (k[:, :, fixed * N :], v[:, :, fixed * N :])
            if layer == handle.num_layers - 1:
                handle._pending_frames = frames
                handle._finish_block()
        elif handle._kind == "fixed":
            tiers.write_fixed(layer, handle.stored, k, v)
            out = tiers.attend(q, layer, None, None, None, current_fixed=1)
        else:
            k_all, v_all = handle.cache.update(k, v, layer)
            mask = handle.cache.attn_mask()
            if layer == 0:
                handle._evicts = mask is None  # a full pool drops one frame of every layer at end_frame
            out = tiers.attend(q, layer, k_all, v_all, mask)
        return handle.parts.after(self, x, out)

    return forward


def _prepare_special_tokens(handle: LingBotMapHandle):
    def prepare(self, B, S_local, S_global, C, num_frame_for_scale=None):
        # Start of a new model call: the previous frame (if its caller did not close it) is complete.
        handle.end_frame(None)
        _check_rope_tables(handle.model, S_global)
        scale = self.num_frame_for_scale if num_frame_for_scale is None else num_frame_for_scale
        index = torch.arange(handle.stored, handle.stored + S_global, device=self.camera_token.device)
        # LingBot-Map's rule: the first variant of camera and register tokens for frame 0 only; of the scale
        # token for the first max(scale, 1) frames.
        first = index == 0
        parts = [self.camera_token]
        if getattr(self, "num_register_tokens", 0) > 0:
            parts.append(self.register_token)
        chosen = [torch.where(first[:, None, None], p[0, 0], p[0, 1]) for p in parts]
        in_scale = index < max(int(scale), 1)
        chosen.append(torch.where(in_scale[:, None, None], self.scale_token[0, 0], self.scale_token[0, 1]))
        tokens = torch.cat(chosen, dim=1)  # [S, n_special, C]
        return tokens[None].expand(B, -1, -1, -1).reshape(B * S_global, tokens.shape[1], C)

    return prepare


def check_rope_table(rope, first: int, frames: int, owner: str) -> None:
    """Raise a ``ValueError`` when frames ``first .. first + frames - 1`` lie past a 3-D RoPE table.

    LingBot-Map slices each frame's time positions out of a table of ``max_seq_len`` rows (the aggregator's is
    ``max_frame_num``); past its end the slice is empty and its reshape fails with a message that names neither
    the frame nor the setting. ``rope`` None (no 3-D RoPE) passes; ``owner`` names the module in the message.
    """
    rows = getattr(rope, "max_seq_len", None)
    if rows is not None and first + frames > rows:
        raise ValueError(
            f"frame {first + frames - 1} is past {owner}'s 3-D RoPE table ({rows} frames): a longer stream needs "
            f"a model built with a larger table (LingBot-Map's max_frame_num, default 1024, sets the aggregator's)"
        )


def _check_rope_tables(model, frames: int) -> None:
    agg, head = model.aggregator, getattr(model, "camera_head", None)
    rope = getattr(agg, "rope3d", None) if getattr(agg, "enable_3d_rope", False) else None
    check_rope_table(rope, int(getattr(agg, "total_frames_processed", 0)), frames, "the aggregator")
    if head is not None:
        check_rope_table(getattr(head, "rope3d", None), int(getattr(head, "frame_idx", 0)), frames, "the camera head")


def _clean_kv_cache(handle: LingBotMapHandle, aggregator):
    original = type(aggregator).clean_kv_cache

    def clean(self):
        original(self)
        handle.reset()

    return clean


def _no_flashinfer_manager(self, device, dtype, tokens_per_frame=None):
    return None  # fvkv holds the memory: the patched blocks ignore the manager


def apply_fvkv_to_lingbot_map(model, retention: RetentionOptions | None = None, **overrides) -> LingBotMapHandle:
    """Patch ``model`` (a LingBot-Map ``GCTStream``) in place to use fvkv's bounded frame memory.

    Parameters
    ----------
    model : GCTStream
        In eval mode; built with the SDPA (``use_sdpa=True``) or the FlashInfer global blocks.
    retention : RetentionOptions, optional
        The frame pool's budget and policy; default LingBot-Map's budget (``mid_capacity`` = sliding window - 1,
        ``keep_first=False``) with k-center selection. Must be bounded (see :func:`stream` for unbounded).
    **overrides
        :class:`fvkv.RetentionOptions` fields on top of ``retention``, and the :class:`LingBotOptions` fields
        ``scale_frames``, ``special_tokens``, ``special_capacity``, ``camera``. Shapes and dtype are inferred
        (passing them raises ``ValueError``); an unknown name raises ``TypeError``.

    Returns
    -------
    LingBotMapHandle
        Applying again with equal options returns the same handle; other options raise ``ValueError``.
    """
    _check_layout(model)
    if model.training:
        raise ValueError("model is in training mode: call model.eval() before patching (streaming is inference)")
    options, lingbot = split_options(model, retention, overrides)
    if options.is_unbounded:
        raise ValueError(
            "retention is unbounded, but the pool is allocated at the first frame, before the stream's length "
            "is known: pass retention.for_length(n), or call stream(model, frames, retention=...)"
        )
    if options.policy == "token_diversity":
        raise ValueError("policy='token_diversity' is token-level; the LingBot-Map adapter keeps whole frames")
    head = getattr(model, "camera_head", None)
    if lingbot.camera == "bounded" and head is not None:
        _check_camera_layout(head)
    existing = LingBotMapHandle.reusable(model, (options, lingbot))
    if existing is not None:
        return existing
    handle = LingBotMapHandle(model, options, lingbot)
    agg = model.aggregator
    for layer, block in enumerate(agg.global_blocks):
        handle.patch_method(block, "forward", _global_forward(handle, layer))
    handle.patch_method(agg, "_prepare_special_tokens", _prepare_special_tokens(handle))
    handle.patch_method(agg, "clean_kv_cache", _clean_kv_cache(handle, agg))
    if hasattr(agg, "_get_flashinfer_manager"):
        handle.patch_method(agg, "_get_flashinfer_manager", _no_flashinfer_manager)
    if lingbot.camera == "bounded" and head is not None:
        for block, trunk_block in enumerate(head.trunk):
            handle.patch_method(trunk_block.attn, "forward", camera_forward(handle, block))
    handle.attach()
    return handle


def revert_fvkv(model) -> None:
    """Undo :func:`apply_fvkv_to_lingbot_map`: the model's modules are exactly as before (no-op if unpatched)."""
    revert_adapter(model, LingBotMapHandle)


def fvkv_lingbot_map(
    model, retention: RetentionOptions | None = None, **overrides
) -> contextlib.AbstractContextManager[LingBotMapHandle]:
    """``with fvkv_lingbot_map(model, mid_capacity=16) as handle: ...`` patches for the block, then reverts.

    ``retention`` and ``overrides`` as in :func:`apply_fvkv_to_lingbot_map`. A model already patched with equal
    options is used as it is and stays patched after the block (the block reverts only what it patched).
    """
    return patching(LingBotMapHandle, apply_fvkv_to_lingbot_map, model, retention, **overrides)


def patched_handle(model) -> LingBotMapHandle | None:
    """The handle of a patched model, or None."""
    return LingBotMapHandle.of(model)
