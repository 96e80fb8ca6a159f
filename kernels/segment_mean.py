"""Segment prototypes in Triton: the mean key over heads and tokens, L2-normalised (floor 1e-12).

The reduction over ``H * N`` rows is split over a grid ``(G, H, ceil(N / ROWS))`` of programs that write
fp32 partial sums; a second, tiny launch adds the partials of each segment in a fixed order, divides,
and normalises. Two launches and no atomics: the result is bit-reproducible run to run, and the
reduction is spread over enough programs (1,920 at StreamVGGT shapes) to read at copy bandwidth.

:func:`segment_mean_slots` reads the newest frame of every layer and stream straight out of a cache
pool ``[L, B, H, P, N, D]`` through a device-side slot table, with the same two launches.
"""

import torch
import triton
import triton.language as tl

from fvkv._spec import SEGMENT_MEAN_MAX_HEAD_DIM as _MAX_D  # one limit for the kernels and the dispatch
from fvkv.kernels._launch import (
    FLOAT_DTYPES,
    INDEX_DTYPES,
    check_same_device,
    check_tensor,
    device_guard,
    eager_or_registered,
    next_pow2,
    require,
)
from fvkv.reference import NORM_FLOOR, prescale

#: Elements of one load tile: 4096 fp32 accumulators are 32 registers per thread at 4 warps.
_TILE_ELEMS = 4096
#: Smallest normal fp32: the max-abs divisor's floor (as reference._SCALE_FLOOR).
_SCALE_FLOOR = tl.constexpr(2.0**-126)
#: Load tiles per program: 4 tiles of 64 x 64 bf16 = 32 KiB read per program at StreamVGGT shapes.
_TILES_PER_PROGRAM = 4


@triton.jit
def _segment_mean_kernel(
    src,
    slots,
    part,
    B,
    P,
    N,
    D,
    n_chunks,
    s_l,
    s_b,
    s_h,
    s_p,
    s_n,
    s_d,
    t_l,
    t_b,
    shift,
    HAS_SLOTS: tl.constexpr,
    ROWS: tl.constexpr,
    BLOCK_N: tl.constexpr,
    BLOCK_D: tl.constexpr,
):
    # One program sums ROWS tokens of one head of one segment g = l * B + b into a fp32 partial.
    g = tl.program_id(0)
    h = tl.program_id(1)
    c = tl.program_id(2)
    n_heads = tl.num_programs(1)
    l_idx = (g // B).to(tl.int64)
    b_idx = (g % B).to(tl.int64)
    base = l_idx * s_l + b_idx * s_b + h.to(tl.int64) * s_h
    slot_ok = True
    if HAS_SLOTS:
        slot = tl.load(slots + l_idx * t_l + b_idx * t_b).to(tl.int64)
        # A slot outside [0, P) cannot be reported without a host sync: read nothing and poison the
        # prototype with NaN so that the error is visible downstream instead of reading out of bounds.
        slot_ok = (slot >= 0) & (slot < P)
        base += tl.where(slot_ok, slot, 0) * s_p
    cols = tl.arange(0, BLOCK_D)
    col_ok = cols < D
    acc = tl.zeros([BLOCK_N, BLOCK_D], dtype=tl.float32)
    for i in range(0, ROWS, BLOCK_N):
        rows = c * ROWS + i + tl.arange(0, BLOCK_N)
        mask = tl.where(slot_ok, (rows < N)[:, None] & col_ok[None, :], False)
        ptrs = src + base + rows.to(tl.int64)[:, None] * s_n + cols[None, :] * s_d
        # Cast at once: fp32 accumulation for every input dtype (and the interpreter's numpy has no bf16). The
        # power-of-two shift (reference.prescale) is exact and keeps the sum of finite keys finite.
        acc += tl.load(ptrs, mask=mask, other=0.0).to(tl.float32) * shift
    total = tl.sum(acc, axis=0)
    if HAS_SLOTS:
        total = tl.where(slot_ok, total, float("nan"))
    out = part + ((g.to(tl.int64) * n_heads + h) * n_chunks + c) * D
    tl.store(out + cols, total, mask=col_ok)


@triton.jit
def _segment_mean_finalize_kernel(part, out, D, floor, R: tl.constexpr, BLOCK_R: tl.constexpr, BLOCK_D: tl.constexpr):
    g = tl.program_id(0).to(tl.int64)
    cols = tl.arange(0, BLOCK_D)
    tl.store(out + g * D + cols, finish_prototype(part, g, D, floor, R, BLOCK_R, BLOCK_D), mask=cols < D)


@triton.jit
def finish_prototype(part, g, D, floor, R: tl.constexpr, BLOCK_R: tl.constexpr, BLOCK_D: tl.constexpr):
    """Prototype [BLOCK_D] of segment ``g`` from its R fp32 partials (shared with the fused end_frame).

    ``floor`` is the norm floor in the partials' units (``NORM_FLOOR * count * shift``, see
    ``fvkv.reference.segment_mean``): the result is ``total / max(|total|, floor)``, computed as
    ``fvkv.reference.floor_normalize`` does (no overflow of the norm for finite keys).
    """
    # R is a constexpr because the interpreter of triton 3.6 cannot run a loop with a runtime bound under
    # numpy >= 2.4 (it converts the bound with int() of a 1-element array); it is fixed per model anyway.
    # Adds the R partials of segment g in a fixed order (deterministic), then L2 floor-normalises.
    cols = tl.arange(0, BLOCK_D)
    col_ok = cols < D
    acc = tl.zeros([BLOCK_R, BLOCK_D], dtype=tl.float32)
    for r0 in range(0, R, BLOCK_R):
        rows = r0 + tl.arange(0, BLOCK_R)
        mask = (rows < R)[:, None] & col_ok[None, :]
        acc += tl.load(part + (g * R + rows)[:, None] * D + cols[None, :], mask=mask, other=0.0)
    # IEEE division and square root (tl.sqrt / `/` are approximate on NVIDIA), as in the reference. The norm is
    # taken of the max-abs scaled total (entries <= 1): the squares of finite keys near 1e20 overflow fp32.
    total = tl.sum(acc, axis=0)
    m = tl.maximum(tl.max(tl.abs(total), axis=0), _SCALE_FLOOR)
    u = tl.div_rn(total, m)
    norm = tl.sqrt_rn(tl.sum(u * u, axis=0))
    return tl.div_rn(u, tl.maximum(norm, tl.div_rn(floor, m)))


def _partials(src, slots, L, B, H, P, N, D, strides, slot_strides) -> torch.Tensor:
    """First launch: fp32 partial sums ``[L*B, H * chunks, D]`` of ``L * B`` segments of ``H x N`` rows, each key
    scaled by ``reference.prescale(src.dtype, H * N)``."""
    block_d = next_pow2(D)
    block_n = min(max(1, _TILE_ELEMS // block_d), next_pow2(N))
    rows = block_n * _TILES_PER_PROGRAM
    n_chunks = triton.cdiv(N, rows)
    part = torch.empty((L * B, H * n_chunks, D), dtype=torch.float32, device=src.device)
    with device_guard(src):
        _segment_mean_kernel[(L * B, H, n_chunks)](
            src,
            src if slots is None else slots,
            part,
            B,
            P,
            N,
            D,
            n_chunks,
            *strides,
            *slot_strides,
            prescale(src.dtype, H * N),
            HAS_SLOTS=slots is not None,
            ROWS=rows,
            BLOCK_N=block_n,
            BLOCK_D=block_d,
        )
    return part


def slot_partials(pool: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
    """The first of :func:`segment_mean_slots`' two launches, for kernels that fuse the finalize step.

    Parameters
    ----------
    pool : Tensor[L, B, H, P, N, D]
    slots : LongTensor[L, B]

    Returns
    -------
    Tensor[L*B, R, D], float32
        Partial sums of each frame, its keys scaled by ``reference.prescale(pool.dtype, H * N)``; the prototype of
        group ``g`` is the in-order sum over ``R``, floor-normalised with :func:`prototype_floor` (see
        ``finish_prototype``). A slot outside ``[0, P)`` gives NaN partials.
    """
    L, B, H, P, N, D = pool.shape
    return _partials(pool, slots, L, B, H, P, N, D, pool.stride(), slots.stride())


def prototype_floor(dtype: torch.dtype, count: int) -> float:
    """The norm floor of ``finish_prototype`` for ``count`` keys of ``dtype``: NORM_FLOOR in the partials' units."""
    return NORM_FLOOR * count * prescale(dtype, count)


def _finalize(part: torch.Tensor, floor: float) -> torch.Tensor:
    """Second launch: in-order sum of each segment's partials and floor-normalisation; [G, D]."""
    G, R, D = part.shape
    block_d = next_pow2(D)
    out = torch.empty((G, D), dtype=torch.float32, device=part.device)
    with device_guard(part):
        _segment_mean_finalize_kernel[(G,)](
            part,
            out,
            D,
            float(floor),
            R=R,
            BLOCK_R=min(next_pow2(R), max(1, _TILE_ELEMS // block_d)),
            BLOCK_D=block_d,
        )
    return out


def _segment_mean_launch(keys: torch.Tensor) -> torch.Tensor:
    G, H, N, D = keys.shape
    s = keys.stride()
    # A plain [G, H, N, D] tensor is a pool with one stream and one slot: L = G, B = P = 1.
    part = _partials(keys, None, G, 1, H, 1, N, D, (s[0], 0, s[1], 0, s[2], s[3]), (0, 0))
    return _finalize(part, prototype_floor(keys.dtype, H * N))


_segment_mean_op = torch.library.custom_op("fvkv::segment_mean", _segment_mean_launch, mutates_args=())


@_segment_mean_op.register_fake
def _(keys):
    return keys.new_empty((keys.shape[0], keys.shape[3]), dtype=torch.float32)


def _segment_mean_slots_launch(pool: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
    L, B, H, _, N, D = pool.shape
    return _finalize(slot_partials(pool, slots), prototype_floor(pool.dtype, H * N)).view(L, B, D)


_segment_mean_slots_op = torch.library.custom_op(
    "fvkv::segment_mean_slots", _segment_mean_slots_launch, mutates_args=()
)


@_segment_mean_slots_op.register_fake
def _(pool, slots):
    L, B, _, _, _, D = pool.shape
    return pool.new_empty((L, B, D), dtype=torch.float32)


def segment_mean(keys: torch.Tensor) -> torch.Tensor:
    """The Triton launcher of :func:`fvkv.ops.segment_mean` (documented and validated there): ``keys [G, H, N, D]``.

    Two launches (partial sums over a ``(G, H, chunks)`` grid, then a per-segment finalize); no atomics,
    so the result is deterministic. Checks only what keeps the kernels in bounds (rank, no empty
    dimension, the head-dim limit), from metadata: no host synchronisation.
    """
    check_tensor("keys", keys, ndim=4)
    require(min(keys.shape) >= 1, f"keys must have no empty dimension, got shape {list(keys.shape)}")
    require(keys.shape[3] <= _MAX_D, f"keys: head dim must be <= {_MAX_D}, got {keys.shape[3]}")
    return eager_or_registered(_segment_mean_op, _segment_mean_launch, keys)(keys)


def segment_mean_slots(pool: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
    """Prototypes of the frames named by a slot table, read straight out of the cache pool.

    Equals ``segment_mean(pool[l, b, :, slots[l, b]])`` for every layer ``l`` and stream ``b``
    (reference: ``reference.segment_mean(pool[arange(L)[:, None], arange(B), :, slots].flatten(0, 1))``),
    in two launches for all layers and streams, without copying the frames.

    Parameters
    ----------
    pool : Tensor[L, B, H, P, N, D]
        K cache pool (layers, streams, heads, slots, tokens, head dim); float32/float16/bfloat16, any
        strides; ``D <= 256``.
    slots : LongTensor[L, B]
        int64 or int32, on ``pool``'s device: the slot ``p`` of each layer and stream to summarise.
        Indices are not checked on the host (that would sync); a slot outside ``[0, P)`` yields a NaN
        prototype instead of an out-of-bounds read.

    Returns
    -------
    Tensor[L, B, D], float32
        Normalised prototypes; ``.view(L * B, D)`` is free.
    """
    check_tensor("pool", pool, ndim=6, dtypes=FLOAT_DTYPES)
    require(min(pool.shape) >= 1, f"pool must have no empty dimension, got shape {list(pool.shape)}")
    require(pool.shape[5] <= _MAX_D, f"pool: head dim must be <= {_MAX_D}, got {pool.shape[5]}")
    check_tensor("slots", slots, ndim=2, dtypes=INDEX_DTYPES)
    require(
        tuple(slots.shape) == tuple(pool.shape[:2]),
        f"slots must have shape {list(pool.shape[:2])} (layers, streams), got {list(slots.shape)}",
    )
    check_same_device(pool=pool, slots=slots)
    return eager_or_registered(_segment_mean_slots_op, _segment_mean_slots_launch, pool)(pool, slots)
