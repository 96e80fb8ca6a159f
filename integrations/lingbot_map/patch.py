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

from fvkv._validate import integer
from fvkv.cache import FrameKVCache
from fvkv.config import FrameKVConfig, FrameStats
from fvkv.integrations._adapter import AdapterHandle, patching, revert_adapter
from fvkv.integrations.lingbot_map.camera import CameraPool, camera_forward, camera_mask, write_and_attend
from fvkv.integrations.lingbot_map.compile import GlobalParts
from fvkv.integrations.lingbot_map.options import LingBotOptions, split_options
from fvkv.integrations.lingbot_map.tiers import SideTiers
from fvkv.options import RetentionOptions
from fvkv.policies import FRAME, storage_kind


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
    frames_run : int
        Frames run since the stream started, stored or not (the next frame's index in the stream).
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
        self.frames_run = 0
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
        self.frames_run = 0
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
        self.frames_run += 1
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

    # -- resuming a stream
    #: The ``"format"`` and ``"version"`` of :meth:`state_dict`'s result.
    STATE_FORMAT, STATE_VERSION = "fvkv.lingbot_map.handle", 1

    def state_dict(self) -> dict:
        """Everything a stream needs to continue, as copies: resume it with :meth:`load_state_dict`.

        Take it between frames (after a frame's result came back; after the scale phase, not inside it).

        Returns
        -------
        dict
            ``format``, ``version``, ``model`` (the model's fingerprint), ``retention`` and ``options`` (the
            stream-defining fields); ``stored``: frames stored (LingBot-Map's frame count); ``frames``: frames run,
            stored or not (the next frame is frame ``frames``); ``cache``: the frame pool's
            ``FrameKVCache.state_dict()``; ``tiers``: the fixed tier, the special-token ring and their counters;
            ``camera``: the bounded camera head's entries; ``host``: the host model's own counters (the aggregator's
            ``total_frames_processed`` and the camera head's ``frame_idx``, which place the 3-D RoPE positions) and,
            with ``camera="host"``, the camera head's own cache. ``cache``, ``tiers`` and ``camera`` are None before
            the stream's first frame (``camera`` also without a bounded camera head).

        Raises
        ------
        RuntimeError
            Inside an open frame.
        """
        import dataclasses

        from fvkv.integrations._resume import model_fingerprint, retention_state

        if self.frame_open:
            raise RuntimeError("state_dict() inside an open frame: take it between frames (after handle.end_frame)")
        tiers = self.tiers
        return {
            "format": self.STATE_FORMAT,
            "version": self.STATE_VERSION,
            "model": model_fingerprint(self.model),
            "retention": retention_state(self.retention),
            "options": dataclasses.asdict(self.options),
            "stored": self.stored,
            "frames": self.frames_run,
            "cache": None if self.cache is None else self.cache.state_dict(),
            "tiers": None if tiers is None else tiers.state_dict(),
            "camera": None if self.camera is None else {"k": self.camera.k.clone(), "v": self.camera.v.clone()},
            "host": _host_state(self.model, self.options.camera == "host"),
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue the stream :meth:`state_dict` snapshotted (the model's own counters included).

        Everything is checked before anything changes (format, fingerprint, options, every tensor's shape, dtype
        and values), so a load that raises leaves the handle and the model as they were. Call it between frames,
        then go on calling the model frame by frame as LingBot-Map's streaming loop does (without
        ``clean_kv_cache()``, which starts a new stream).

        Raises
        ------
        TypeError, ValueError
            Naming what is missing, malformed or made for another model, other options or other shapes.
        RuntimeError
            Inside an open frame.
        """
        import dataclasses

        from fvkv.integrations._resume import cache_for_state, check_handle_state

        keys = {"format", "version", "model", "retention", "options", "stored", "frames", "cache", "tiers", "camera"}
        check_handle_state(state, kind=self.STATE_FORMAT, version=self.STATE_VERSION, keys=keys | {"host"},
                           model=self.model, retention=self.retention, frame_open=self.frame_open)  # fmt: skip
        if state["options"] != dataclasses.asdict(self.options):
            diff = sorted(k for k, v in dataclasses.asdict(self.options).items() if state["options"].get(k) != v)
            raise ValueError(f"state was made with other LingBot-Map options (differs in {diff})")
        stored, frames = state["stored"], state["frames"]
        for name, value in (("stored", stored), ("frames", frames)):
            integer(f"state[{name!r}]", value, minimum=0)
        if frames < stored:
            raise ValueError(f"state['frames'] ({frames}) counts fewer frames than state['stored'] ({stored})")
        host = _checked_host_state(self.model, state["host"], self.options.camera == "host")
        if state["cache"] is None:
            if state["tiers"] is not None or state["camera"] is not None or stored or frames:
                raise ValueError("state has no cache but tiers, a camera or stored frames: not made by state_dict()")
            self.reset()
            _load_host_state(self.model, host)
            return
        cache = cache_for_state(self.cache, state["cache"], self.retention, self.model)
        device = cache.device
        cfg = cache.cfg
        tiers = self.tiers if cache is self.cache and self.tiers is not None else self._new_tiers(cfg, device)
        tiers.check_state_dict(state["tiers"])
        if stored < tiers.F and stored != state["tiers"]["fixed_count"]:
            raise ValueError(f"state['stored'] ({stored}) disagrees with the fixed tier's count")
        camera = self._camera_for_state(state["camera"], cfg, device)
        cache.load_state_dict(state["cache"])  # validates the whole cache state first: nothing changed if it raises
        tiers.load_state_dict(state["tiers"])  # checked above: cannot raise now
        if camera is not None:
            camera.k.copy_(state["camera"]["k"])
            camera.v.copy_(state["camera"]["v"])
        _load_host_state(self.model, host)
        self.cache, self.tiers, self.camera = cache, tiers, camera
        self._shapes = (
            cfg.batch_size,
            cfg.tokens_per_frame,
            cfg.num_heads,
            cfg.head_dim,
            cfg.dtype,
            torch.device(device),
        )
        self.stored, self.frames_run = stored, frames
        self.frame_open = False
        self._pending = []

    def _camera_for_state(self, camera_state, cfg: FrameKVConfig, device) -> CameraPool | None:
        """The camera pool ``camera_state`` loads into (reused when it matches, else made), checked; or None."""
        if camera_state is None:
            return None
        if not isinstance(camera_state, dict) or set(camera_state) != {"k", "v"}:
            raise ValueError("state['camera'] must be {'k': Tensor, 'v': Tensor} (a bounded camera pool), or None")
        k = camera_state["k"]
        if not isinstance(k, torch.Tensor) or k.dim() != 6 or not k.dtype.is_floating_point:
            raise ValueError("state['camera']['k'] must be a float tensor [I, J, B, H, S, D]")
        I, J, B, H, S, D = k.shape
        F_, P = self.options.scale_frames, cfg.num_slots
        if (B, S) != (cfg.batch_size, F_ + P):
            raise ValueError(
                f"state['camera'] holds {S} frame slots of {B} lanes; this stream has {F_ + P} of {cfg.batch_size}"
            )
        pool = self.camera
        if pool is None or tuple(pool.k.shape) != tuple(k.shape) or pool.k.dtype != k.dtype:
            pool = CameraPool(I, J, B, H, D, F_, P, k.dtype, device)
        for name in ("k", "v"):
            value = camera_state[name]
            if not isinstance(value, torch.Tensor) or value.shape != k.shape or value.dtype != k.dtype:
                raise ValueError(f"state['camera'][{name!r}] must be a {k.dtype} tensor of shape {list(k.shape)}")
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"state['camera'][{name!r}] holds NaN or inf: the stream it resumes is corrupt")
        return pool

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
        self.tiers = self._new_tiers(cfg, device)
        self.stored = 0

    def _new_tiers(self, cfg: FrameKVConfig, device) -> SideTiers:
        """The fixed tier and special-token ring beside a frame pool of configuration ``cfg``."""
        opts = self.options
        n_special = int(self.model.aggregator.num_special_tokens)
        index = slice(0, 1) if opts.special_tokens == "camera" else slice(0, n_special)
        ring = 0 if opts.special_tokens == "none" else opts.special_capacity
        B, N, H, D = cfg.batch_size, cfg.tokens_per_frame, cfg.num_heads, cfg.head_dim
        return SideTiers(self.num_layers, B, H, N, D, opts.scale_frames, index, ring, cfg.num_slots, cfg.dtype, device)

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
        self.frames_run = frames
        self._pending = []
        self.frame_open = False


#: The host model's counters a resumed stream needs: (module path, attribute).
_HOST_COUNTERS = (("aggregator", "total_frames_processed"), ("camera_head", "frame_idx"))


def _host_state(model, host_camera: bool) -> dict:
    """The host model's own stream counters (None where the model has none) and, with ``camera="host"``, its
    camera head's cache (copied)."""
    out = {}
    for owner, name in _HOST_COUNTERS:
        value = getattr(getattr(model, owner, None), name, None)
        out[name] = None if value is None else int(value)
    head = getattr(model, "camera_head", None)
    cache = getattr(head, "kv_cache", None) if host_camera else None
    out["camera_kv_cache"] = (
        None
        if cache is None
        else [{k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in d.items()} for d in cache]
    )
    return out


def _checked_host_state(model, host, host_camera: bool) -> dict:
    """``host`` (a state's ``"host"`` entry) checked against ``model``'s counters; returned as it is."""
    if not isinstance(host, dict) or set(host) != {name for _, name in _HOST_COUNTERS} | {"camera_kv_cache"}:
        raise ValueError("state['host'] must hold the host model's counters, as state_dict() writes them")
    for owner, name in _HOST_COUNTERS:
        has = getattr(getattr(model, owner, None), name, None) is not None
        value = host[name]
        if has != (value is not None):
            raise ValueError(
                f"state['host'][{name!r}] is {value!r}, but this model {'has' if has else 'has no'} {owner}.{name}"
            )
        integer(f"state['host'][{name!r}]", value, minimum=0, allow_none=True)
    cache = host["camera_kv_cache"]
    if cache is not None and (
        not host_camera or not isinstance(cache, list) or not all(isinstance(d, dict) for d in cache)
    ):
        raise ValueError("state['host']['camera_kv_cache'] must be the camera head's own cache (camera='host' only)")
    if cache is not None:
        for d in cache:
            for k, v in d.items():
                if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all()):
                    raise ValueError(f"state['host']['camera_kv_cache'] holds NaN or inf in {k!r}")
    return host


def _load_host_state(model, host: dict) -> None:
    """Set the host model's counters (and camera cache) from a checked ``host`` entry."""
    for owner, name in _HOST_COUNTERS:
        if host[name] is not None:
            setattr(getattr(model, owner), name, host[name])
    head = getattr(model, "camera_head", None)
    if host["camera_kv_cache"] is not None:
        device = next(model.parameters()).device
        head.kv_cache = [
            {k: v.to(device, copy=True) if isinstance(v, torch.Tensor) else v for k, v in d.items()}
            for d in host["camera_kv_cache"]
        ]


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
    if storage_kind(options.policy) != FRAME:
        raise ValueError(f"policy={options.policy!r} is token-level; the LingBot-Map adapter keeps whole frames")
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
