"""A bounded cache for LingBot-Map's camera head that remembers the frames the global layers retain.

LingBot-Map's ``CameraCausalHead`` keeps, per refinement iteration ``i`` and trunk block ``j``, one key/value
per stored frame, and never evicts (its eviction rule skips one-token frames): iteration ``i`` of frame ``t``
attends to iteration ``i`` of every stored frame and to itself. Here those entries live in a static pool
``[I, J, B, H, F + P, D]``: slot ``f < F`` holds fixed-tier frame ``f``, slot ``F + s`` the frame in slot
``s`` of the last global layer's :class:`fvkv.FrameKVCache`, so the camera head remembers exactly the scale
frames and the frames that layer retains, and attends through one key mask per frame, without copies.
"""

from __future__ import annotations

import sys

import torch
import torch.nn.functional as F


class CameraPool:
    """Static K/V of the camera trunk (see the module docstring).

    Parameters
    ----------
    iterations, blocks, batch_size, num_heads, head_dim, fixed_frames, pool_slots : int
        I, J, B, H, D, F, P.
    dtype : torch.dtype
    device : torch.device
    """

    def __init__(self, iterations, blocks, batch_size, num_heads, head_dim, fixed_frames, pool_slots, dtype, device):
        I, J, B, H, D, S = iterations, blocks, batch_size, num_heads, head_dim, fixed_frames + pool_slots
        self.F = fixed_frames
        self.k = torch.zeros(I, J, B, H, S, D, dtype=dtype, device=device)
        self.v = torch.zeros_like(self.k)
        self.mask = torch.zeros(B, 1, 1, S, dtype=torch.bool, device=device)
        self.rows = torch.arange(B, device=device)
        self.slots = torch.arange(S, device=device)

    def nbytes(self) -> int:
        return self.k.nbytes + self.v.nbytes

    def matches(self, iterations, blocks, batch_size, num_heads, head_dim, dtype) -> bool:
        I, J, B, H, _, D = self.k.shape
        return (I, J, B, H, D, self.k.dtype) == (iterations, blocks, batch_size, num_heads, head_dim, dtype)


def camera_forward(handle, block: int):
    """The patched ``forward`` of camera trunk block ``block``'s ``CausalAttention`` (cached path only)."""

    def forward(self, x, block_mask=None, pos=None, kv_cache=None, enable_3d_rope=False, **kwargs):
        if kv_cache is None:
            return type(self).forward(
                self, x, block_mask=block_mask, pos=pos, kv_cache=kv_cache, enable_3d_rope=enable_3d_rope, **kwargs
            )
        B, S, _ = x.shape
        H, D = self.num_heads, self.head_dim
        q, k, v = self.qkv(x).reshape(B, S, 3, H, D).permute(2, 0, 3, 1, 4).unbind(0)
        gate = self.gate_proj(x).reshape(B, S, H, D).permute(0, 2, 1, 3) if self.gate_proj is not None else None
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and not enable_3d_rope:
            q, k = self.rope(q, pos), self.rope(k, pos)
        elif enable_3d_rope and pos is not None:
            apply = sys.modules[type(self).__module__].apply_rotary_emb
            q, k = apply(q, pos), apply(k, pos)
        head = handle.model.camera_head
        it = next(n for n, d in enumerate(head.kv_cache) if d is kv_cache)
        pool = handle._camera_pool(len(head.kv_cache), len(head.trunk), B, H, D, v.dtype, x.device)
        if it == 0 and block == 0:
            handle._camera_begin(pool)
        out = handle._camera_attend(pool, it, block, q, k.to(v.dtype), v)
        if gate is not None:
            out = out * torch.sigmoid(gate)
        out = self.proj(out.transpose(1, 2).reshape(B, S, H * D))
        return self.proj_drop(out)

    return forward


def write_and_attend(pool: CameraPool, it: int, block: int, q, k, v, where: str, stored: int, cache, layer: int):
    """Store this call's camera entries of one (iteration, block) and attend (``where`` as the aggregator's call).

    ``where`` is ``"block"`` (the scale phase: all frames at once, attending to each other), ``"fixed"`` (a
    scale frame alone, slot ``stored``) or ``"pool"`` (slot ``F + write slot`` of ``cache``'s ``layer``).
    """
    kp, vp = pool.k[it, block], pool.v[it, block]  # [B, H, F + P, D]
    if where == "block":
        S = k.shape[2]
        fixed = min(S, pool.F)
        kp[:, :, :fixed], vp[:, :, :fixed] = k[:, :, :fixed], v[:, :, :fixed]
        if S > fixed:  # frames past the scale frames went to the pool frame by frame: find their slots
            frames = cache.slot_frames(layer)  # [B, P], pool stream indices, -1 for empty
            valid = (frames >= 0) & (frames < S - fixed)
            src = (frames.clamp(min=0) + fixed)[:, None, :, None].expand(-1, k.shape[1], -1, k.shape[3])
            keep = valid[:, None, :, None]
            kp[:, :, pool.F :] = torch.where(keep, torch.gather(k, 2, src), kp[:, :, pool.F :])
            vp[:, :, pool.F :] = torch.where(keep, torch.gather(v, 2, src), vp[:, :, pool.F :])
        return F.scaled_dot_product_attention(q, k, v)
    if where == "fixed":
        kp[:, :, stored], vp[:, :, stored] = k[:, :, 0], v[:, :, 0]
    else:
        slots = pool.F + cache.write_slots(layer)
        kp[pool.rows, :, slots], vp[pool.rows, :, slots] = k[:, :, 0], v[:, :, 0]
    return F.scaled_dot_product_attention(q, kp, vp, attn_mask=pool.mask)


def camera_mask(pool: CameraPool, where: str, fixed_visible: int, cache, layer: int) -> None:
    """Fill ``pool.mask`` for the current frame: the visible fixed slots, and the pool slots the layer holds."""
    pool.mask.zero_()
    pool.mask[..., :fixed_visible] = True
    if where == "pool":
        pool.mask[:, 0, 0, pool.F :] = cache.slot_occupied(layer)
