"""The public ops of fvkv: validated at the boundary, then dispatched to Triton or the torch reference.

Each op has the signature of its twin in :mod:`fvkv.reference` plus a keyword ``backend``
(``"auto"`` | ``"triton"`` | ``"torch"``, see :mod:`fvkv.backend`). The Triton kernels live in
``fvkv.kernels`` and are imported only when the Triton backend is chosen.
"""

from __future__ import annotations

import importlib

import torch

from fvkv import _validate as check
from fvkv import reference
from fvkv.backend import resolve_backend

__all__ = ["segment_mean", "cosine_distance", "greedy_kcenter", "paged_gather", "paged_write"]

_INDEX_DTYPES = check.INDEX_DTYPES


#: Widest head the segment-mean kernels take: they hold a row of D fp32 accumulators per thread block.
SEGMENT_MEAN_MAX_HEAD_DIM = 256


def triton_head_dim_unsupported(head_dim: int) -> str | None:
    """Why the Triton segment mean cannot take keys of this head dim (None: it can)."""
    if head_dim > SEGMENT_MEAN_MAX_HEAD_DIM:
        return f"head dim {head_dim} > {SEGMENT_MEAN_MAX_HEAD_DIM} (the segment-mean kernels' limit)"
    return None


def _kernel(module: str, name: str):
    return getattr(importlib.import_module(f"fvkv.kernels.{module}"), name)


def segment_mean(keys: torch.Tensor, *, backend: str = "auto") -> torch.Tensor:
    """Prototype of each segment: mean key over heads and tokens, L2-normalised (floor 1e-12).

    Parameters
    ----------
    keys : Tensor[G, H, N, D]
        float32, float16 or bfloat16.
    backend : str
        ``"auto"``, ``"triton"`` or ``"torch"``. The kernel takes ``D <= 256``: ``"auto"`` runs torch for
        wider heads, ``"triton"`` raises.

    Returns
    -------
    Tensor[G, D], float32
    """
    check.tensor("keys", keys, ndim=4, dtypes=check.FLOAT_DTYPES)
    if min(keys.shape) < 1:
        raise ValueError(f"keys must have no empty dimension, got shape {list(keys.shape)}")
    if resolve_backend(backend, keys.device, triton_head_dim_unsupported(keys.shape[3])) == "triton":
        return _kernel("segment_mean", "segment_mean")(keys)
    return reference.segment_mean(keys)


def cosine_distance(a: torch.Tensor, b: torch.Tensor | None = None, *, backend: str = "auto") -> torch.Tensor:
    """Cosine distance ``1 - <a_i, b_j>`` of normalised prototypes, computed in fp32.

    Parameters
    ----------
    a : Tensor[G, C, D]
    b : Tensor[G, C2, D], optional
        Defaults to ``a``.
    backend : str

    Returns
    -------
    Tensor[G, C, C2], float32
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
    """Greedy farthest-first k-center, batched over G groups (see :func:`fvkv.reference.greedy_kcenter`).

    Parameters
    ----------
    dist : Tensor[G, C, C], float
    k : int, >= 1
    start : LongTensor[G]
    valid : BoolTensor[G, C], optional
    tie_key : LongTensor[G, C], optional
        Smallest wins among equal distances (default: the index).
    forced : BoolTensor[G, C], optional
        Selected right after ``start`` (the recent-K reserve).
    backend : str

    Returns
    -------
    LongTensor[G, k]
        Selection order, ``-1`` past the last valid candidate.
    """
    check.tensor("dist", dist, ndim=3, dtypes=check.FLOAT_DTYPES)
    G, C, C2 = dist.shape
    if C != C2:
        raise ValueError(f"dist must be square in its last two dimensions, got {list(dist.shape)}")
    check.positive_int("k", k)
    check.tensor("start", start, ndim=1, dtypes=_INDEX_DTYPES)
    check.shape("start", start, [G])
    for name, value, dtypes in (("valid", valid, (torch.bool,)), ("tie_key", tie_key, _INDEX_DTYPES),
                                ("forced", forced, (torch.bool,))):
        if value is not None:
            check.tensor(name, value, ndim=2, dtypes=dtypes)
            check.shape(name, value, [G, C])
    check.same_device(dist=dist, start=start, valid=valid, tie_key=tie_key, forced=forced)
    if resolve_backend(backend, dist.device) == "triton":
        return _kernel("kcenter", "greedy_kcenter")(dist, k, start, valid, tie_key, forced)
    return reference.greedy_kcenter(dist, k, start, valid, tie_key, forced)


def paged_gather(pool: torch.Tensor, table: torch.Tensor, *, backend: str = "auto") -> torch.Tensor:
    """Copy pool blocks into a dense tensor by a block table; ``-1`` entries give zero blocks.

    Parameters
    ----------
    pool : Tensor[S, *block]
    table : LongTensor[G, n]
    backend : str

    Returns
    -------
    Tensor[G, n, *block]
    """
    check.tensor("pool", pool)
    if pool.dim() < 1:
        raise ValueError("pool must have at least one dimension (the block index)")
    check.tensor("table", table, ndim=2, dtypes=_INDEX_DTYPES)
    check.same_device(pool=pool, table=table)
    if resolve_backend(backend, pool.device) == "triton":
        return _kernel("paged", "paged_gather")(pool, table)
    return reference.paged_gather(pool, table)


def paged_write(pool: torch.Tensor, table: torch.Tensor, src: torch.Tensor, *, backend: str = "auto") -> torch.Tensor:
    """Write dense blocks into pool slots by a block table, in place (the slot write).

    Parameters
    ----------
    pool : Tensor[S, *block]
    table : LongTensor[G, n]
        Distinct slot indices in ``[0, S)``.
    src : Tensor[G, n, *block]
        Same dtype as ``pool``.
    backend : str

    Returns
    -------
    Tensor[S, *block]
        ``pool``.
    """
    check.tensor("pool", pool)
    if pool.dim() < 1:
        raise ValueError("pool must have at least one dimension (the block index)")
    check.tensor("table", table, ndim=2, dtypes=_INDEX_DTYPES)
    check.tensor("src", src, dtypes=(pool.dtype,))
    check.shape("src", src, [table.shape[0], table.shape[1], *pool.shape[1:]])
    check.same_device(pool=pool, table=table, src=src)
    if resolve_backend(backend, pool.device) == "triton":
        return _kernel("paged", "paged_write")(pool, table, src)
    return reference.paged_write(pool, table, src)
