"""The two tiers LingBot-Map adds around fvkv's frame pool: its scale frames and the special tokens of evicted frames.

LingBot-Map keeps the first ``F`` frames of a stream ("scale frames") for good, and keeps the special tokens
(camera, registers, scale token) of every frame that leaves its window. fvkv keeps the frames in between in a
:class:`fvkv.FrameKVCache`; this module holds, per global layer, in static buffers allocated once:

- the fixed tier ``[L, B, H, F*N, D]``: the scale frames, written once, never evicted;
- the special ring ``[L, B, H, R*n, D]``: the ``n`` special tokens (all of them, or the camera token only) of
  the last ``R`` frames the pool evicted. Up to ``R`` evictions it holds exactly what LingBot-Map would;
  after that the oldest entry is overwritten (FIFO), so memory and attention length stay constant.

:meth:`SideTiers.attend` attends to ring, fixed tier and the pool view: while anything is masked, through one
SDPA over a copy of the three in a static buffer; once every tier is full, through :func:`split_attention`,
which attends to [ring | fixed] and to the pool separately and merges them by log-sum-exp, so the pool is
never copied. Fill levels are host integers (the pool's evictions are known on the host: one per frame once
the pool is full), so the masks are built without reading anything back from the device; the ring's next
entry and its valid keys are device tensors too, which a captured frame step (a CUDA graph) advances itself.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fvkv.cache import FrameKVCache


class SideTiers:
    """Fixed tier and special-token ring of every global layer (see the module docstring).

    Parameters
    ----------
    num_layers, batch_size, num_heads, tokens_per_frame, head_dim : int
        L, B, H, N, D of the global layers' keys.
    fixed_frames : int
        F, scale frames kept for good (0: no fixed tier).
    special_index : slice
        Which of a frame's tokens are its kept special tokens (``slice(0, 1)`` for the camera token,
        ``slice(0, n_special)`` for all of them).
    special_frames : int
        R, evicted frames whose special tokens are kept (0: none).
    pool_slots : int
        P, slots of the fvkv pool the attention also reads.
    dtype : torch.dtype
    device : torch.device
    split_attention : bool
        Once every tier is full, attend to the side tiers and to the pool separately and merge the two by their
        log-sum-exp (no copy of the pool); otherwise, and while anything is masked, copy the three into one
        buffer for one SDPA. Used where torch exposes an SDPA that returns the log-sum-exp (CPU, CUDA).
    """

    def __init__(
        self,
        num_layers: int,
        batch_size: int,
        num_heads: int,
        tokens_per_frame: int,
        head_dim: int,
        fixed_frames: int,
        special_index: slice,
        special_frames: int,
        pool_slots: int,
        dtype: torch.dtype,
        device: torch.device,
        split_attention: bool = True,
    ):
        L, B, H, N, D = num_layers, batch_size, num_heads, tokens_per_frame, head_dim
        self.N, self.F, self.R = N, fixed_frames, special_frames
        self.special_index = special_index
        self.n_special = len(range(N)[special_index]) if special_frames else 0
        zeros = dict(dtype=dtype, device=device)
        T_fixed, T_ring, T_pool = fixed_frames * N, special_frames * self.n_special, pool_slots * N
        # Ring and fixed tier share one allocation per layer, [ring | fixed]: one key tensor besides the pool.
        self.side_k = torch.zeros(L, B, H, T_ring + T_fixed, D, **zeros)
        self.side_v = torch.zeros_like(self.side_k)
        self.ring_k, self.fixed_k = self.side_k[:, :, :, :T_ring], self.side_k[:, :, :, T_ring:]
        self.ring_v, self.fixed_v = self.side_v[:, :, :, :T_ring], self.side_v[:, :, :, T_ring:]
        self.fixed_count = 0  # scale frames stored
        self.ring_count = 0  # evictions captured (the ring holds min(ring_count, R) of them)
        # Per layer and lane, where the next eviction goes and which ring keys hold one, on the device: with
        # anchors a frame may leave the pool before it is full (which the host does not know without a read-back),
        # and a captured frame step (a CUDA graph, which replays none of this Python) must advance them itself.
        i64 = dict(dtype=torch.long, device=device)
        self._ring_next = torch.zeros(L, B, **i64)
        self._ring_valid = torch.zeros(L, B, T_ring, dtype=torch.bool, device=device)
        self._entry_offsets = torch.arange(self.n_special, **i64)
        self._special_tokens = torch.arange(N, **i64)[special_index]  # [n]: token index of each kept special
        self._index_layer = torch.arange(L, **i64)[:, None, None]  # [L, 1, 1]
        self._index_lane = torch.arange(B, **i64)[None, :, None]  # [1, B, 1]
        self._slots_before = torch.zeros(L, B, pool_slots, **i64)  # slot_frame before end_frame
        self._write_before = torch.zeros(L, B, **i64)  # write_slot before end_frame
        self.split_attention = split_attention and _lse_attention_op(device) is not None
        # Every slot valid: what the pool kernel reads once the pool is full (the split path's only case).
        self._pool_valid = torch.ones(B, pool_slots, dtype=torch.bool, device=device)
        self.T = T_ring + T_fixed + T_pool
        self._segments = (T_ring, T_fixed, T_pool)
        self._buf_k = torch.zeros(B, H, self.T, D, **zeros)  # the attention input, reused by every layer
        self._buf_v = torch.zeros_like(self._buf_k)
        self._mask = torch.zeros(B, 1, 1, self.T, dtype=torch.bool, device=device)
        self._rows = torch.arange(B, device=device)

    @property
    def dtype(self) -> torch.dtype:
        return self.fixed_k.dtype

    def nbytes(self) -> int:
        """Bytes of the fixed tier, the ring and the attention buffer (constant for the stream)."""
        return sum(t.nbytes for t in (self.side_k, self.side_v, self._buf_k, self._buf_v))

    def reset(self) -> None:
        self.fixed_count = 0
        self.ring_count = 0
        self._ring_next.zero_()
        self._ring_valid.zero_()

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """The tiers' stream state as copies: keys and values ``side_k``, ``side_v`` [L, B, H, T_ring + T_fixed, D],
        the counters and the ring's device bookkeeping (the attention buffers are rebuilt at every layer)."""
        return {
            "side_k": self.side_k.clone(),
            "side_v": self.side_v.clone(),
            "fixed_count": self.fixed_count,
            "ring_count": self.ring_count,
            "ring_next": self._ring_next.clone(),
            "ring_valid": self._ring_valid.clone(),
        }

    def check_state_dict(self, state) -> None:
        """Raise ``TypeError``/``ValueError`` naming the key unless ``state`` is a :meth:`state_dict` of tiers of this
        shape (counters in range, ring positions below R, finite keys and values); nothing is changed."""
        keys = {"side_k", "side_v", "fixed_count", "ring_count", "ring_next", "ring_valid"}
        if not isinstance(state, dict) or set(state) != keys:
            got = sorted(map(str, state)) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"state['tiers'] must have the keys {sorted(keys)}, got {got}")
        targets = {
            "side_k": self.side_k,
            "side_v": self.side_v,
            "ring_next": self._ring_next,
            "ring_valid": self._ring_valid,
        }
        for name, target in targets.items():
            value = state[name]
            if not isinstance(value, torch.Tensor) or value.shape != target.shape or value.dtype != target.dtype:
                got = (
                    f"a {value.dtype} tensor of shape {list(value.shape)}" if isinstance(value, torch.Tensor) else value
                )
                raise ValueError(
                    f"state['tiers'][{name!r}] must be a {target.dtype} tensor of shape {list(target.shape)}, got {got}"
                )
        for name in ("side_k", "side_v"):
            if not bool(torch.isfinite(state[name]).all()):
                raise ValueError(f"state['tiers'][{name!r}] holds NaN or inf: the stream it resumes is corrupt")
        ring = state["ring_next"]
        if ring.numel() and (int(ring.min()) < 0 or int(ring.max()) >= max(self.R, 1)):
            raise ValueError(f"state['tiers']['ring_next'] must hold ring positions in [0, {max(self.R, 1)})")
        for name, high in (("fixed_count", self.F), ("ring_count", None)):
            value = state[name]
            if (
                isinstance(value, bool)
                or not isinstance(value, int)
                or value < 0
                or (high is not None and value > high)
            ):
                bound = f"in [0, {high}]" if high is not None else ">= 0"
                raise ValueError(f"state['tiers'][{name!r}] must be an int {bound}, got {value!r}")

    def load_state_dict(self, state: dict) -> None:
        """Copy a :meth:`state_dict` in (in place), checked first: a load that raises changes nothing."""
        self.check_state_dict(state)
        self.side_k.copy_(state["side_k"])
        self.side_v.copy_(state["side_v"])
        self._ring_next.copy_(state["ring_next"])
        self._ring_valid.copy_(state["ring_valid"])
        self.fixed_count, self.ring_count = state["fixed_count"], state["ring_count"]

    # ------------------------------------------------------------------ writes
    def write_fixed(self, layer: int, first: int, k: torch.Tensor, v: torch.Tensor) -> None:
        """Store ``k.shape[2] // N`` frames of one layer into fixed slots ``first, first + 1, ...``.

        k, v : Tensor[B, H, frames*N, D]
        """
        frames = k.shape[2] // self.N
        if first + frames > self.F:
            raise RuntimeError(f"fixed tier overflow: frames {first}..{first + frames - 1} of {self.F} slots")
        lo, hi = first * self.N, (first + frames) * self.N
        self.fixed_k[layer, :, :, lo:hi] = k
        self.fixed_v[layer, :, :, lo:hi] = v

    def before_end_frame(self, cache: FrameKVCache) -> None:
        """Note which frame each slot holds, so that :meth:`capture_evicted` can tell what ``end_frame`` dropped."""
        if self.R:
            state = cache.selection_state
            self._slots_before.copy_(state.slot_frame)
            self._write_before.copy_(state.write_slot)

    def capture_evicted(self, cache: FrameKVCache, *, known: bool) -> None:
        """Keep the special tokens of the frame each layer's pool just dropped (call right after ``end_frame``).

        A frame was dropped where the slot the next frame goes to held one before ``end_frame``
        (:meth:`before_end_frame`), or is the current frame's own (the current frame was not kept); its old
        contents stay there until the next frame is written. Each layer and lane writes its own next ring entry,
        on the device.

        Parameters
        ----------
        known : bool
            Whether the host knows that every layer and lane dropped one (the pool was full): then
            :attr:`ring_count` counts it. Drops before the pool is full (with anchors) reach the ring all the
            same, but the host does not count them, so ``ring_count`` is a lower bound of every layer's fill.
        """
        if not self.R:
            return
        state = cache.selection_state
        write = state.write_slot  # [L, B]: the freed slot, where a frame was dropped
        held = self._slots_before.gather(2, write[..., None])[..., 0] >= 0
        dropped = (held | (write == self._write_before))[..., None]  # [L, B, 1]
        layer, lane = self._index_layer, self._index_lane
        keys = self._ring_next[..., None] * self.n_special + self._entry_offsets  # [L, B, n]
        tokens = self._special_tokens  # [n], beside a slice, so the gathered dims come first: [L, B, n, H, D]
        for ring, pool in ((self.ring_k, cache.k_pool), (self.ring_v, cache.v_pool)):
            evicted = pool[layer, lane, :, write[..., None], tokens]
            ring[layer, lane, :, keys] = torch.where(dropped[..., None, None], evicted, ring[layer, lane, :, keys])
        self._ring_valid[layer, lane, keys] |= dropped
        self._ring_next.copy_((self._ring_next + dropped[..., 0]) % self.R)
        if known:
            self.ring_count += 1

    # ------------------------------------------------------------------ attention
    def _mask_for(self, pool_mask: torch.Tensor | None, current_fixed: int, layer: int) -> torch.Tensor | None:
        """The key mask over [ring | fixed | pool], or None when every key is valid."""
        T_ring, T_fixed, T_pool = self._segments
        ring_valid = min(self.ring_count, self.R) * self.n_special
        fixed_valid = min(self.fixed_count + current_fixed, self.F) * self.N
        if pool_mask is None and ring_valid == T_ring and fixed_valid == T_fixed and T_pool:
            return None
        mask = self._mask
        mask.zero_()
        mask[:, 0, 0, :T_ring] = self._ring_valid[layer]
        mask[..., T_ring : T_ring + fixed_valid] = True
        if T_pool:
            if pool_mask is None:
                mask[..., T_ring + T_fixed :] = True
            else:
                mask[..., T_ring + T_fixed :] = pool_mask
        return mask

    def attend(
        self,
        q: torch.Tensor,
        layer: int,
        pool_k: torch.Tensor | None,
        pool_v: torch.Tensor | None,
        pool_mask: torch.Tensor | None,
        current_fixed: int = 0,
    ) -> torch.Tensor:
        """SDPA of ``q`` over this layer's ring, fixed tier and (optionally) pool view.

        Parameters
        ----------
        q : Tensor[B, H, Nq, D]
        layer : int
        pool_k, pool_v : Tensor[B, H, P*N, D] or None
            What ``FrameKVCache.update`` returned; None while the current frame is itself a fixed-tier frame
            (then the pool holds nothing yet and only ring and fixed tier are attended).
        pool_mask : BoolTensor[B, 1, 1, P*N] or None
            ``cache.attn_mask()``.
        current_fixed : int
            1 when the current frame was just written to the fixed tier (it is visible to itself).

        Returns
        -------
        Tensor[B, H, Nq, D]
        """
        T_ring, T_fixed, T_pool = self._segments
        if pool_k is None:
            # A scale frame streamed alone: only the fixed tier (and an empty ring) exist yet.
            n = min(self.fixed_count + current_fixed, self.F) * self.N
            return F.scaled_dot_product_attention(q, self.fixed_k[layer][:, :, :n], self.fixed_v[layer][:, :, :n])
        mask = self._mask_for(pool_mask, current_fixed, layer)
        if not T_ring and not T_fixed:
            return F.scaled_dot_product_attention(q, pool_k, pool_v, attn_mask=pool_mask)
        if mask is None and self.split_attention:
            return split_attention(
                q, (self.side_k[layer], self.side_v[layer]), (pool_k, pool_v), pool=(self.N, self._pool_valid)
            )
        # While a mask is needed: one copy of the retained keys into a static buffer, since SDPA takes one key
        # tensor and the pool is FrameKVCache's own allocation.
        torch.cat([self.side_k[layer], pool_k], dim=2, out=self._buf_k)
        torch.cat([self.side_v[layer], pool_v], dim=2, out=self._buf_v)
        return F.scaled_dot_product_attention(q, self._buf_k, self._buf_v, attn_mask=mask)


def _lse_attention_op(device):
    """torch's SDPA variant that also returns the log-sum-exp on ``device``'s type, or None."""
    name = "_scaled_dot_product_flash_attention" + ("_for_cpu" if torch.device(device).type == "cpu" else "")
    return getattr(torch.ops.aten, name, None) if torch.device(device).type in ("cpu", "cuda") else None


def split_attention(
    q: torch.Tensor,
    *segments: tuple[torch.Tensor, torch.Tensor],
    pool: tuple[int, torch.Tensor] | None = None,
) -> torch.Tensor:
    """SDPA of ``q`` over the concatenation of ``segments`` (each ``(k, v)`` [B, H, T_i, D]), without concatenating.

    Each segment is attended alone by a kernel that also returns each query's log-sum-exp ``lse_i``, and the
    outputs are merged with weights ``exp(lse_i - max_i lse_i)`` in fp32. The kernel is torch's flash SDPA,
    except for the last segment when ``pool = (N, slot_valid)`` says it is a frame pool (slots of ``N`` tokens,
    ``slot_valid`` [B, P]): that one goes through :func:`fvkv.ops.pool_attention` with ``return_lse`` (on CUDA
    the Triton kernel, whose split of the key range fills the GPU where flash's query tiles alone cannot; on the
    CPU the torch reference). Flash takes fp16/bf16 on CUDA (queries are cast to the keys' dtype, as autocast
    would) and any float dtype on the CPU; anything else falls back to one SDPA over the concatenated keys.

    Returns
    -------
    Tensor[B, H, Nq, D], in the keys' dtype.
    """
    k0 = segments[0][0]
    op = _lse_attention_op(k0.device)
    if op is None or (k0.device.type == "cuda" and k0.dtype not in (torch.float16, torch.bfloat16)):
        keys = torch.cat([k for k, _ in segments], dim=2)
        values = torch.cat([v for _, v in segments], dim=2)
        return F.scaled_dot_product_attention(q.to(k0.dtype), keys, values)
    q = q.to(k0.dtype).contiguous()
    outs, lses = [], []
    for i, (k, v) in enumerate(segments):
        if pool is not None and i == len(segments) - 1:
            out, lse = _pool_lse_attention(q, k, v, *pool)
        else:
            out, lse = op(q, k, v)[:2]
        outs.append(out.float())
        lses.append(lse.float())
    top = torch.stack(lses).amax(dim=0)
    weights = [torch.exp(lse - top)[..., None] for lse in lses]
    total = sum(w * o for w, o in zip(weights, outs))
    return (total / sum(weights)).to(k0.dtype)


def _pool_lse_attention(q, k, v, tokens_per_slot: int, slot_valid) -> tuple[torch.Tensor, torch.Tensor]:
    """Pool attention and its log-sum-exp: the Triton kernel on CUDA (metadata checks only, so no host sync and
    graph-safe), the torch reference elsewhere."""
    from fvkv import reference
    from fvkv.backend import resolve_backend
    from fvkv.ops import POOL_ATTENTION_MAX_HEAD_DIM

    D = q.shape[-1]
    unsupported = None if D <= POOL_ATTENTION_MAX_HEAD_DIM else f"head dim {D} > {POOL_ATTENTION_MAX_HEAD_DIM}"
    if q.device.type == "cuda" and resolve_backend("auto", q.device, unsupported) == "triton":
        from fvkv.kernels.pool_attention import pool_attention

        return pool_attention(q, k, v, slot_valid, tokens_per_slot, return_lse=True)
    return reference.pool_attention(q, k, v, slot_valid, tokens_per_slot, return_lse=True)
