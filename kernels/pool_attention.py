"""Attention of queries over a cache pool in Triton: flash-attention forward that skips empty slots.

``pool_attention(q, k, v, slot_valid, N)`` equals ``F.scaled_dot_product_attention`` with the key mask
``mask[b, p*N:(p+1)*N] = slot_valid[b, p]``, where ``k, v [B, H, P*N, D]`` are a view of the cache's pool
(P slots of N tokens each, any strides: nothing is copied).

Grid ``(ceil(Nq / BLOCK_M), B * H, SPLITS)``. Program ``(m, b*H + h, s)`` holds one tile of BLOCK_M queries
of head ``h`` of stream ``b`` and walks the slots ``p = s, s + SPLITS, s + 2*SPLITS, ...`` of its split:

- it loads ``slot_valid[b, p]`` (one byte) and, with a runtime branch, skips an empty slot entirely, so an
  empty slot costs a byte load and a branch, never its ``N`` keys (no host-side compaction, no sync);
- a valid slot is ``N // BLOCK_N`` unmasked key blocks followed, when ``N % BLOCK_N`` (1041 tokens at
  StreamVGGT shapes: 16 blocks of 64 and a tail of 17), by one tail block masked on the key index, so a
  block never straddles two slots (``TAIL_IN_LOOP``, off by default: one loop over all of a slot's
  blocks, each masked, which keeps the tail inside the software pipeline at the cost of masking all);
- each block is the flash-attention online-softmax step: ``S = Q K^T`` by ``tl.dot`` with fp32
  accumulation, running row max and sum in the base-2 domain (the scale is folded into ``log2 e``),
  ``P`` cast to V's dtype for ``P V`` (fp32 inputs use IEEE fp32 dots, not tf32).

Split-KV (flash-decoding): when ``ceil(Nq / BLOCK_M) * B * H`` programs cannot fill the GPU, the slots
are dealt round-robin to ``SPLITS`` programs per query tile; each writes its normalised partial output
and its log-sum-exp (base 2) in fp32, and a second small kernel merges the partial softmax states
exactly (weights ``2^(lse_s - max lse)``). Round-robin rather than contiguous ranges keeps the splits
balanced while the pool fills in slot order (warm-up). With one split the kernel writes the output
directly and no workspace exists.

CUDA-graph safety: the split count, tile sizes and grid depend on shapes and the device's SM count only;
``slot_valid`` is read on the device. A batch row without any valid slot yields zeros (``fvkv.ops``
raises instead where it can check without a host sync in the way, see there).

Interpreter (``TRITON_INTERPRET=1``): tiles are cast to fp32 right after their load (numpy has no bf16
and the interpreter gets bf16 ``tl.dot`` wrong) and the tiles are 16 x 16 so CPU tests stay fast.
"""

import torch
import triton
import triton.language as tl

from fvkv._validate import integer
from fvkv.backend import triton_interpreting
from fvkv.kernels._launch import (
    FLOAT_DTYPES,
    check_same_device,
    check_tensor,
    device_guard,
    eager_or_registered,
    next_pow2,
    require,
)

#: Widest head the kernel takes (a [BLOCK_M, D] fp32 accumulator lives in registers).
MAX_HEAD_DIM = 256
#: Most splits of the key range: beyond this the merge's traffic outweighs the fuller grid.
MAX_SPLITS = 16
#: Programs (query tiles x heads x batch x splits) per SM that the split rule aims at, and the fewest slots a
#: split walks. Fitted to the 2026-12-21 sweep on an NVIDIA H200 (132 SMs, 1041 queries, 16 heads, 26 slots,
#: ``benchmarks/bench_attention.py --sweep``): the best split counts were 7 / 7 / 4 / 2 at 1 / 2 / 4 / 8 streams
#: (0.335 / 0.657 / 1.270 / 2.468 ms), where a wave model with two resident programs per SM chose 7 / 1 / 1 / 1
#: (1.41x slower at 2 streams). Many short programs balance the SMs better than the wave count predicts.
_PROGRAMS_PER_SM_TARGET = 16
_MIN_SLOTS_PER_SPLIT = 3
_LOG2E = 1.4426950408889634
_LN2 = 0.6931471805599453


@triton.jit
def _attend_block(
    acc,
    m_i,
    l_i,
    q,
    k_blk,
    v_blk,
    start,
    N,
    offs_n,
    offs_d,
    s_kn,
    s_kd,
    s_vn,
    s_vd,
    qk_scale,
    D: tl.constexpr,
    EVEN_D: tl.constexpr,
    MASK_N: tl.constexpr,
    UPCAST: tl.constexpr,
    IEEE: tl.constexpr,
):
    # One online-softmax step over keys [start, start + BLOCK_N) of one slot (k_blk, v_blk: the slot's
    # first key). MASK_N: the slot's tail block, keys at or past N belong to the next slot and are masked.
    keys = start + offs_n
    k_ptrs = k_blk + keys[:, None] * s_kn + offs_d[None, :] * s_kd
    v_ptrs = v_blk + keys[:, None] * s_vn + offs_d[None, :] * s_vd
    # Full blocks of a head of a power-of-two width load without any mask.
    if MASK_N:
        if EVEN_D:
            kv_mask = (keys < N)[:, None]
        else:
            kv_mask = (keys < N)[:, None] & (offs_d < D)[None, :]
        k = tl.load(k_ptrs, mask=kv_mask, other=0.0)
    elif EVEN_D:
        k = tl.load(k_ptrs)
    else:
        k = tl.load(k_ptrs, mask=(offs_d < D)[None, :], other=0.0)
    if UPCAST:
        k = k.to(tl.float32)
    if IEEE:
        s = tl.dot(q, tl.trans(k), input_precision="ieee")
    else:
        s = tl.dot(q, tl.trans(k))
    # Every processed block has at least one unmasked key per row, so m_new is finite from the first one.
    if MASK_N:  # scale first: -inf * 0 would be NaN for a zero scale
        s = tl.where((keys < N)[None, :], s * qk_scale, float("-inf"))
        m_new = tl.maximum(m_i, tl.max(s, 1))
        p = tl.math.exp2(s - m_new[:, None])
    else:  # qk_scale >= 0 (the launcher negates q for a negative scale): the max commutes with the
        # scaling and the exponent is one FMA per score
        m_new = tl.maximum(m_i, tl.max(s, 1) * qk_scale)
        p = tl.math.exp2(s * qk_scale - m_new[:, None])
    alpha = tl.math.exp2(m_i - m_new)
    l_i = l_i * alpha + tl.sum(p, 1)
    if MASK_N:
        v = tl.load(v_ptrs, mask=kv_mask, other=0.0)
    elif EVEN_D:
        v = tl.load(v_ptrs)
    else:
        v = tl.load(v_ptrs, mask=(offs_d < D)[None, :], other=0.0)
    if UPCAST:
        v = v.to(tl.float32)
    acc = acc * alpha[:, None]
    if IEEE:
        acc = tl.dot(p.to(v.dtype), v, acc, input_precision="ieee")
    else:
        acc = tl.dot(p.to(v.dtype), v, acc)
    return acc, m_new, l_i


@triton.jit
def _pool_attention_kernel(
    q,
    k,
    v,
    valid,
    out,
    part_o,
    part_lse,
    lse_out,
    H,
    Nq,
    qk_scale,
    s_qb,
    s_qh,
    s_qm,
    s_qd,
    s_kb,
    s_kh,
    s_kn,
    s_kd,
    s_vb,
    s_vh,
    s_vn,
    s_vd,
    s_sb,
    s_sp,
    s_ob,
    s_oh,
    s_om,
    s_od,
    P: tl.constexpr,
    N: tl.constexpr,
    D: tl.constexpr,
    SPLITS: tl.constexpr,
    BLOCK_M: tl.constexpr,
    BLOCK_N: tl.constexpr,
    BLOCK_D: tl.constexpr,
    UPCAST: tl.constexpr,
    IEEE: tl.constexpr,
    NEGATE_Q: tl.constexpr,
    TAIL_IN_LOOP: tl.constexpr,
    WRITE_LSE: tl.constexpr,
):
    # P, N and SPLITS are constexprs: every loop bound is static (the triton 3.6 interpreter cannot run a
    # loop with a runtime bound under numpy >= 2.4), and they are fixed for a stream anyway.
    pid_m = tl.program_id(0)
    pid_bh = tl.program_id(1)
    split = tl.program_id(2)
    b = (pid_bh // H).to(tl.int64)
    h = (pid_bh % H).to(tl.int64)
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_n = tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, BLOCK_D)
    row_ok = offs_m < Nq
    q_ptrs = q + b * s_qb + h * s_qh + offs_m[:, None].to(tl.int64) * s_qm + offs_d[None, :] * s_qd
    q_tile = tl.load(q_ptrs, mask=row_ok[:, None] & (offs_d < D)[None, :], other=0.0)
    if UPCAST:
        q_tile = q_tile.to(tl.float32)
    if NEGATE_Q:  # a negative scale: (-q) k^T |scale| is exact and keeps qk_scale >= 0
        q_tile = -q_tile
    k_bh = k + b * s_kb + h * s_kh
    v_bh = v + b * s_vb + h * s_vh
    valid_b = valid + b * s_sb
    m_i = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    l_i = tl.zeros([BLOCK_M], dtype=tl.float32)
    acc = tl.zeros([BLOCK_M, BLOCK_D], dtype=tl.float32)
    FULL: tl.constexpr = N // BLOCK_N
    TAIL: tl.constexpr = N % BLOCK_N != 0
    LOOP_MASKED: tl.constexpr = TAIL and TAIL_IN_LOOP
    LOOP_BLOCKS: tl.constexpr = FULL + LOOP_MASKED
    PER_SPLIT: tl.constexpr = (P + SPLITS - 1) // SPLITS
    for i in range(0, PER_SPLIT):
        p = split + i * SPLITS
        inside = p < P
        slot_on = tl.load(valid_b + tl.where(inside, p, 0) * s_sp) != 0
        if inside & slot_on:  # an empty slot: a byte load and this branch, none of its keys
            first = p.to(tl.int64) * N
            k_blk = k_bh + first * s_kn
            v_blk = v_bh + first * s_vn
            # Unmasked full blocks, then the masked tail block; with TAIL_IN_LOOP the tail joins the loop
            # (every block masked on the key index), so it stays inside the software pipeline.
            for j in range(0, LOOP_BLOCKS):
                acc, m_i, l_i = _attend_block(
                    acc,
                    m_i,
                    l_i,
                    q_tile,
                    k_blk,
                    v_blk,
                    j * BLOCK_N,
                    N,
                    offs_n,
                    offs_d,
                    s_kn,
                    s_kd,
                    s_vn,
                    s_vd,
                    qk_scale,
                    D,
                    D == BLOCK_D,
                    LOOP_MASKED,
                    UPCAST,
                    IEEE,
                )
            if TAIL:
                if not TAIL_IN_LOOP:
                    acc, m_i, l_i = _attend_block(
                        acc,
                        m_i,
                        l_i,
                        q_tile,
                        k_blk,
                        v_blk,
                        FULL * BLOCK_N,
                        N,
                        offs_n,
                        offs_d,
                        s_kn,
                        s_kd,
                        s_vn,
                        s_vd,
                        qk_scale,
                        D,
                        D == BLOCK_D,
                        True,
                        UPCAST,
                        IEEE,
                    )
    # No valid slot in this split (or in the whole row): l_i == 0, output 0 and lse -inf (weight 0).
    empty = l_i == 0.0
    o = acc / tl.where(empty, 1.0, l_i)[:, None]
    o_mask = row_ok[:, None] & (offs_d < D)[None, :]
    if SPLITS == 1:
        o_ptrs = out + b * s_ob + h * s_oh + offs_m[:, None].to(tl.int64) * s_om + offs_d[None, :] * s_od
        tl.store(o_ptrs, o.to(out.dtype.element_ty), mask=o_mask)
        if WRITE_LSE:  # [B*H, Nq] fp32, base 2 (the launcher converts)
            lse = tl.where(empty, float("-inf"), m_i + tl.math.log2(tl.where(empty, 1.0, l_i)))
            tl.store(lse_out + pid_bh.to(tl.int64) * Nq + offs_m, lse, mask=row_ok)
    else:
        # Workspace [SPLITS, B*H, Nq, D] (and [SPLITS, B*H, Nq] for the lse), contiguous fp32.
        row = (split * tl.num_programs(1) + pid_bh).to(tl.int64) * Nq + offs_m
        tl.store(part_o + row[:, None] * D + offs_d[None, :], o, mask=o_mask)
        lse = tl.where(empty, float("-inf"), m_i + tl.math.log2(tl.where(empty, 1.0, l_i)))
        tl.store(part_lse + row, lse, mask=row_ok)


@triton.jit
def _merge_splits_kernel(
    part_o,
    part_lse,
    out,
    lse_out,
    H,
    Nq,
    s_ob,
    s_oh,
    s_om,
    s_od,
    SPLITS: tl.constexpr,
    D: tl.constexpr,
    BLOCK_M: tl.constexpr,
    BLOCK_D: tl.constexpr,
    WRITE_LSE: tl.constexpr,
):
    # out = sum_s w_s o_s / sum_s w_s with w_s = 2^(lse_s - max_s lse_s): the exact softmax over all keys.
    pid_m = tl.program_id(0)
    pid_bh = tl.program_id(1)
    BH = tl.num_programs(1)
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_d = tl.arange(0, BLOCK_D)
    row_ok = offs_m < Nq
    mask = row_ok[:, None] & (offs_d < D)[None, :]
    m = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    for s in range(0, SPLITS):
        row = (s * BH + pid_bh).to(tl.int64) * Nq + offs_m
        m = tl.maximum(m, tl.load(part_lse + row, mask=row_ok, other=float("-inf")))
    m_safe = tl.where(m == float("-inf"), 0.0, m)  # every split empty: all weights 0, not NaN
    acc = tl.zeros([BLOCK_M, BLOCK_D], dtype=tl.float32)
    w_sum = tl.zeros([BLOCK_M], dtype=tl.float32)
    for s in range(0, SPLITS):
        row = (s * BH + pid_bh).to(tl.int64) * Nq + offs_m
        lse = tl.load(part_lse + row, mask=row_ok, other=float("-inf"))
        w = tl.math.exp2(lse - m_safe)  # 0 for an empty split (lse = -inf)
        o = tl.load(part_o + row[:, None] * D + offs_d[None, :], mask=mask, other=0.0)
        acc += w[:, None] * o
        w_sum += w
    o = acc / tl.where(w_sum == 0.0, 1.0, w_sum)[:, None]
    b = (pid_bh // H).to(tl.int64)
    h = (pid_bh % H).to(tl.int64)
    o_ptrs = out + b * s_ob + h * s_oh + offs_m[:, None].to(tl.int64) * s_om + offs_d[None, :] * s_od
    tl.store(o_ptrs, o.to(out.dtype.element_ty), mask=mask)
    if WRITE_LSE:  # log2 of the whole row's sum: m + log2(sum_s 2^(lse_s - m)); -inf for a row with no key
        lse = tl.where(w_sum == 0.0, float("-inf"), m_safe + tl.math.log2(tl.where(w_sum == 0.0, 1.0, w_sum)))
        tl.store(lse_out + pid_bh.to(tl.int64) * Nq + offs_m, lse, mask=row_ok)


_SM_COUNTS: dict[int, int] = {}


def sm_count(device: torch.device) -> int:
    """Streaming multiprocessors of ``device`` (a fixed 8 for CPU tensors in the interpreter); cached."""
    if device.type != "cuda":
        return 8
    index = device.index if device.index is not None else torch.cuda.current_device()
    if index not in _SM_COUNTS:
        _SM_COUNTS[index] = torch.cuda.get_device_properties(index).multi_processor_count
    return _SM_COUNTS[index]


def tile_config(head_dim: int, dtype: torch.dtype, interpret: bool) -> dict:
    """``BLOCK_M``, ``BLOCK_N``, ``BLOCK_D``, ``num_warps``, ``num_stages`` for this head dim and dtype.

    Hopper-sized tiles (autotune-free): 128 queries x 64 keys at 4 warps and 3 stages for heads up to 64
    in 16-bit types (wgmma, a 3-deep cp.async pipeline in 64 KiB of shared memory at D = 64, as compiled
    for sm_90a), 8 warps and 2 stages up to 128, 64 x 32 tiles for wider heads and for fp32 (twice the
    bytes per tile and IEEE dots). The interpreter gets 16 x 16 tiles so CPU tests stay fast.
    """
    block_d = max(16, next_pow2(head_dim))
    if interpret:
        return {"BLOCK_M": 16, "BLOCK_N": 16, "BLOCK_D": block_d, "num_warps": 4, "num_stages": 1}
    if dtype == torch.float32 or block_d > 128:
        return {"BLOCK_M": 64, "BLOCK_N": 32, "BLOCK_D": block_d, "num_warps": 4, "num_stages": 2}
    if block_d <= 64:
        return {"BLOCK_M": 128, "BLOCK_N": 64, "BLOCK_D": block_d, "num_warps": 4, "num_stages": 3}
    return {"BLOCK_M": 128, "BLOCK_N": 64, "BLOCK_D": block_d, "num_warps": 8, "num_stages": 2}


def num_splits(programs: int, slots: int, sms: int) -> int:
    """How many splits of the key range (flash-decoding) fill a GPU of ``sms`` SMs; from shapes only.

    About :data:`_PROGRAMS_PER_SM_TARGET` programs per SM in all, each split walking at least
    :data:`_MIN_SLOTS_PER_SPLIT` slots, at most :data:`MAX_SPLITS`: ``round(target * sms / programs)`` clamped
    to ``[1, min(slots // 3, MAX_SPLITS)]``. Fitted to a measured sweep (see the constants); the split count
    depends on shapes and the SM count only, so a captured graph keeps it.

    Parameters
    ----------
    programs : int
        Query tiles x heads x batch.
    slots : int
        Slots of the pool (a split takes whole slots).
    sms : int
        Streaming multiprocessors of the device.
    """
    most = min(slots // _MIN_SLOTS_PER_SPLIT, MAX_SPLITS)
    if most <= 1:
        return 1
    return max(1, min(round(_PROGRAMS_PER_SM_TARGET * sms / max(programs, 1)), most))


def _pool_attention_launch(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    slot_valid: torch.Tensor,
    tokens_per_slot: int,
    scale: float,
    splits: int,
) -> torch.Tensor:
    return launch(q, k, v, slot_valid, tokens_per_slot, scale, splits)


def _pool_attention_lse_launch(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    slot_valid: torch.Tensor,
    tokens_per_slot: int,
    scale: float,
    splits: int,
) -> tuple[torch.Tensor, torch.Tensor]:
    return launch(q, k, v, slot_valid, tokens_per_slot, scale, splits, return_lse=True)


def launch(
    q,
    k,
    v,
    slot_valid,
    tokens_per_slot: int,
    scale: float,
    splits: int = 0,
    cfg: dict | None = None,
    return_lse: bool = False,
):
    """The launcher without checks: ``splits`` (0: :func:`num_splits`) and ``cfg`` (None: :func:`tile_config`)
    can be forced, for tests and for retuning on a new card (``benchmarks/bench_attention.py --sweep``).
    ``return_lse``: also each query's log-sum-exp of its scaled scores (natural log, fp32 [B, H, Nq]; -inf for
    a row with no valid slot), as flash-attention returns it, for merging with attention over other keys."""
    B, H, Nq, D = q.shape
    N = tokens_per_slot
    P = k.shape[2] // N
    out = torch.empty((B, H, Nq, D), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, H, Nq), dtype=torch.float32, device=q.device) if return_lse else out
    if out.numel() == 0:
        return (out, lse) if return_lse else out
    interpret = q.device.type != "cuda" or triton_interpreting()
    cfg = tile_config(D, q.dtype, interpret) if cfg is None else cfg
    block_m, block_n, block_d = cfg["BLOCK_M"], cfg["BLOCK_N"], cfg["BLOCK_D"]
    m_tiles = triton.cdiv(Nq, block_m)
    if splits <= 0:
        splits = num_splits(m_tiles * B * H, P, sm_count(q.device))
    splits = min(splits, P)
    # Key offsets inside one slot are int32 in the kernel (the slot base is int64).
    require(
        (N + block_n) * max(abs(k.stride(2)), abs(v.stride(2))) < 2**31,  # the tail block's masked offsets too
        "k/v: one slot spans more than 2**31 elements; pass a denser layout",
    )
    valid_b = slot_valid.view(torch.uint8)  # bool as bytes: a free reinterpretation
    if splits > 1:
        part_o = torch.empty((splits, B * H, Nq, D), dtype=torch.float32, device=q.device)
        part_lse = torch.empty((splits, B * H, Nq), dtype=torch.float32, device=q.device)
    else:
        part_o = part_lse = out  # unused
    with device_guard(q):
        _pool_attention_kernel[(m_tiles, B * H, splits)](
            q,
            k,
            v,
            valid_b,
            out,
            part_o,
            part_lse,
            lse,
            H,
            Nq,
            abs(float(scale)) * _LOG2E,
            *q.stride(),
            *k.stride(),
            *v.stride(),
            *valid_b.stride(),
            *out.stride(),
            P=P,
            N=N,
            D=D,
            SPLITS=splits,
            BLOCK_M=block_m,
            BLOCK_N=block_n,
            BLOCK_D=block_d,
            UPCAST=interpret,
            IEEE=q.dtype == torch.float32,
            NEGATE_Q=float(scale) < 0,
            TAIL_IN_LOOP=cfg.get("TAIL_IN_LOOP", False),
            WRITE_LSE=return_lse,
            num_warps=cfg["num_warps"],
            num_stages=cfg["num_stages"],
        )
        if splits > 1:
            merge_m = 16 if interpret else 64
            _merge_splits_kernel[(triton.cdiv(Nq, merge_m), B * H)](
                part_o,
                part_lse,
                out,
                lse,
                H,
                Nq,
                *out.stride(),
                SPLITS=splits,
                D=D,
                BLOCK_M=merge_m,
                BLOCK_D=block_d,
                WRITE_LSE=return_lse,
                num_warps=4,
            )
    if return_lse:
        return out, lse.mul_(_LN2)  # base 2 in the kernels: ln x = log2 x * ln 2
    return out


_pool_attention_op = torch.library.custom_op("fvkv::pool_attention", _pool_attention_launch, mutates_args=())


@_pool_attention_op.register_fake
def _(q, k, v, slot_valid, tokens_per_slot, scale, splits):
    return q.new_empty(q.shape)


_pool_attention_lse_op = torch.library.custom_op(
    "fvkv::pool_attention_lse", _pool_attention_lse_launch, mutates_args=()
)


@_pool_attention_lse_op.register_fake
def _(q, k, v, slot_valid, tokens_per_slot, scale, splits):
    return q.new_empty(q.shape), q.new_empty(q.shape[:3], dtype=torch.float32)


def pool_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    slot_valid: torch.Tensor,
    tokens_per_slot: int,
    scale: float | None = None,
    *,
    return_lse: bool = False,
    _splits: int = 0,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Attention of ``q`` over the valid slots of a K/V pool; empty slots cost nothing. One or two launches.

    Checks metadata only (no host synchronisation; a row without a valid slot gives zeros, unchecked), so
    it can be captured in a CUDA graph; registered as ``torch.ops.fvkv.pool_attention`` for torch.compile.

    Parameters
    ----------
    q : Tensor[B, H, Nq, D]
        float32, float16 or bfloat16, any strides, on CUDA (or CPU with ``TRITON_INTERPRET=1``);
        ``D <= 256``.
    k, v : Tensor[B, H, P*N, D]
        ``q``'s dtype and device, any strides (a view of the pool): keys ``p*N .. p*N + N - 1`` are slot p.
    slot_valid : BoolTensor[B, P]
        False: an empty slot, never attended (its contents may be anything, NaN included).
    tokens_per_slot : int
        N.
    scale : float, optional
        Softmax scale, default ``1 / sqrt(D)``.
    return_lse : bool
        Also return each query's log-sum-exp of its scaled scores over the valid keys.
    _splits : int
        Private, for tests: force this many splits of the key range (0: the shape heuristic).

    Returns
    -------
    Tensor[B, H, Nq, D]
        Contiguous, ``q``'s dtype.
    Tensor[B, H, Nq], only with ``return_lse``
        fp32, natural log (as flash-attention's), ``-inf`` for a row without a valid slot.
    """
    check_tensor("q", q, ndim=4, dtypes=FLOAT_DTYPES)
    B, H, Nq, D = q.shape
    require(D <= MAX_HEAD_DIM, f"q: head dim must be <= {MAX_HEAD_DIM}, got {D}")
    for name, t in (("k", k), ("v", v)):
        check_tensor(name, t, ndim=4, dtypes=(q.dtype,))
        require(
            t.shape[0] == B and t.shape[1] == H and t.shape[3] == D,
            f"{name} must have shape [{B}, {H}, P*N, {D}], got {list(t.shape)}",
        )
    require(v.shape == k.shape, f"v must have the shape of k {list(k.shape)}, got {list(v.shape)}")
    tokens_per_slot = integer("tokens_per_slot", tokens_per_slot, minimum=1)
    require(
        k.shape[2] % tokens_per_slot == 0 and k.shape[2] > 0,
        f"k: the key length {k.shape[2]} must be a positive multiple of tokens_per_slot={tokens_per_slot}",
    )
    P = k.shape[2] // tokens_per_slot
    check_tensor("slot_valid", slot_valid, ndim=2, dtypes=(torch.bool,))
    require(tuple(slot_valid.shape) == (B, P), f"slot_valid must have shape [{B}, {P}], got {list(slot_valid.shape)}")
    check_same_device(q=q, k=k, v=v, slot_valid=slot_valid)
    scale = D**-0.5 if scale is None else float(scale)
    op, eager = (
        (_pool_attention_lse_op, _pool_attention_lse_launch)
        if return_lse
        else (_pool_attention_op, _pool_attention_launch)
    )
    return eager_or_registered(op, eager, q)(q, k, v, slot_valid, tokens_per_slot, scale, int(_splits))
