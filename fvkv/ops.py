"""The public ops of fvkv: each documented and validated here, once, then dispatched to Triton or the torch reference.

Each op has the signature of its twin in :mod:`fvkv.reference` plus a keyword ``backend``
(``"auto"`` | ``"triton"`` | ``"torch"``, see :mod:`fvkv.backend`). Every argument is checked here (rank,
shape, dtype, device, sizes), and an error names the argument. The Triton launchers in ``fvkv.kernels``
are trusted: they check only what keeps a kernel inside its tensors (sizes that address memory, layouts
and strides, the size limits of what one program holds in registers), so call them through these ops.
The kernels are imported only when the Triton backend is chosen; ``backend="auto"`` runs torch for inputs
past a kernel's limit (:mod:`fvkv._spec` holds the limits), ``"triton"`` then raises naming the limit.

What :class:`fvkv.FrameKVCache` runs, and what is a standalone building block:

- ``segment_mean``, ``cosine_distance``, ``greedy_kcenter``: on the Triton path the cache runs none of them
  as such: they are fused into one ``end_frame`` selection kernel (``fvkv.kernels.end_frame``, which shares
  their device code: the prototype partial sums, the distance row, the farthest-first loop). On the torch
  path the cache calls their references (:mod:`fvkv.reference`) directly, its inputs being its own. As ops
  they are building blocks, and the oracle-tested parts of the selection.
- ``paged_write``: the slot write. ``update`` runs its fused per-layer form (``fvkv.kernels.paged.write_frame``
  through a launch planned once per layer, K and V in one launch) on the Triton path, an indexed
  assignment on the torch path; the op itself is the general block write.
- ``paged_gather``: never on the hot path; copies retained blocks into a dense tensor for export,
  inspection and diagnostics.
"""

from __future__ import annotations

import importlib

import torch

from fvkv import _validate as check
from fvkv import reference
from fvkv._spec import KCENTER_MAX_CANDIDATES, head_dim_unsupported
from fvkv.backend import resolve_backend

__all__ = ["segment_mean", "cosine_distance", "greedy_kcenter", "paged_gather", "paged_write", "pool_attention"]

_INDEX_DTYPES = check.INDEX_DTYPES


def _kernel(module: str, name: str):
    return getattr(importlib.import_module(f"fvkv.kernels.{module}"), name)


def segment_mean(keys: torch.Tensor, *, backend: str = "auto") -> torch.Tensor:
    """Prototype of each segment: the mean key over heads and tokens, L2-normalised (floor 1e-12).

    Parameters
    ----------
    keys : Tensor[G, H, N, D]
        G segments (e.g. layers x streams) of H heads, N tokens and head dim D; float32, float16 or
        bfloat16, any strides; no empty dimension.
    backend : str
        ``"auto"``, ``"triton"`` or ``"torch"``. The kernel takes ``D <= fvkv._spec.SEGMENT_MEAN_MAX_HEAD_DIM``
        (256): ``"auto"`` runs torch for wider heads, ``"triton"`` raises.

    Returns
    -------
    Tensor[G, D], float32
        ``v / max(|v|, 1e-12)`` with ``v = mean_{h, n} keys[g, h, n]``, accumulated in fp32 (an all-zero
        segment has prototype 0). Finite keys of any size give a finite prototype, of norm 1 unless their mean
        is below the floor (scaled by a power of two before the sum, the norm taken after a max-abs scaling: see
        :func:`fvkv.reference.segment_mean`). The kernel's partial sums are added in a fixed order: deterministic.

    Raises
    ------
    TypeError, ValueError
        Naming ``keys`` (rank, dtype, an empty dimension) or ``backend``.
    """
    check.tensor("keys", keys, ndim=4, dtypes=check.FLOAT_DTYPES)
    if min(keys.shape) < 1:
        raise ValueError(f"keys must have no empty dimension, got shape {list(keys.shape)}")
    if resolve_backend(backend, keys.device, head_dim_unsupported(keys.shape[3])) == "triton":
        return _kernel("segment_mean", "segment_mean")(keys)
    return reference.segment_mean(keys)


def cosine_distance(a: torch.Tensor, b: torch.Tensor | None = None, *, backend: str = "auto") -> torch.Tensor:
    """Cosine distance ``1 - <a_i, b_j>`` of (already normalised) prototypes, computed in fp32.

    Parameters
    ----------
    a : Tensor[G, C, D]
        float32, float16 or bfloat16 (converted exactly to fp32), any strides.
    b : Tensor[G, C2, D], optional
        Same dtype family and device as ``a``. Defaults to ``a`` (the square matrix, exactly symmetric on
        the Triton path); ``C2 = 1`` is the row form (the new frame against the bank).
    backend : str
        ``"auto"``, ``"triton"`` or ``"torch"``.

    Returns
    -------
    Tensor[G, C, C2], float32
        True fp32 products (no tf32), every entry reduced in the same order on the Triton path, so equal
        prototypes give exactly equal distances. Raw: the cache's selection additionally stores distances within
        :func:`fvkv.reference.distance_tie_eps` of 0 as 0 (:func:`fvkv.reference.snap_ties`).

    Raises
    ------
    TypeError, ValueError
        Naming ``a`` or ``b`` (rank, dtype, device, mismatched G or D) or ``backend``.
    """
    check.tensor("a", a, ndim=3, dtypes=check.FLOAT_DTYPES)
    if b is not None:
        check.tensor("b", b, ndim=3, dtypes=check.FLOAT_DTYPES)
        check.same_device(a=a, b=b)
        if b.shape[0] != a.shape[0] or b.shape[2] != a.shape[2]:
            raise ValueError(f"b must have shape [{a.shape[0]}, *, {a.shape[2]}], got {list(b.shape)}")
    if resolve_backend(backend, a.device) == "triton":
        return _kernel("cosine_distance", "cosine_distance")(a, b)
    return reference.cosine_distance(a, b)


def greedy_kcenter(
    dist: torch.Tensor,
    k: int,
    start: torch.Tensor,
    valid: torch.Tensor | None = None,
    tie_key: torch.Tensor | None = None,
    forced: torch.Tensor | None = None,
    *,
    backend: str = "auto",
) -> torch.Tensor:
    """Greedy farthest-first k-center selection, batched over G independent groups.

    ``Q = {start}``, ``m(c) = d(c, start)``; then, until ``k`` are chosen: add the valid, unchosen candidate
    with the largest ``m`` (among equal ``m`` the smallest ``tie_key``, then the smallest index), and set
    ``m <- min(m, d(., new))``. ``forced`` candidates (the recent-K reserve) are added right after ``start``,
    in ascending ``tie_key`` order, before any farthest-first step. The Triton kernel's selections are
    bit-identical to the reference's, ties and the ``-1`` fill included.

    Parameters
    ----------
    dist : Tensor[G, C, C]
        Symmetric candidate distances (row ``dist[g, i]`` is ``d(i, .)``); float32, float16 or bfloat16,
        finite, any strides; ``C >= 1``. The kernel holds a group's candidates in registers:
        ``C <= fvkv._spec.KCENTER_MAX_CANDIDATES`` (1024); ``"auto"`` runs torch past it.
    k : int
        Number to select, >= 1 (a compile-time constant of the kernel: fixed for a stream).
    start : LongTensor[G]
        int64 or int32: the first selection of each group; it must index a valid candidate.
    valid : BoolTensor[G, C], optional
        Candidates that may be selected (default: all).
    tie_key : LongTensor[G, C], optional
        int64 or int32, distinct among valid candidates, below ``2**63 - 1``; smallest wins among equal
        coverage (default: the index).
    forced : BoolTensor[G, C], optional
        Valid candidates selected unconditionally right after ``start``.
    backend : str
        ``"auto"``, ``"triton"`` or ``"torch"``.

    Returns
    -------
    LongTensor[G, k]
        Candidate indices in selection order (``[:, 0] == start``); ``-1`` where fewer than ``k``
        candidates are valid.

    Raises
    ------
    TypeError, ValueError
        Naming the argument (rank, shape, dtype, device; ``k`` not an int >= 1) or ``backend``; and, where
        the values can be read without a host sync on the hot path (see :func:`pool_attention`), naming the
        argument whose values break the preconditions above.
    """
    check.tensor("dist", dist, ndim=3, dtypes=check.FLOAT_DTYPES)
    G, C, C2 = dist.shape
    if C != C2:
        raise ValueError(f"dist must be square in its last two dimensions, got {list(dist.shape)}")
    if C < 1:
        raise ValueError(f"dist must hold at least one candidate, got shape {list(dist.shape)}")
    check.positive_int("k", k)
    check.tensor("start", start, ndim=1, dtypes=_INDEX_DTYPES)
    check.shape("start", start, [G])
    for name, value, dtypes in (
        ("valid", valid, (torch.bool,)),
        ("tie_key", tie_key, _INDEX_DTYPES),
        ("forced", forced, (torch.bool,)),
    ):
        if value is not None:
            check.tensor(name, value, ndim=2, dtypes=dtypes)
            check.shape(name, value, [G, C])
    check.same_device(dist=dist, start=start, valid=valid, tie_key=tie_key, forced=forced)
    _check_kcenter_values(dist, start, valid, tie_key, forced)
    unsupported = None
    if C > KCENTER_MAX_CANDIDATES:
        unsupported = f"{C} candidates > {KCENTER_MAX_CANDIDATES} (the k-center kernel's limit)"
    if resolve_backend(backend, dist.device, unsupported) == "triton":
        return _kernel("kcenter", "greedy_kcenter")(dist, k, start, valid, tie_key, forced)
    return reference.greedy_kcenter(dist, k, start, valid, tie_key, forced)


def _check_kcenter_values(dist, start, valid, tie_key, forced) -> None:
    """Raise ``ValueError`` naming the argument whose values break :func:`greedy_kcenter`'s preconditions.

    Checked where :func:`_values_readable` allows: ``dist`` finite, ``start`` a valid candidate of its group,
    ``tie_key`` distinct among valid candidates, ``forced`` only on valid candidates.
    """
    if not _values_readable(start):
        return
    G, C, _ = dist.shape
    if not bool(torch.isfinite(dist).all()):
        raise ValueError("dist must be finite (NaN or inf distances give no farthest candidate)")
    outside = ((start < 0) | (start >= C)).nonzero().flatten().tolist()
    if outside:
        raise ValueError(f"start[{outside[0]}] = {int(start[outside[0]])} is not a candidate index in [0, {C})")
    ok = torch.ones(G, C, dtype=torch.bool, device=dist.device) if valid is None else valid
    invalid = (~ok.gather(1, start.long()[:, None])).flatten().nonzero().flatten().tolist()
    if invalid:
        raise ValueError(f"start[{invalid[0]}] = {int(start[invalid[0]])} indexes an invalid candidate of its group")
    if forced is not None and bool((forced & ~ok).any()):
        raise ValueError("forced marks a candidate that is not valid")
    if tie_key is not None:
        # Sorted with the invalid candidates pushed past every valid key: a repeat is two equal neighbours.
        top = torch.iinfo(torch.long).max
        keys = tie_key.long().masked_fill(~ok, top).sort(dim=1).values
        repeats = ((keys[:, 1:] == keys[:, :-1]) & (keys[:, 1:] != top)).any(dim=1).nonzero().flatten().tolist()
        if repeats:
            raise ValueError(f"tie_key must be distinct among the valid candidates (group {repeats[0]} repeats one)")


def paged_gather(pool: torch.Tensor, table: torch.Tensor, *, backend: str = "auto") -> torch.Tensor:
    """Copy pool blocks into a dense tensor by a block table; ``-1`` entries give zero blocks.

    Parameters
    ----------
    pool : Tensor[S, *block]
        S blocks of any shape and dtype (copied bit-exactly). On the Triton path a block may have any
        strides that collapse to at most 3 strided dimensions (e.g. a permuted ``[P, H, N, D]`` view of an
        ``[H, P, N, D]`` pool); contiguous is fastest.
    table : LongTensor[G, n]
        int64 or int32 block indices into ``pool``, on its device; ``-1`` yields a zero block. Another index
        outside ``[0, S)`` raises ``ValueError`` where it can be read without a host sync on the hot path
        (see :func:`pool_attention`'s empty-row check); elsewhere the kernel gathers zeros for it.
    backend : str
        ``"auto"``, ``"triton"`` or ``"torch"``.

    Returns
    -------
    Tensor[G, n, *block]
        Contiguous; ``out[g, j] = pool[table[g, j]]``.

    Raises
    ------
    TypeError, ValueError
        Naming ``pool`` or ``table`` (rank, dtype, device) or ``backend``.
    """
    check.tensor("pool", pool)
    if pool.dim() < 1:
        raise ValueError("pool must have at least one dimension (the block index)")
    check.tensor("table", table, ndim=2, dtypes=_INDEX_DTYPES)
    check.same_device(pool=pool, table=table)
    _check_table(table, pool.shape[0], write=False)
    if resolve_backend(backend, pool.device) == "triton":
        return _kernel("paged", "paged_gather")(pool, table)
    return reference.paged_gather(pool, table)


def paged_write(pool: torch.Tensor, table: torch.Tensor, src: torch.Tensor, *, backend: str = "auto") -> torch.Tensor:
    """Write dense blocks into pool slots by a block table, in place (the slot write).

    Parameters
    ----------
    pool : Tensor[S, *block]
        Destination, modified in place; any dtype, block strides as in :func:`paged_gather`.
    table : LongTensor[G, n]
        int64 or int32, distinct slot indices in ``[0, S)``, on ``pool``'s device. Others raise ``ValueError``
        before anything is written where they can be read (as for :func:`paged_gather`); elsewhere the kernel
        writes nothing for an index outside that range.
    src : Tensor[G, n, *block]
        ``pool``'s dtype, any strides.
    backend : str
        ``"auto"``, ``"triton"`` or ``"torch"``.

    Returns
    -------
    Tensor[S, *block]
        ``pool`` itself, with ``pool[table[g, j]] = src[g, j]``.

    Raises
    ------
    TypeError, ValueError
        Naming ``pool``, ``table`` or ``src`` (rank, shape, dtype, device) or ``backend``.
    """
    check.tensor("pool", pool)
    if pool.dim() < 1:
        raise ValueError("pool must have at least one dimension (the block index)")
    check.tensor("table", table, ndim=2, dtypes=_INDEX_DTYPES)
    check.tensor("src", src, dtypes=(pool.dtype,))
    check.shape("src", src, [table.shape[0], table.shape[1], *pool.shape[1:]])
    check.same_device(pool=pool, table=table, src=src)
    _check_table(table, pool.shape[0], write=True)
    if resolve_backend(backend, pool.device) == "triton":
        return _kernel("paged", "paged_write")(pool, table, src)
    return reference.paged_write(pool, table, src)


#: Widest head the Triton pool attention takes (a [BLOCK_M, D] fp32 accumulator per program).
POOL_ATTENTION_MAX_HEAD_DIM = 256


def _values_readable(t: torch.Tensor) -> bool:
    """Whether an op may read ``t``'s values on the host to check them.

    CPU tensors always (no device to wait for). CUDA tensors in eager calls (one host sync of a small
    reduction) but not while a CUDA graph is being captured, under ``torch.compile``, or while
    ``torch.cuda.set_sync_debug_mode`` asks to be told about syncs; fake and meta tensors never.
    """
    if torch.compiler.is_compiling() or type(t) is not torch.Tensor:
        return False
    if t.device.type == "cuda":
        return not torch.cuda.is_current_stream_capturing() and torch.cuda.get_sync_debug_mode() == 0
    return t.device.type == "cpu"


def _rows_without_valid_slot(slot_valid: torch.Tensor) -> list[int] | None:
    """Batch rows of ``slot_valid`` with no True entry, or None where looking would cost a host sync."""
    if not _values_readable(slot_valid):
        return None
    return (~slot_valid.any(dim=1)).nonzero().flatten().tolist()


def _check_table(table: torch.Tensor, slots: int, *, write: bool) -> None:
    """Raise ``ValueError`` naming ``table`` for an index the op would not honour, before anything is written.

    A write takes distinct indices in ``[0, S)``; a gather indices in ``[0, S)`` or ``-1``. Checked where
    :func:`_values_readable` allows (the kernels themselves skip an out-of-range index: they cannot report it).
    """
    if not _values_readable(table) or not table.numel():
        return
    low = 0 if write else -1
    bad = ((table < low) | (table >= slots)).nonzero()
    if len(bad):
        g, j = bad[0].tolist()
        allowed = f"[0, {slots})" if write else f"[0, {slots}) or -1"
        raise ValueError(f"table[{g}, {j}] = {int(table[g, j])} is not a slot index in {allowed}")
    if write and torch.unique(table).numel() != table.numel():
        raise ValueError("table must hold distinct slot indices for a write (two blocks into one slot)")


#: Largest finite fp32, the ceiling of every attention score (the kernel works in base 2: scores times log2 e).
_FP32_MAX = float(torch.finfo(torch.float32).max)
_LOG2E = 1.4426950408889634


def _check_score_range(q, k, slot_valid, tokens_per_slot: int, scale: float, default: bool) -> None:
    """Raise ``ValueError`` naming ``scale`` when ``q @ k * scale`` could leave fp32's range (then softmax is NaN).

    Bound: ``|q . k| <= D max|q| max|k|`` over the valid slots' keys (an empty slot's never count), times
    ``max(1, |scale| log2 e)`` (the dot product itself, then the base-2 score the kernel exponentiates), must stay
    <= the largest fp32. Checked where the values can be read (:func:`_values_readable`); a NaN input is not
    refused here (NaN in gives NaN out, as SDPA).
    """
    if not (_values_readable(q) and _values_readable(k) and _values_readable(slot_valid)) or not q.numel():
        return
    B, H, T, D = k.shape
    q_max = float(q.abs().amax())
    keys = k.unflatten(2, (T // tokens_per_slot, tokens_per_slot)).abs()
    k_max = float(torch.where(slot_valid[:, None, :, None, None], keys, 0).amax())
    bound = D * q_max * k_max * max(1.0, abs(scale) * _LOG2E)
    if bound > _FP32_MAX:  # False for NaN
        what = f"scale (the default 1/sqrt({D}))" if default else f"scale={scale:g}"
        raise ValueError(
            f"{what} lets q @ k * scale overflow fp32: with |q| up to {q_max:.3g} and the valid keys' |k| up to "
            f"{k_max:.3g}, scores reach {bound:.3g} > {_FP32_MAX:.3g} and softmax would be NaN; scale must keep "
            "q @ k * scale finite in fp32 (a smaller scale, or smaller q and k)"
        )


def pool_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    slot_valid: torch.Tensor,
    tokens_per_slot: int,
    scale: float | None = None,
    *,
    backend: str = "auto",
    return_lse: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Attention of queries over the valid slots of a K/V cache pool (empty slots are never attended).

    Equals ``F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=scale)`` with
    ``mask[b, 0, 0, p*N:(p+1)*N] = slot_valid[b, p]``. The Triton kernel reads ``k``/``v`` in place
    (any strides), skips the key blocks of empty slots on the device, splits the key range over the grid
    when the queries alone cannot fill the GPU, and is CUDA-graph safe; see ``fvkv.kernels.pool_attention``.

    Parameters
    ----------
    q : Tensor[B, H, Nq, D]
        float32, float16 or bfloat16.
    k, v : Tensor[B, H, P*N, D]
        ``q``'s dtype and device; a view of the pool (keys ``p*N .. p*N + N - 1`` are slot ``p``), any
        strides. The contents of empty slots do not matter (NaN included).
    slot_valid : BoolTensor[B, P]
        False: an empty slot. Every batch row needs at least one valid slot: a row without one raises
        ``ValueError`` where that can be checked without a host sync in the way (CPU tensors always;
        CUDA tensors in eager calls, at the cost of one sync, but not during CUDA-graph capture, under
        ``torch.compile`` or with a sync debug mode set). Unchecked, such a row yields zeros.
    tokens_per_slot : int
        N, >= 1; ``k.shape[2]`` must be a multiple of it.
    scale : float, optional
        Softmax scale, default ``1 / sqrt(D)``; finite, and (where the values can be read, as for the empty-row
        check) small enough that ``q @ k * scale`` stays finite in fp32: ``D max|q| max|k| max(1, |scale| log2 e)``
        at most fp32's largest value, over the valid slots' keys. Past it a ``ValueError`` names ``scale``.
    backend : str
        ``"auto"``, ``"triton"`` or ``"torch"``. The kernel takes ``D <= 256``: ``"auto"`` runs torch for
        wider heads, ``"triton"`` raises.
    return_lse : bool
        Also return each query's log-sum-exp over the valid keys, to merge this attention with attention over
        other keys exactly (as flash-attention's split-KV merge does).

    Returns
    -------
    Tensor[B, H, Nq, D]
        In ``q``'s dtype (contiguous on the Triton path).
    Tensor[B, H, Nq], only with ``return_lse``
        fp32: ``logsumexp_j(scale * q . k_j)`` over the valid keys (natural log).
    """
    check.tensor("q", q, ndim=4, dtypes=check.FLOAT_DTYPES)
    B, H, Nq, D = q.shape
    if min(B, H, D) < 1:
        raise ValueError(f"q must have no empty batch, head or head-dim dimension, got shape {list(q.shape)}")
    for name, t in (("k", k), ("v", v)):
        check.tensor(name, t, ndim=4, dtypes=(q.dtype,))
        check.shape(name, t, [B, H, None, D])
    if v.shape != k.shape:
        raise ValueError(f"v must have the shape of k {list(k.shape)}, got {list(v.shape)}")
    check.positive_int("tokens_per_slot", tokens_per_slot)
    T = k.shape[2]
    if T == 0 or T % tokens_per_slot:
        raise ValueError(f"k: the key length {T} must be a positive multiple of tokens_per_slot={tokens_per_slot}")
    P = T // tokens_per_slot
    check.tensor("slot_valid", slot_valid, ndim=2, dtypes=(torch.bool,))
    check.shape("slot_valid", slot_valid, [B, P])
    check.same_device(q=q, k=k, v=v, slot_valid=slot_valid)
    if scale is not None:
        if isinstance(scale, bool) or not isinstance(scale, (int, float)):
            raise TypeError(f"scale must be a float or None, got {type(scale).__name__}")
        scale = float(scale)
        if not abs(scale) < float("inf"):  # NaN too
            raise ValueError(f"scale must be finite, got {scale}")
    empty_rows = _rows_without_valid_slot(slot_valid)
    if empty_rows:
        raise ValueError(f"slot_valid: batch rows {empty_rows} have no valid slot (every row needs one to attend to)")
    _check_score_range(q, k, slot_valid, tokens_per_slot, D**-0.5 if scale is None else scale, scale is None)
    unsupported = None
    if D > POOL_ATTENTION_MAX_HEAD_DIM:
        unsupported = f"head dim {D} > {POOL_ATTENTION_MAX_HEAD_DIM} (the pool-attention kernel's limit)"
    if resolve_backend(backend, q.device, unsupported) == "triton":
        # A plain import rather than _kernel's importlib call: torch.compile traces it (the layer's
        # attention sits inside compiled frame steps).
        from fvkv.kernels.pool_attention import pool_attention as kernel

        return kernel(q, k, v, slot_valid, tokens_per_slot, scale, return_lse=bool(return_lse))
    return reference.pool_attention(q, k, v, slot_valid, tokens_per_slot, scale, return_lse=bool(return_lse))
