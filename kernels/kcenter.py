"""Greedy farthest-first k-center in Triton: one program per group, all groups in one launch.

Each program keeps its candidates' coverage ``m`` in registers and repeats: pick the available
candidate with the largest ``m`` (ties: smallest ``tie_key``, then smallest index, exactly like
``torch.argmin`` in the reference), then ``m <- min(m, d(pick, .))`` with one row load. Selections are
bit-identical to :func:`fvkv.reference.greedy_kcenter`, including ties, ``forced`` and the ``-1`` fill.
"""

# typing.Optional, not `X | None`: torch.library infers op schemas from typing.Optional (as torch itself
# does, see torch/_library/infer_schema.py), and the GPU machine runs an older torch.
from typing import Optional

import torch
import triton
import triton.language as tl

from fvkv._spec import KCENTER_MAX_CANDIDATES as _MAX_C
from fvkv._validate import integer
from fvkv.kernels._launch import (
    check_same_device,
    check_tensor,
    device_guard,
    eager_or_registered,
    next_pow2,
    require,
)

_BIG = 2**63 - 1  # the reference's "no key" value (torch.iinfo(torch.long).max)


@triton.jit
def masked_argbest(score, mask, key, LARGEST: tl.constexpr):
    """Index of the best masked score; equal scores go to the smallest key, then the smallest index.

    The Triton twin of :func:`fvkv.reference.masked_argbest` (argmin with tie_break_left is
    first-occurrence, like torch.argmin).
    """
    if LARGEST:
        masked = tl.where(mask, score, float("-inf"))
        best = tl.max(masked, axis=0)
    else:
        masked = tl.where(mask, score, float("inf"))
        best = tl.min(masked, axis=0)
    ties = mask & (masked == best)
    return tl.argmin(tl.where(ties, key, 9223372036854775807), axis=0, tie_break_left=True)


@triton.jit
def _farthest(avail, cover, key):
    # Largest coverage among available candidates (ties: smallest key, then smallest index).
    return masked_argbest(cover, avail, key, True)


@triton.jit
def _greedy_kcenter_kernel(
    dist,
    start,
    valid,
    tie_key,
    forced,
    out,
    s_dg,
    s_dr,
    s_dc,
    s_start,
    s_vg,
    s_vc,
    s_tg,
    s_tc,
    s_fg,
    s_fc,
    C: tl.constexpr,
    K: tl.constexpr,
    HAS_VALID: tl.constexpr,
    HAS_TIE: tl.constexpr,
    HAS_FORCED: tl.constexpr,
    BLOCK_C: tl.constexpr,
    BLOCK_K: tl.constexpr,
):
    # C and K are constexprs: loop bounds must be for the triton 3.6 interpreter under numpy >= 2.4, and
    # both are fixed for a stream (candidates = bank + 1, k = bank capacity).
    g = tl.program_id(0).to(tl.int64)
    idx = tl.arange(0, BLOCK_C)
    inside = idx < C
    if HAS_VALID:
        avail = inside & (tl.load(valid + g * s_vg + idx * s_vc, mask=inside, other=0) != 0)
    else:
        avail = inside
    if HAS_TIE:
        key = tl.load(tie_key + g * s_tg + idx * s_tc, mask=inside, other=0).to(tl.int64)
        key = tl.where(inside, key, 9223372036854775807)
    else:
        key = idx.to(tl.int64)
    first = tl.load(start + g * s_start).to(tl.int64)
    out_row = out + g * K
    tl.store(out_row, first)
    avail = avail & (idx != first)
    row_ok = (first >= 0) & (first < C)  # keeps an out-of-contract start from reading out of bounds
    cover = tl.load(dist + g * s_dg + first * s_dr + idx * s_dc, mask=tl.where(row_ok, inside, False), other=0.0)
    cover = cover.to(tl.float32)
    # Counters replace the reference's per-step `available.any()` / `pending.any()` reductions: every
    # pick is available (and a forced pick pending), so one decrement per pick keeps them exact.
    n_avail = tl.sum(avail.to(tl.int32), axis=0)
    if HAS_FORCED:
        pending = avail & (tl.load(forced + g * s_fg + idx * s_fc, mask=inside, other=0) != 0)
        n_pending = tl.sum(pending.to(tl.int32), axis=0)
    n_steps: tl.constexpr = K if K < C else C  # picks beyond C are all -1
    for i in range(1, n_steps):
        if HAS_FORCED:
            if n_pending > 0:
                # Recent-K reserve first, in ascending key order.
                pick = tl.argmin(tl.where(pending, key, 9223372036854775807), axis=0, tie_break_left=True)
                n_pending -= 1
            else:
                pick = _farthest(avail, cover, key)
        else:
            pick = _farthest(avail, cover, key)
        has_pick = n_avail > 0
        tl.store(out_row + i, tl.where(has_pick, pick.to(tl.int64), -1))
        hit = (idx == pick) & has_pick
        avail = avail & ~hit
        if HAS_FORCED:
            pending = pending & ~hit
        row = tl.load(
            dist + g * s_dg + pick.to(tl.int64) * s_dr + idx * s_dc, mask=tl.where(has_pick, inside, False), other=0.0
        )
        cover = tl.where(inside & has_pick, tl.minimum(cover, row.to(tl.float32)), cover)
        n_avail -= has_pick.to(tl.int32)
    # Positions past C can never be filled; written separately so no two threads store one address.
    for k0 in range(n_steps, K, BLOCK_K):
        pos = k0 + tl.arange(0, BLOCK_K)
        tl.store(out_row + pos, tl.full([BLOCK_K], -1, tl.int64), mask=pos < K)


def _greedy_kcenter_launch(
    dist: torch.Tensor,
    k: int,
    start: torch.Tensor,
    valid: Optional[torch.Tensor],  # noqa: UP045
    tie_key: Optional[torch.Tensor],  # noqa: UP045
    forced: Optional[torch.Tensor],  # noqa: UP045
) -> torch.Tensor:
    G, C, _ = dist.shape
    out = torch.empty((G, k), dtype=torch.long, device=dist.device)
    if G == 0:
        return out
    # bool pointers are viewed as bytes (a free reinterpretation) so every Triton version loads them alike.
    valid_b = None if valid is None else valid.view(torch.uint8)
    forced_b = None if forced is None else forced.view(torch.uint8)

    def strides(t):
        return (0, 0) if t is None else t.stride()

    with device_guard(dist):
        _greedy_kcenter_kernel[(G,)](
            dist,
            start,
            dist if valid_b is None else valid_b,
            dist if tie_key is None else tie_key,
            dist if forced_b is None else forced_b,
            out,
            *dist.stride(),
            start.stride(0),
            *strides(valid_b),
            *strides(tie_key),
            *strides(forced_b),
            C=C,
            K=k,
            HAS_VALID=valid is not None,
            HAS_TIE=tie_key is not None,
            HAS_FORCED=forced is not None,
            BLOCK_C=next_pow2(C),
            BLOCK_K=min(next_pow2(k), 128),
            # One warp: the loop is latency-bound on its reductions, and warp-level ones need no shared
            # memory round trip.
            num_warps=1 if C <= 128 else 4,
        )
    return out


_greedy_kcenter_op = torch.library.custom_op("fvkv::greedy_kcenter", _greedy_kcenter_launch, mutates_args=())


@_greedy_kcenter_op.register_fake
def _(dist, k, start, valid, tie_key, forced):
    return dist.new_empty((dist.shape[0], k), dtype=torch.long)


def greedy_kcenter(
    dist: torch.Tensor,
    k: int,
    start: torch.Tensor,
    valid: Optional[torch.Tensor] = None,  # noqa: UP045
    tie_key: Optional[torch.Tensor] = None,  # noqa: UP045
    forced: Optional[torch.Tensor] = None,  # noqa: UP045
) -> torch.Tensor:
    """The Triton launcher of :func:`fvkv.ops.greedy_kcenter` (documented and validated there). One launch.

    One program per group holds its ``C`` candidates in registers; selections are bit-identical to
    :func:`fvkv.reference.greedy_kcenter`. Checks only what keeps the kernel in bounds, from metadata (no
    host synchronisation): ranks and shapes, ``1 <= C <= fvkv._spec.KCENTER_MAX_CANDIDATES``, ``k >= 1``
    (the output row it writes), byte-sized ``valid``/``forced`` (read as bytes), one device.
    """
    check_tensor("dist", dist, ndim=3)
    G, C, C2 = dist.shape
    require(C == C2, f"dist must be square in its last two dimensions, got {list(dist.shape)}")
    require(1 <= C <= _MAX_C, f"dist: the number of candidates must be in [1, {_MAX_C}], got {C}")
    k = integer("k", k, minimum=1)
    check_tensor("start", start, ndim=1)
    require(tuple(start.shape) == (G,), f"start must have shape [{G}], got {list(start.shape)}")
    for name, value, dtypes in (
        ("valid", valid, (torch.bool,)),
        ("tie_key", tie_key, None),
        ("forced", forced, (torch.bool,)),
    ):
        if value is not None:
            check_tensor(name, value, ndim=2, dtypes=dtypes)
            require(tuple(value.shape) == (G, C), f"{name} must have shape [{G}, {C}], got {list(value.shape)}")
    check_same_device(dist=dist, start=start, valid=valid, tie_key=tie_key, forced=forced)
    return eager_or_registered(_greedy_kcenter_op, _greedy_kcenter_launch, dist)(dist, k, start, valid, tie_key, forced)
