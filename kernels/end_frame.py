"""``FrameKVCache.end_frame`` for all layers and streams in one selection launch.

After the prototype partial sums of the new frame (``segment_mean``'s first launch, read straight out of
the pool), one program per group g = (layer, stream) does everything else in registers: finish and store
the prototype, compute its cosine-distance row against the group's P slots and store it as a row and a
column of the distance matrix, register the frame's tier, apply the anchor tier's decision, run the
mid-term policy (k-center farthest-first, FIFO, counter-based random or temporal spacing), free the
evicted slot and pick the slot the next frame goes to. Selections are bit-identical to the torch path
given the same distances; the only float difference is the summation order of the prototype and row.

The kernel reads every code and constant of the selection contract from :mod:`fvkv._spec` (tier and policy
codes, the hash of the ``random`` policy) and takes the cache's state as a
:class:`fvkv._selection.SelectionState` and its scalars as a :class:`fvkv._selection.SelectionRule`: it
imports neither the cache nor :mod:`fvkv.ops`.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from fvkv._selection import SelectionRule, SelectionState
from fvkv._spec import (
    END_FRAME_MAX_SLOTS,
    HASH_GOLDEN,
    HASH_MASK32,
    HASH_MUL,
    SEGMENT_MEAN_MAX_HEAD_DIM,
    PolicyCode,
    Tier,
)
from fvkv.kernels._launch import (
    FLOAT_DTYPES,
    check_same_device,
    check_tensor,
    device_guard,
    eager_or_registered,
    next_pow2,
    require,
)
from fvkv.kernels.kcenter import _farthest, masked_argbest
from fvkv.kernels.segment_mean import _TILE_ELEMS, finish_prototype, prototype_floor, slot_partials

# The contract's codes and constants as constexpr globals (the only globals a @triton.jit function may read).
_EMPTY = tl.constexpr(int(Tier.EMPTY))
_FIRST = tl.constexpr(int(Tier.FIRST))
_ANCHOR = tl.constexpr(int(Tier.ANCHOR))
_MID = tl.constexpr(int(Tier.MID))
_KCENTER = tl.constexpr(int(PolicyCode.KCENTER))
_FIFO = tl.constexpr(int(PolicyCode.FIFO))
_RANDOM = tl.constexpr(int(PolicyCode.RANDOM))
_TEMPORAL = tl.constexpr(int(PolicyCode.TEMPORAL))
_MASK32 = tl.constexpr(HASH_MASK32)
_MUL = tl.constexpr(HASH_MUL)
_GOLDEN = tl.constexpr(HASH_GOLDEN)
_NO_KEY = tl.constexpr(2**63 - 1)  # the torch path's "no key" value (torch.iinfo(torch.long).max)

#: Policy codes (``fvkv._spec.PolicyCode`` values) this kernel has a branch for (listed, not derived from the
#: enum: a code added to ``_spec`` before its branch here must be refused, not run the last branch).
KERNEL_POLICIES = frozenset(
    int(code) for code in (PolicyCode.KCENTER, PolicyCode.FIFO, PolicyCode.RANDOM, PolicyCode.TEMPORAL)
)


@triton.jit
def _hash32(x):
    x = (((x >> 16) ^ x) * _MUL) & _MASK32
    x = (((x >> 16) ^ x) * _MUL) & _MASK32
    return (x >> 16) ^ x


@triton.jit
def _end_frame_kernel(
    part,
    proto,
    dist,
    slot_frame,
    slot_tier,
    write_slot,
    step,
    promote,
    dropped,
    B,
    floor,
    seed,
    tie_eps,
    P: tl.constexpr,
    D: tl.constexpr,
    R: tl.constexpr,
    M: tl.constexpr,
    RESERVE: tl.constexpr,
    KEEP_FIRST: tl.constexpr,
    POLICY: tl.constexpr,
    HAS_ANCHORS: tl.constexpr,
    BLOCK_P: tl.constexpr,
    BLOCK_D: tl.constexpr,
    BLOCK_R: tl.constexpr,
):
    g = tl.program_id(0).to(tl.int64)
    layer = g // B
    stream = g % B
    idx = tl.arange(0, BLOCK_P)
    inside = idx < P
    cols = tl.arange(0, BLOCK_D)
    col_ok = cols < D
    t = tl.load(step + stream).to(tl.int64)  # the lane's own frame index
    new = tl.load(write_slot + g).to(tl.int64)
    is_new = idx == new

    # 1. The prototype, finished from the partials exactly as segment_mean finishes it.
    p_new = finish_prototype(part, g, D, floor, R, BLOCK_R, BLOCK_D)
    # Every other slot's prototype; the new slot's row is replaced in registers (no store-then-load).
    pmask = inside[:, None] & col_ok[None, :]
    protos = tl.load(proto + (g * P + idx)[:, None] * D + cols[None, :], mask=pmask, other=0.0)
    protos = tl.where(is_new[:, None], p_new[None, :], protos)
    tl.store(proto + (g * P + new) * D + cols, p_new, mask=col_ok)

    # 2. The distance row of the new frame, written as a row and a column of the group's matrix.
    row = 1.0 - tl.sum(protos * p_new[None, :], axis=1)
    # Within tie_eps of 0 is one direction up to rounding: exactly 0, a tie (reference.snap_ties).
    row = tl.where(tl.abs(row) <= tie_eps, 0.0, row)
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
        drop_slot = tl.where(
            tl.sum(drop_mask.to(tl.int32), axis=0) > 0,
            tl.argmax(drop_mask.to(tl.int32), axis=0, tie_break_left=True).to(tl.int64),
            -1,
        )

    # 4. The mid-term policy, over the candidates of this group.
    valid = inside & (tiers == _MID)
    key = tl.where(valid, frames, _NO_KEY)
    need = tl.sum(valid.to(tl.int32), axis=0) > M
    newer = tl.sum(((frames[None, :] > frames[:, None]) & valid[None, :]).to(tl.int32), axis=1)
    protected = valid & (newer < RESERVE)  # fvkv._spec.protected_newest: the newest frame and `recent` newest
    evictable = valid & ~protected
    if POLICY == _KCENTER:  # k-center: farthest-first from the new frame, the recent reserve forced first
        avail = valid & ~is_new
        pending = protected & ~is_new
        cover = row
        n_avail = tl.sum(avail.to(tl.int32), axis=0)
        n_pending = tl.sum(pending.to(tl.int32), axis=0)
        for _ in range(1, M):
            if n_pending > 0:
                pick = tl.argmin(tl.where(pending, key, _NO_KEY), axis=0, tie_break_left=True)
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
    elif POLICY == _FIFO:  # fifo: the oldest evictable candidate
        evict = masked_argbest(frames.to(tl.float64), evictable, key, False)
    elif POLICY == _RANDOM:  # random: counter-based hash of (seed, step, layer, frame); the lane never enters
        h = _hash32((t * _GOLDEN + seed) & _MASK32)
        h = _hash32(h ^ (layer & _MASK32))
        score = _hash32(h ^ (frames & _MASK32))
        evict = masked_argbest(score.to(tl.float64), evictable, key, True)
    else:  # temporal: the candidate whose neighbours in time are closest (the oldest counts from 0)
        tl.static_assert(POLICY == _TEMPORAL, "no branch for this policy code")  # a new policy goes above
        earlier = valid[None, :] & (frames[None, :] < frames[:, None])
        later = valid[None, :] & (frames[None, :] > frames[:, None])
        left = tl.max(tl.where(earlier, frames[None, :], 0), axis=1)
        right = tl.min(tl.where(later, frames[None, :], _NO_KEY), axis=1)
        span = tl.where(right == _NO_KEY, _NO_KEY, right - left)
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


def _end_frame_launch(
    k_pool: torch.Tensor,
    proto: torch.Tensor,
    dist: torch.Tensor,
    slot_frame: torch.Tensor,
    slot_tier: torch.Tensor,
    write_slot: torch.Tensor,
    step: torch.Tensor,
    promote: torch.Tensor,
    dropped: torch.Tensor,
    mid_capacity: int,
    reserve: int,
    keep_first: bool,
    policy: int,
    has_anchors: bool,
    seed: int,
    tie_eps: float,
) -> None:
    """The launches of :func:`end_frame` (the registered op's body, also called directly when eager)."""
    L, B, H, P, N, D = k_pool.shape
    part = slot_partials(k_pool, write_slot)  # [L*B, R, D]: launch 1, straight out of the pool
    G, R, _ = part.shape
    block_d = next_pow2(D)
    with device_guard(k_pool):
        _end_frame_kernel[(G,)](
            part,
            proto,
            dist,
            slot_frame,
            slot_tier,
            write_slot,
            step,
            promote.view(torch.uint8),
            dropped,
            B,
            prototype_floor(k_pool.dtype, H * N),
            seed,
            tie_eps,
            P=P,
            D=D,
            R=R,
            M=mid_capacity,
            RESERVE=reserve,
            KEEP_FIRST=keep_first,
            POLICY=policy,
            HAS_ANCHORS=has_anchors,
            BLOCK_P=next_pow2(P),
            BLOCK_D=block_d,
            BLOCK_R=min(next_pow2(R), max(1, _TILE_ELEMS // block_d)),
            num_warps=4,
        )
    step.add_(1)


_end_frame_op = torch.library.custom_op(
    "fvkv::end_frame",
    _end_frame_launch,
    mutates_args=("proto", "dist", "slot_frame", "slot_tier", "write_slot", "step"),
)


@_end_frame_op.register_fake
def _(
    k_pool,
    proto,
    dist,
    slot_frame,
    slot_tier,
    write_slot,
    step,
    promote,
    dropped,
    mid_capacity,
    reserve,
    keep_first,
    policy,
    has_anchors,
    seed,
    tie_eps,
):
    return None


def end_frame(
    k_pool: torch.Tensor, state: SelectionState, rule: SelectionRule, promote: torch.Tensor, dropped: torch.Tensor
) -> None:
    """One selection step of every layer and stream (``FrameKVCache.end_frame`` on the Triton path): three launches.

    Reads the new frame's keys out of ``k_pool`` at ``state.write_slot``, then updates ``state`` in place:
    prototype, distance row and column, the frame's tier, the anchor decision, the mid-term policy, the
    freed slot and the next write slot; ``state.step`` (one counter per stream) advances by one. Checks metadata
    only (no host synchronisation): what keeps the kernels inside their tensors (shapes, devices, layout, the head-dim
    limit), not the values, which the cache produces.

    Parameters
    ----------
    k_pool : Tensor[L, B, H, P, N, D]
        The K pool (layers, streams, heads, slots, tokens, head dim); float32/float16/bfloat16, any
        strides; ``D <= fvkv._spec.SEGMENT_MEAN_MAX_HEAD_DIM``.
    state : SelectionState
        Of shape ``(L, B, P, D)``, on ``k_pool``'s device.
    rule : SelectionRule
        ``rule.policy_code`` must be one of :data:`KERNEL_POLICIES`.
    promote : BoolTensor[B]
        The anchor tier's decision for the frame (read only if ``rule.has_anchors``).
    dropped : LongTensor[B]
        The historical anchor that leaves the tier per stream, -1 for none (read only if ``rule.has_anchors``).
    """
    check_tensor("k_pool", k_pool, ndim=6, dtypes=FLOAT_DTYPES)
    if not isinstance(state, SelectionState):
        raise TypeError(f"state must be a SelectionState, got {type(state).__name__}")
    if not isinstance(rule, SelectionRule):
        raise TypeError(f"rule must be a SelectionRule, got {type(rule).__name__}")
    L, B, _, P, _, D = k_pool.shape
    require(
        state.shape == (L, B, P, D),
        f"state must have shape (L, B, P, D) = {(L, B, P, D)} of k_pool {list(k_pool.shape)}, got {state.shape}",
    )
    require(D <= SEGMENT_MEAN_MAX_HEAD_DIM, f"k_pool: head dim must be <= {SEGMENT_MEAN_MAX_HEAD_DIM}, got {D}")
    # The distance matrix of a group is a P x P register tile: past the limit it would spill or fail to compile.
    require(P <= END_FRAME_MAX_SLOTS, f"k_pool: slots per layer must be <= {END_FRAME_MAX_SLOTS}, got {P}")
    # An unknown code would silently run the last branch: the cache sends such policies to the torch path.
    require(
        rule.policy_code is not None and int(rule.policy_code) in KERNEL_POLICIES,
        f"rule.policy_code must be one of {sorted(KERNEL_POLICIES)} (a branch of the fused end_frame kernel), "
        f"got {rule.policy_code!r}",
    )
    check_tensor("promote", promote, ndim=1, dtypes=(torch.bool,))
    check_tensor("dropped", dropped, ndim=1, dtypes=(torch.int64,))
    for name, t in (("promote", promote), ("dropped", dropped)):
        require(t.shape[0] == B and t.is_contiguous(), f"{name} must be a contiguous [{B}] tensor, got {list(t.shape)}")
    check_same_device(k_pool=k_pool, state=state.proto, promote=promote, dropped=dropped)
    run = eager_or_registered(_end_frame_op, _end_frame_launch, k_pool)
    run(
        k_pool,
        state.proto,
        state.dist,
        state.slot_frame,
        state.slot_tier,
        state.write_slot,
        state.step,
        promote,
        dropped,
        rule.mid_capacity,
        rule.reserve,
        rule.keep_first,
        int(rule.policy_code),
        rule.has_anchors,
        rule.seed,
        rule.tie_eps,
    )
