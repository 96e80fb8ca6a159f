"""``FrameKVCache.end_frame`` for all layers and streams in one selection launch.

After the prototype partial sums of the new frame (``segment_mean``'s first launch, read straight out of
the pool), one program per group g = (layer, stream) does everything else in registers: finish and store
the prototype, compute its cosine-distance row against the group's P slots and store it as a row and a
column of the distance matrix, register the frame's tier, apply the anchor tier's decision, run the
mid-term policy (k-center farthest-first, FIFO, counter-based random or temporal spacing), free the
evicted slot and pick the slot the next frame goes to. Selections are bit-identical to the torch path
given the same distances; the only float difference is the summation order of the prototype and row.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from fvkv.kernels._launch import device_guard, eager_or_registered, next_pow2
from fvkv.kernels.kcenter import _farthest, masked_argbest
from fvkv.kernels.segment_mean import _TILE_ELEMS, finish_prototype, slot_partials

POLICY_CODES = {"kcenter": 0, "fifo": 1, "random": 2, "temporal": 3}
# Tier codes, as in fvkv.cache (constexpr globals: the only kind a @triton.jit function may read).
_EMPTY = tl.constexpr(0)
_FIRST = tl.constexpr(1)
_ANCHOR = tl.constexpr(2)
_MID = tl.constexpr(3)


@triton.jit
def _hash32(x):
    x = (((x >> 16) ^ x) * 0x45D9F3B) & 0xFFFFFFFF
    x = (((x >> 16) ^ x) * 0x45D9F3B) & 0xFFFFFFFF
    return (x >> 16) ^ x


@triton.jit
def _end_frame_kernel(
    part, proto, dist, slot_frame, slot_tier, write_slot, step, promote, dropped,
    B, count, seed,
    P: tl.constexpr, D: tl.constexpr, R: tl.constexpr, M: tl.constexpr, RESERVE: tl.constexpr,
    KEEP_FIRST: tl.constexpr, POLICY: tl.constexpr, HAS_ANCHORS: tl.constexpr,
    BLOCK_P: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_R: tl.constexpr,
):
    g = tl.program_id(0).to(tl.int64)
    layer = g // B
    stream = g % B
    idx = tl.arange(0, BLOCK_P)
    inside = idx < P
    cols = tl.arange(0, BLOCK_D)
    col_ok = cols < D
    t = tl.load(step).to(tl.int64)
    new = tl.load(write_slot + g).to(tl.int64)
    is_new = idx == new

    # 1. The prototype, finished from the partials exactly as segment_mean finishes it.
    p_new = finish_prototype(part, g, D, count, R, BLOCK_R, BLOCK_D)
    # Every other slot's prototype; the new slot's row is replaced in registers (no store-then-load).
    pmask = inside[:, None] & col_ok[None, :]
    protos = tl.load(proto + (g * P + idx)[:, None] * D + cols[None, :], mask=pmask, other=0.0)
    protos = tl.where(is_new[:, None], p_new[None, :], protos)
    tl.store(proto + (g * P + new) * D + cols, p_new, mask=col_ok)

    # 2. The distance row of the new frame, written as a row and a column of the group's matrix.
    row = 1.0 - tl.sum(protos * p_new[None, :], axis=1)
    dmask = inside[:, None] & inside[None, :]
    dtile = tl.load(dist + g * P * P + idx[:, None] * P + idx[None, :], mask=dmask, other=0.0)
    dtile = tl.where(is_new[:, None], row[None, :], tl.where(is_new[None, :], row[:, None], dtile))
    tl.store(dist + g * P * P + new * P + idx, row, mask=inside)
    tl.store(dist + g * P * P + idx * P + new, row, mask=inside)

    # 3. Register the frame: first frame, or a mid-term candidate (or an anchor, below).
    frames = tl.load(slot_frame + g * P + idx, mask=inside, other=-1).to(tl.int64)
    tiers = tl.load(slot_tier + g * P + idx, mask=inside, other=_EMPTY).to(tl.int32)
    frames = tl.where(is_new, t, frames)
    if KEEP_FIRST:
        new_tier = tl.where(t == 0, _FIRST, _MID)
    else:
        new_tier = _MID
    tiers = tl.where(is_new, new_tier, tiers)
    drop_slot = -1
    if HAS_ANCHORS:
        promoted = tl.load(promote + stream) != 0
        gone = tl.load(dropped + stream).to(tl.int64)
        tiers = tl.where(is_new & promoted, _ANCHOR, tiers)
        drop_mask = inside & (tiers == _ANCHOR) & (frames == gone) & (gone >= 0)
        drop_slot = tl.where(tl.sum(drop_mask.to(tl.int32), axis=0) > 0,
                             tl.argmax(drop_mask.to(tl.int32), axis=0, tie_break_left=True).to(tl.int64), -1)

    # 4. The mid-term policy, over the candidates of this group.
    valid = inside & (tiers == _MID)
    key = tl.where(valid, frames, 9223372036854775807)
    need = tl.sum(valid.to(tl.int32), axis=0) > M
    newer = tl.sum(((frames[None, :] > frames[:, None]) & valid[None, :]).to(tl.int32), axis=1)
    protected = valid & (newer < RESERVE)  # the newest frame and the `recent` newest candidates
    evictable = valid & ~protected
    if POLICY == 0:  # k-center: farthest-first from the new frame, the recent reserve forced first
        avail = valid & ~is_new
        pending = protected & ~is_new
        cover = row
        n_avail = tl.sum(avail.to(tl.int32), axis=0)
        n_pending = tl.sum(pending.to(tl.int32), axis=0)
        for _ in range(1, M):
            if n_pending > 0:
                pick = tl.argmin(tl.where(pending, key, 9223372036854775807), axis=0, tie_break_left=True)
                n_pending -= 1
            else:
                pick = _farthest(avail, cover, key)
            has_pick = n_avail > 0
            hit = (idx == pick) & has_pick
            avail = avail & ~hit
            pending = pending & ~hit
            picked_row = tl.sum(tl.where(idx[:, None] == pick, dtile, 0.0), axis=0)
            cover = tl.where(has_pick, tl.minimum(cover, picked_row), cover)
            n_avail -= has_pick.to(tl.int32)
        evict = masked_argbest(frames.to(tl.float64), avail, key, True)
    elif POLICY == 1:  # fifo: the oldest evictable candidate
        evict = masked_argbest(frames.to(tl.float64), evictable, key, False)
    elif POLICY == 2:  # random: counter-based hash of (seed, step, layer, stream, frame)
        h = _hash32((t * 0x9E3779B1 + seed) & 0xFFFFFFFF)
        h = _hash32(h ^ (layer & 0xFFFFFFFF))
        h = _hash32(h ^ (stream & 0xFFFFFFFF))
        score = _hash32(h ^ (frames & 0xFFFFFFFF))
        evict = masked_argbest(score.to(tl.float64), evictable, key, True)
    else:  # temporal: the candidate whose neighbours in time are closest (the oldest counts from 0)
        earlier = valid[None, :] & (frames[None, :] < frames[:, None])
        later = valid[None, :] & (frames[None, :] > frames[:, None])
        left = tl.max(tl.where(earlier, frames[None, :], 0), axis=1)
        right = tl.min(tl.where(later, frames[None, :], 9223372036854775807), axis=1)
        span = tl.where(right == 9223372036854775807, 9223372036854775807, right - left)
        evict = masked_argbest(span.to(tl.float64), evictable, key, False)
    freed = tl.where(need, evict.to(tl.int64), drop_slot)

    # 5. Free the evicted slot; the next frame goes there, else to the lowest empty slot.
    is_freed = (idx == freed) & (freed >= 0)
    tiers = tl.where(is_freed, _EMPTY, tiers)
    frames = tl.where(is_freed, -1, frames)
    empty = inside & (tiers == _EMPTY)
    first_empty = tl.argmax(empty.to(tl.int32), axis=0, tie_break_left=True).to(tl.int64)
    tl.store(slot_frame + g * P + idx, frames, mask=inside)
    tl.store(slot_tier + g * P + idx, tiers.to(tl.int8), mask=inside)
    tl.store(write_slot + g, tl.where(freed >= 0, freed, first_empty))


def _end_frame_launch(k_pool: torch.Tensor, proto: torch.Tensor, dist: torch.Tensor, slot_frame: torch.Tensor,
                      slot_tier: torch.Tensor, write_slot: torch.Tensor, step: torch.Tensor, promote: torch.Tensor,
                      dropped: torch.Tensor, mid_capacity: int, recent: int, keep_first: bool, policy: int,
                      has_anchors: bool, seed: int) -> None:
    """The launches of :func:`end_frame` (the registered op's body, also called directly when eager)."""
    L, B, H, P, N, D = k_pool.shape
    part = slot_partials(k_pool, write_slot)  # [L*B, R, D]: launch 1, straight out of the pool
    G, R, _ = part.shape
    block_d = next_pow2(D)
    with device_guard(k_pool):
        _end_frame_kernel[(G,)](
            part, proto, dist, slot_frame, slot_tier, write_slot, step, promote.view(torch.uint8), dropped,
            B, float(H * N), seed,
            P=P, D=D, R=R, M=mid_capacity, RESERVE=max(recent, 1), KEEP_FIRST=keep_first, POLICY=policy,
            HAS_ANCHORS=has_anchors, BLOCK_P=next_pow2(P), BLOCK_D=block_d,
            BLOCK_R=min(next_pow2(R), max(1, _TILE_ELEMS // block_d)),
            num_warps=4,
        )
    step.add_(1)


_end_frame_op = torch.library.custom_op("fvkv::end_frame", _end_frame_launch,
                                        mutates_args=("proto", "dist", "slot_frame", "slot_tier", "write_slot",
                                                      "step"))


@_end_frame_op.register_fake
def _(k_pool, proto, dist, slot_frame, slot_tier, write_slot, step, promote, dropped, mid_capacity, recent,
      keep_first, policy, has_anchors, seed):
    return None


def end_frame(cache, promote: torch.Tensor, dropped: torch.Tensor, has_anchors: bool) -> None:
    """Run ``cache``'s selection step for every layer and stream: three launches in all.

    Parameters
    ----------
    cache : fvkv.FrameKVCache
        Its state tensors are updated in place (``proto``, ``dist``, ``slot_frame``, ``slot_tier``,
        ``write_slot``, ``step``).
    promote : BoolTensor[B]
        The anchor tier's decision for the frame (ignored unless ``has_anchors``).
    dropped : LongTensor[B]
        The historical anchor that leaves the tier per stream (-1: none).
    has_anchors : bool
    """
    cfg = cache.cfg
    run = eager_or_registered(_end_frame_op, _end_frame_launch, cache.k_pool)
    run(cache.k_pool, cache.proto, cache.dist, cache.slot_frame, cache.slot_tier, cache.write_slot, cache.step,
        promote, dropped, cfg.mid_capacity, cfg.recent, cfg.keep_first, POLICY_CODES[cfg.policy], has_anchors,
        cfg.seed)
