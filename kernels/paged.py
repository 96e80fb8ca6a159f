"""Block copies of the cache pool in Triton: paged gather, paged write, and the fused per-layer frame write.

All three are bandwidth-bound copies of "blocks" (a frame's K or V) that share one tile helper,
:func:`_copy_tile`. On the host, a block's dimensions are collapsed as far as every tensor involved
allows, down to ``[R0, R1, W]``: ``R0 * R1`` rows of ``W`` elements with the innermost stride usually 1.
Each program moves one tile of about 16 KiB, so loads and stores are 16-byte vectors when the strides
allow, and a 1-D grid over (block, tile) spreads a copy over every SM. Elements are copied as raw bits
(an integer view of the same width), so any dtype round-trips exactly, NaN payloads included.
"""

import torch
import triton
import triton.language as tl

from fvkv.kernels._launch import (
    INDEX_DTYPES,
    as_bits,
    block_geometry,
    check_same_device,
    check_tensor,
    copy_tiles,
    device_guard,
    eager_or_registered,
    require,
)


@triton.jit
def _copy_tile(
    src,
    dst,
    tile,
    R,
    R1,
    W,
    tiles_w,
    ss0,
    ss1,
    ssw,
    sd0,
    sd1,
    sdw,
    load_ok,
    store_ok,
    BLOCK_R: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    # Copies tile number `tile` of a block of R = R0 * R1 rows of W elements from src to dst (both
    # already offset to the block). Rows that load_ok rules out are stored as zeros; store_ok=False
    # stores nothing. Both are scalars, so the masks stay uniform along W and the accesses vectorise.
    tr = tile // tiles_w
    tw = tile % tiles_w
    r = tr * BLOCK_R + tl.arange(0, BLOCK_R)
    w = tw * BLOCK_W + tl.arange(0, BLOCK_W)
    r0 = (r // R1).to(tl.int64)
    r1 = (r % R1).to(tl.int64)
    mask = (r < R)[:, None] & (w < W)[None, :]
    x = tl.load(src + (r0 * ss0 + r1 * ss1)[:, None] + w[None, :] * ssw, mask=tl.where(load_ok, mask, False), other=0)
    tl.store(dst + (r0 * sd0 + r1 * sd1)[:, None] + w[None, :] * sdw, x, mask=tl.where(store_ok, mask, False))


@triton.jit
def _paged_gather_kernel(
    pool,
    table,
    out,
    S,
    n,
    t_g,
    t_n,
    s_blk,
    o_blk,
    tiles,
    R,
    R1,
    W,
    tiles_w,
    ss0,
    ss1,
    ssw,
    sd0,
    sd1,
    sdw,
    BLOCK_R: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    pid = tl.program_id(0)
    entry = pid // tiles  # g * n + j
    tile = pid % tiles
    g = entry // n
    j = entry % n
    blk = tl.load(table + g.to(tl.int64) * t_g + j.to(tl.int64) * t_n).to(tl.int64)
    present = (blk >= 0) & (blk < S)  # -1 (and anything out of range) gathers a zero block
    src = pool + tl.where(present, blk, 0) * s_blk
    dst = out + entry.to(tl.int64) * o_blk
    _copy_tile(src, dst, tile, R, R1, W, tiles_w, ss0, ss1, ssw, sd0, sd1, sdw, present, True, BLOCK_R, BLOCK_W)


@triton.jit
def _paged_write_kernel(
    pool,
    table,
    src,
    S,
    n,
    t_g,
    t_n,
    s_blk,
    x_g,
    x_n,
    tiles,
    R,
    R1,
    W,
    tiles_w,
    ss0,
    ss1,
    ssw,
    sd0,
    sd1,
    sdw,
    BLOCK_R: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    pid = tl.program_id(0)
    entry = pid // tiles
    tile = pid % tiles
    g = (entry // n).to(tl.int64)
    j = (entry % n).to(tl.int64)
    blk = tl.load(table + g * t_g + j * t_n).to(tl.int64)
    inside = (blk >= 0) & (blk < S)  # an out-of-range slot writes nothing rather than corrupt memory
    dst = pool + tl.where(inside, blk, 0) * s_blk
    _copy_tile(
        src + g * x_g + j * x_n,
        dst,
        tile,
        R,
        R1,
        W,
        tiles_w,
        ss0,
        ss1,
        ssw,
        sd0,
        sd1,
        sdw,
        True,
        inside,
        BLOCK_R,
        BLOCK_W,
    )


@triton.jit
def _write_frame_kernel(
    kpool,
    vpool,
    slots,
    k_new,
    v_new,
    B,
    P,
    t_b,
    tiles,
    R,
    R1,
    W,
    tiles_w,
    kp_b,
    kp_p,
    vp_b,
    vp_p,
    kn_b,
    vn_b,
    ks0,
    ks1,
    ksw,
    kd0,
    kd1,
    kdw,
    vs0,
    vs1,
    vsw,
    vd0,
    vd1,
    vdw,
    BLOCK_R: tl.constexpr,
    BLOCK_W: tl.constexpr,
):
    # Program pid copies one tile of K (first half of the grid) or V (second half) of stream b.
    pid = tl.program_id(0)
    per_tensor = B * tiles
    is_v = pid >= per_tensor
    rest = pid % per_tensor
    b = (rest // tiles).to(tl.int64)
    tile = rest % tiles
    slot = tl.load(slots + b * t_b).to(tl.int64)
    inside = (slot >= 0) & (slot < P)
    slot = tl.where(inside, slot, 0)
    # Two inlined copies instead of selecting pointers and strides with tl.where: the strides stay
    # kernel arguments, so a unit inner stride is specialised and the accesses vectorise.
    if is_v:
        _copy_tile(
            v_new + b * vn_b,
            vpool + b * vp_b + slot * vp_p,
            tile,
            R,
            R1,
            W,
            tiles_w,
            vs0,
            vs1,
            vsw,
            vd0,
            vd1,
            vdw,
            True,
            inside,
            BLOCK_R,
            BLOCK_W,
        )
    else:
        _copy_tile(
            k_new + b * kn_b,
            kpool + b * kp_b + slot * kp_p,
            tile,
            R,
            R1,
            W,
            tiles_w,
            ks0,
            ks1,
            ksw,
            kd0,
            kd1,
            kdw,
            True,
            inside,
            BLOCK_R,
            BLOCK_W,
        )


def _check_table(table: torch.Tensor) -> None:
    check_tensor("table", table, ndim=2)  # any index dtype: the kernels bound-check every entry they load


def _paged_gather_launch(pool: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    G, n = table.shape
    block = tuple(pool.shape[1:])
    out = torch.empty((G, n, *block), dtype=pool.dtype, device=pool.device)
    if out.numel() == 0:
        return out
    src, dst = as_bits(pool), as_bits(out).view(G * n, *block)
    R0, R1, W, (s_src, s_dst) = block_geometry("pool", block, src.stride()[1:], dst.stride()[1:])
    block_r, block_w, tiles, tiles_w = copy_tiles(R0 * R1, W, src.element_size())
    with device_guard(pool):
        _paged_gather_kernel[(G * n * tiles,)](
            src,
            table,
            dst,
            pool.shape[0],
            n,
            *table.stride(),
            src.stride(0),
            dst.stride(0),
            tiles,
            R0 * R1,
            R1,
            W,
            tiles_w,
            *s_src,
            *s_dst,
            BLOCK_R=block_r,
            BLOCK_W=block_w,
        )
    return out


_paged_gather_op = torch.library.custom_op("fvkv::paged_gather", _paged_gather_launch, mutates_args=())


@_paged_gather_op.register_fake
def _(pool, table):
    return pool.new_empty((*table.shape, *pool.shape[1:]))


def _paged_write_launch(pool: torch.Tensor, table: torch.Tensor, src: torch.Tensor) -> None:
    G, n = table.shape
    block = tuple(pool.shape[1:])
    if G * n == 0 or src.numel() == 0:
        return
    dst, x = as_bits(pool), as_bits(src)
    R0, R1, W, (s_src, s_dst) = block_geometry("pool/src", block, x.stride()[2:], dst.stride()[1:])
    block_r, block_w, tiles, tiles_w = copy_tiles(R0 * R1, W, dst.element_size())
    with device_guard(pool):
        _paged_write_kernel[(G * n * tiles,)](
            dst,
            table,
            x,
            pool.shape[0],
            n,
            *table.stride(),
            dst.stride(0),
            x.stride(0),
            x.stride(1),
            tiles,
            R0 * R1,
            R1,
            W,
            tiles_w,
            *s_src,
            *s_dst,
            BLOCK_R=block_r,
            BLOCK_W=block_w,
        )


_paged_write_op = torch.library.custom_op("fvkv::paged_write", _paged_write_launch, mutates_args=("pool",))


@_paged_write_op.register_fake
def _(pool, table, src):
    return None


def _write_frame_plan(kpool_l, vpool_l, slots_l, k_new, v_new):
    """One write_frame launch worked out from metadata only: (grid, pool bit views, scalar args, constants)."""
    B, H, P, N, D = kpool_l.shape
    kp, vp, kn, vn = (as_bits(t) for t in (kpool_l, vpool_l, k_new, v_new))

    def frame_strides(pool):  # the [H, N, D] block of one slot
        return (pool.stride(1), pool.stride(3), pool.stride(4))

    R0, R1, W, (ks, kd, vs, vd) = block_geometry(
        "k_new/v_new/pools", (H, N, D), kn.stride()[1:], frame_strides(kp), vn.stride()[1:], frame_strides(vp)
    )
    block_r, block_w, tiles, tiles_w = copy_tiles(R0 * R1, W, kp.element_size())
    scalars = (
        B,
        P,
        slots_l.stride(0),
        tiles,
        R0 * R1,
        R1,
        W,
        tiles_w,
        kp.stride(0),
        kp.stride(2),
        vp.stride(0),
        vp.stride(2),
        kn.stride(0),
        vn.stride(0),
        *ks,
        *kd,
        *vs,
        *vd,
    )
    return (2 * B * tiles,), kp, vp, scalars, {"BLOCK_R": block_r, "BLOCK_W": block_w}


def _launch_write_frame_plan(plan, slots_l, k_new, v_new) -> None:
    grid, kp, vp, scalars, constants = plan
    with device_guard(kp):
        _write_frame_kernel[grid](kp, vp, slots_l, as_bits(k_new), as_bits(v_new), *scalars, **constants)


def _write_frame_launch(
    kpool_l: torch.Tensor, vpool_l: torch.Tensor, slots_l: torch.Tensor, k_new: torch.Tensor, v_new: torch.Tensor
) -> None:
    if k_new.numel() == 0:
        return
    _launch_write_frame_plan(_write_frame_plan(kpool_l, vpool_l, slots_l, k_new, v_new), slots_l, k_new, v_new)


_write_frame_op = torch.library.custom_op("fvkv::write_frame", _write_frame_launch, mutates_args=("kpool_l", "vpool_l"))


@_write_frame_op.register_fake
def _(kpool_l, vpool_l, slots_l, k_new, v_new):
    return None


def paged_gather(pool: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """The Triton launcher of :func:`fvkv.ops.paged_gather` (documented and validated there). One launch.

    ``pool [S, *block]``, ``table [G, n]`` -> ``[G, n, *block]``; an entry outside ``[0, S)`` (``-1``
    included) gathers a zero block. Checks only what keeps the copy in bounds (ranks, a block layout of at
    most 3 strided dimensions, one device), from metadata: no host synchronisation.
    """
    check_tensor("pool", pool)
    require(pool.dim() >= 1, "pool must have at least one dimension (the block index)")
    _check_table(table)
    check_same_device(pool=pool, table=table)
    return eager_or_registered(_paged_gather_op, _paged_gather_launch, pool)(pool, table)


def paged_write(pool: torch.Tensor, table: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """The Triton launcher of :func:`fvkv.ops.paged_write` (documented and validated there). One launch.

    ``pool[table[g, j]] = src[g, j]`` in place, returns ``pool``; an entry outside ``[0, S)`` writes nothing.
    Checks only what keeps the copy in bounds (ranks, ``src``'s shape, block layouts, one device), from
    metadata: no host synchronisation.
    """
    check_tensor("pool", pool)
    require(pool.dim() >= 1, "pool must have at least one dimension (the block index)")
    _check_table(table)
    check_tensor("src", src)
    want = [*table.shape, *pool.shape[1:]]
    require(list(src.shape) == want, f"src must have shape {want}, got {list(src.shape)}")
    check_same_device(pool=pool, table=table, src=src)
    eager_or_registered(_paged_write_op, _paged_write_launch, pool)(pool, table, src)
    return pool


def write_frame(
    kpool_l: torch.Tensor, vpool_l: torch.Tensor, slots_l: torch.Tensor, k_new: torch.Tensor, v_new: torch.Tensor
) -> None:
    """Write one layer's new frame K/V into each stream's slot, K and V in one launch (the update hot path).

    ``kpool_l[b, :, slots_l[b]] = k_new[b]`` and ``vpool_l[b, :, slots_l[b]] = v_new[b]`` for every
    stream ``b``; the cost is one copy of the frame's K/V plus a launch. Checks metadata only.

    Parameters
    ----------
    kpool_l, vpool_l : Tensor[B, H, P, N, D]
        One layer's K and V pools (streams, heads, slots, tokens, head dim), same shape and dtype,
        modified in place; contiguous is fastest, other strides are accepted when they collapse to at
        most 3 strided dimensions per frame.
    slots_l : LongTensor[B]
        int64 or int32 slot of each stream, on the pools' device; a slot outside ``[0, P)`` writes
        nothing (it cannot be reported without a host sync).
    k_new, v_new : Tensor[B, H, N, D]
        The frame's keys and values, the pools' dtype, any strides.
    """
    check_tensor("kpool_l", kpool_l, ndim=5)
    check_tensor("vpool_l", vpool_l, ndim=5, dtypes=(kpool_l.dtype,))
    require(
        vpool_l.shape == kpool_l.shape,
        f"vpool_l must have the shape of kpool_l {list(kpool_l.shape)}, got {list(vpool_l.shape)}",
    )
    B, H, _, N, D = kpool_l.shape
    check_tensor("slots_l", slots_l, ndim=1, dtypes=INDEX_DTYPES)
    require(tuple(slots_l.shape) == (B,), f"slots_l must have shape [{B}], got {list(slots_l.shape)}")
    for name, t in (("k_new", k_new), ("v_new", v_new)):
        check_tensor(name, t, ndim=4, dtypes=(kpool_l.dtype,))
        require(list(t.shape) == [B, H, N, D], f"{name} must have shape {[B, H, N, D]}, got {list(t.shape)}")
    check_same_device(kpool_l=kpool_l, vpool_l=vpool_l, slots_l=slots_l, k_new=k_new, v_new=v_new)
    eager_or_registered(_write_frame_op, _write_frame_launch, kpool_l)(kpool_l, vpool_l, slots_l, k_new, v_new)


class FrameWriter:
    """:func:`write_frame` into one layer's fixed pools and slot row, for the cache's eager hot path.

    The launch depends on metadata only (the pools', which never change, and the new K/V's strides), so it
    is worked out once and again only when those strides change; the kernel is then launched directly. Why:
    the host code around a launch through :func:`write_frame` (checks, custom-op dispatch, geometry) costs
    many times the copy itself at a frame's size, which made the eager Triton ``update`` slower than the
    torch path's indexed assignment; planned once, it is a small fraction of that. Under ``torch.compile``
    the call goes through the registered op, which the compiler traces. The caller has validated the inputs
    (``update`` does).

    Parameters
    ----------
    kpool_l, vpool_l : Tensor[B, H, P, N, D]
        One layer's pools, as for :func:`write_frame`.
    slots_l : LongTensor[B]
        The layer's write-slot row, updated in place by the cache (read on the device at each launch).
    """

    def __init__(self, kpool_l: torch.Tensor, vpool_l: torch.Tensor, slots_l: torch.Tensor):
        self.kpool_l, self.vpool_l, self.slots_l = kpool_l, vpool_l, slots_l
        self._strides = None
        self._plan = None

    def __call__(self, k_new: torch.Tensor, v_new: torch.Tensor) -> None:
        """Write k_new, v_new [B, H, N, D] (the pools' dtype and device) into each stream's slot."""
        if torch.compiler.is_compiling() or k_new.numel() == 0:
            _write_frame_op(self.kpool_l, self.vpool_l, self.slots_l, k_new, v_new)
            return
        strides = (k_new.stride(), v_new.stride())
        if strides != self._strides:
            self._plan = _write_frame_plan(self.kpool_l, self.vpool_l, self.slots_l, k_new, v_new)
            self._strides = strides
        _launch_write_frame_plan(self._plan, self.slots_l, k_new, v_new)
