"""Pure-torch reference of the fvkv ops: the oracle for every kernel test and the CPU path.

Every function here runs on any device, accumulates in fp32 and performs no host-device
synchronisation, so the torch backend of :class:`fvkv.FrameKVCache` calls them on the hot path
(directly: it produces their inputs itself). Inputs are assumed validated by :mod:`fvkv.ops`, which
documents each op.
"""

from __future__ import annotations

import torch

#: Floor of the L2 norm in the prototype normalisation: an all-zero segment gets prototype 0.
NORM_FLOOR = 1e-12
#: Smallest normal fp32: the divisor of the max-abs scaling below never goes under it (a subnormal divisor would
#: be flushed to zero on some GPUs; the scaling stays exact either way, see :func:`floor_normalize`).
_SCALE_FLOOR = 2.0**-126
#: fp32 units in the last place of 1, per head-dim element, within which a cosine distance counts as 0.
DISTANCE_TIE_ULPS = 4


def prescale(dtype: torch.dtype, count: int) -> float:
    """The power of two that keys are multiplied by before ``count`` of them are summed in fp32.

    ``2**-ceil(log2(count))``, so that a sum of ``count`` finite keys never overflows fp32 (its magnitude stays
    under the largest key's), for fp32 and bf16 keys (fp32's range); 1 for fp16, whose sums cannot overflow.
    A power of two is exact (outside the subnormal range): the sum is the unscaled one times it, bit for bit.
    """
    return 1.0 if dtype == torch.float16 else 2.0 ** -max(0, int(count - 1).bit_length())


def floor_normalize(total: torch.Tensor, floor: float) -> torch.Tensor:
    """``total / max(|total|, floor)`` over the last dim, in fp32, for every finite ``total``.

    The norm is taken of ``total / m`` with ``m = max(max_i |total_i|, 2**-126)``, whose entries are at most 1: it
    neither overflows (finite keys near 1e20 square to inf) nor underflows, and ``u / max(|u|, floor / m)`` with
    ``u = total / m`` is the same quotient. An all-zero row gives 0.

    Parameters
    ----------
    total : Tensor[..., D], float32
    floor : float
        The norm floor in ``total``'s units.

    Returns
    -------
    Tensor[..., D], float32
    """
    m = total.abs().amax(dim=-1, keepdim=True).clamp_min(_SCALE_FLOOR)
    u = total / m
    return u / torch.maximum(u.norm(dim=-1, keepdim=True), floor / m)


def segment_mean(keys: torch.Tensor) -> torch.Tensor:
    """Prototype of each segment: the mean key over heads and tokens, L2-normalised.

    Parameters
    ----------
    keys : Tensor[G, H, N, D]
        G segments (e.g. batch x layers) of H heads, N tokens and head dim D; any float dtype.

    Returns
    -------
    Tensor[G, D], float32
        ``v / max(|v|, 1e-12)`` with ``v = mean_{h, n} keys[g, h, n]`` (fp32 accumulation). The keys are scaled by
        :func:`prescale` before they are summed and the norm is taken of a max-abs scaled copy
        (:func:`floor_normalize`), so finite keys give a finite prototype, of norm 1 unless their mean is (near) 0.
    """
    count = keys.shape[1] * keys.shape[2]
    shift = prescale(keys.dtype, count)
    total = (keys if shift == 1.0 else keys * shift).sum(dim=(1, 2), dtype=torch.float32)
    # |mean| >= NORM_FLOOR  <=>  |total| >= NORM_FLOOR * count * shift (total = mean * count * shift).
    return floor_normalize(total, NORM_FLOOR * count * shift)


def distance_tie_eps(head_dim: int) -> float:
    """Cosine distances within this of 0 are ties (the same direction, up to fp32 rounding).

    ``1 - <u, v>`` of two unit prototypes computed in fp32 is off by at most about ``D + 2`` units of ``2**-24``
    (the accumulation of the D-term dot product, plus each product's rounding), plus each prototype's own
    normalisation error (about ``D / 2 + 2`` units each): under ``2 D + 6`` units in all. Keys that are scaled
    copies of one direction measure +-1.8e-7 (a few units) instead of 0. ``DISTANCE_TIE_ULPS * (D + 2)`` units (4
    (D + 2), above that bound for every D) make them exactly 0, so that the documented tie rule (ties -> the older
    frame), not rounding, decides what stays, on the torch path and the Triton path alike. At D = 64 that is
    1.6e-5: prototypes closer than 0.33 degrees are one direction.
    """
    return DISTANCE_TIE_ULPS * (int(head_dim) + 2) * 2.0**-24


def snap_ties(dist: torch.Tensor, eps: float) -> torch.Tensor:
    """``dist`` with every entry within ``eps`` of 0 set to exactly 0 (see :func:`distance_tie_eps`)."""
    return dist.masked_fill(dist.abs() <= eps, 0.0)


def cosine_distance(a: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    """Cosine distance ``1 - <a_i, b_j>`` between (already normalised) prototypes, in fp32.

    Parameters
    ----------
    a : Tensor[G, C, D]
    b : Tensor[G, C2, D], optional
        Defaults to ``a`` (the square distance matrix). ``C2 = 1`` is the row form used per frame.

    Returns
    -------
    Tensor[G, C, C2], float32
        Raw (the selection snaps near-zero entries to ties with :func:`snap_ties`).
    """
    a32 = a.float()
    b32 = a32 if b is None else b.float()
    return 1.0 - torch.bmm(a32, b32.transpose(1, 2))


def masked_argbest(
    score: torch.Tensor, mask: torch.Tensor, tie_key: torch.Tensor, *, largest: bool = True
) -> torch.Tensor:
    """Index of the best score among masked entries of each row; equal scores go to the smallest key.

    Parameters
    ----------
    score : Tensor[G, C], float
    mask : BoolTensor[G, C]
        Entries that may win. A row without any gives index 0 (callers check ``mask.any``).
    tie_key : LongTensor[G, C]
    largest : bool
        Maximise (default) or minimise the score.

    Returns
    -------
    LongTensor[G]
    """
    # masked_fill with a Python scalar: no host-to-device copy, so this stays capturable in a CUDA graph.
    masked = score.masked_fill(~mask, float("-inf") if largest else float("inf"))
    best = masked.amax(dim=1, keepdim=True) if largest else masked.amin(dim=1, keepdim=True)
    ties = mask & (masked == best)
    return torch.where(ties, tie_key, torch.iinfo(torch.long).max).argmin(dim=1)


def greedy_kcenter(
    dist: torch.Tensor,
    k: int,
    start: torch.Tensor,
    valid: torch.Tensor | None = None,
    tie_key: torch.Tensor | None = None,
    forced: torch.Tensor | None = None,
) -> torch.Tensor:
    """Greedy farthest-first k-center selection, batched over G independent groups.

    ``Q = {start}``, ``m(c) = d(c, start)``; then, until ``k`` are chosen: add the valid, unchosen
    candidate with the largest ``m`` (among equal ``m`` the smallest ``tie_key``), and set
    ``m <- min(m, d(., new))``. ``forced`` candidates (the recent-K reserve) are added right after
    ``start``, in ascending ``tie_key`` order, before any farthest-first step.

    Parameters
    ----------
    dist : Tensor[G, C, C], float
        Symmetric candidate distances; row ``dist[g, i]`` is ``d(i, .)``.
    k : int
        Number of candidates to select (>= 1).
    start : LongTensor[G]
        First selection of each group; it must index a valid candidate.
    valid : BoolTensor[G, C], optional
        Candidates that may be selected (default: all).
    tie_key : LongTensor[G, C], optional
        Tie-break key, smallest wins (default: the candidate index). Keys of valid candidates must
        be distinct.
    forced : BoolTensor[G, C], optional
        Valid candidates selected unconditionally after ``start``.

    Returns
    -------
    LongTensor[G, k]
        Candidate indices in selection order (``[:, 0] == start``); ``-1`` where fewer than ``k``
        candidates are valid.
    """
    G, C, _ = dist.shape
    device = dist.device
    rows = torch.arange(G, device=device)
    big = torch.iinfo(torch.long).max
    if valid is None:
        valid = torch.ones(G, C, dtype=torch.bool, device=device)
    if tie_key is None:
        tie_key = torch.arange(C, device=device).expand(G, C)
    tie_key = tie_key.long()
    start = start.long()
    selection = torch.full((G, k), -1, dtype=torch.long, device=device)
    selection[:, 0] = start
    available = valid.clone()
    # scatter_ with a Python scalar, not `available[rows, start] = False`: assigning a Python value through
    # an index makes a CPU tensor of it first, a host-to-device copy that synchronises on CUDA.
    available.scatter_(1, start[:, None], False)
    cover = dist[rows, start].float()
    for i in range(1, k):
        pick = masked_argbest(cover, available, tie_key)
        if forced is not None:
            pending = forced & available
            forced_pick = torch.where(pending, tie_key, big).argmin(dim=1)
            pick = torch.where(pending.any(dim=1), forced_pick, pick)
        has_pick = available.any(dim=1)
        selection[:, i] = torch.where(has_pick, pick, -1)
        available[rows, pick] &= ~has_pick
        cover = torch.where(has_pick[:, None], torch.minimum(cover, dist[rows, pick].float()), cover)
    return selection


def paged_gather(pool: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Copy blocks of a paged pool into a dense tensor by a block table.

    Parameters
    ----------
    pool : Tensor[S, *block]
        S blocks of any shape and dtype.
    table : LongTensor[G, n]
        Block indices into ``pool``; ``-1`` yields a zero block.

    Returns
    -------
    Tensor[G, n, *block]
        ``out[g, j] = pool[table[g, j]]`` (zeros where ``table[g, j] == -1``).
    """
    present = table >= 0
    blocks = pool[table.clamp_min(0)]
    mask = present.reshape(*present.shape, *([1] * (pool.dim() - 1)))
    return torch.where(mask, blocks, torch.zeros((), dtype=pool.dtype, device=pool.device))


def paged_write(pool: torch.Tensor, table: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """Write dense blocks into a paged pool by a block table (the slot write), in place.

    Parameters
    ----------
    pool : Tensor[S, *block]
        Destination pool, modified in place.
    table : LongTensor[G, n]
        Distinct destination block indices in ``[0, S)``.
    src : Tensor[G, n, *block]
        Blocks to write; same dtype as ``pool``.

    Returns
    -------
    Tensor[S, *block]
        ``pool`` itself, with ``pool[table[g, j]] = src[g, j]``.
    """
    pool[table.reshape(-1)] = src.reshape(-1, *pool.shape[1:])
    return pool


def pool_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    slot_valid: torch.Tensor,
    tokens_per_slot: int,
    scale: float | None = None,
    *,
    return_lse: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Attention of queries over the valid slots of a K/V pool: SDPA with the matching key mask.

    Parameters
    ----------
    q : Tensor[B, H, Nq, D]
    k, v : Tensor[B, H, P*N, D]
        A view of the pool: keys ``p*N .. p*N + N - 1`` belong to slot ``p``; ``q``'s dtype.
    slot_valid : BoolTensor[B, P]
        False: an empty slot, never attended.
    tokens_per_slot : int
        N.
    scale : float, optional
        Softmax scale, default ``1 / sqrt(D)``.
    return_lse : bool
        Also return the log-sum-exp of each query's scaled scores over the valid keys.

    Returns
    -------
    Tensor[B, H, Nq, D]
        ``F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=scale)`` with
        ``mask[b, 0, 0, p*N:(p+1)*N] = slot_valid[b, p]``, in ``q``'s dtype; zeros for a batch row
        without any valid slot (whatever the SDPA backend would give).
    Tensor[B, H, Nq], only with ``return_lse``
        fp32 ``logsumexp`` of ``scale * q @ k^T`` (computed in fp32) over the valid keys; ``-inf`` for a row
        without any valid slot.
    """
    mask = slot_valid.repeat_interleave(tokens_per_slot, dim=1)[:, None, None, :]
    # Empty slots are zeroed first: SDPA's mask adds -inf to their scores, which leaves a NaN key's score NaN (and
    # a 0 weight times a NaN value is NaN); their contents must not matter, as on the Triton path.
    keep = mask.transpose(2, 3)  # [B, 1, P*N, 1]
    k, v = torch.where(keep, k, 0.0), torch.where(keep, v, 0.0)
    out = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=scale)
    out = torch.where(
        slot_valid.any(dim=1)[:, None, None, None], out, torch.zeros((), dtype=out.dtype, device=out.device)
    )
    if not return_lse:
        return out
    s = q.shape[-1] ** -0.5 if scale is None else scale
    scores = (q.float() @ k.float().transpose(-1, -2)) * s
    scores = scores.masked_fill(~mask, float("-inf"))  # [B, 1, 1, P*N] broadcasts over heads and queries
    return out, torch.logsumexp(scores, dim=-1)
