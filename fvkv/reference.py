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


def segment_mean(keys: torch.Tensor) -> torch.Tensor:
    """Prototype of each segment: the mean key over heads and tokens, L2-normalised.

    Parameters
    ----------
    keys : Tensor[G, H, N, D]
        G segments (e.g. batch x layers) of H heads, N tokens and head dim D; any float dtype.

    Returns
    -------
    Tensor[G, D], float32
        ``v / max(|v|, 1e-12)`` with ``v = mean_{h, n} keys[g, h, n]`` (fp32 accumulation).
    """
    count = keys.shape[1] * keys.shape[2]
    mean = keys.sum(dim=(1, 2), dtype=torch.float32) / count
    return mean / mean.norm(dim=-1, keepdim=True).clamp_min(NORM_FLOOR)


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
) -> torch.Tensor:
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

    Returns
    -------
    Tensor[B, H, Nq, D]
        ``F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=scale)`` with
        ``mask[b, 0, 0, p*N:(p+1)*N] = slot_valid[b, p]``, in ``q``'s dtype; zeros for a batch row
        without any valid slot (whatever the SDPA backend would give).
    """
    mask = slot_valid.repeat_interleave(tokens_per_slot, dim=1)[:, None, None, :]
    # Empty slots are zeroed first: SDPA's mask adds -inf to their scores, which leaves a NaN key's score NaN (and
    # a 0 weight times a NaN value is NaN); their contents must not matter, as on the Triton path.
    keep = mask.transpose(2, 3)  # [B, 1, P*N, 1]
    k, v = torch.where(keep, k, 0.0), torch.where(keep, v, 0.0)
    out = torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=scale)
    return torch.where(
        slot_valid.any(dim=1)[:, None, None, None], out, torch.zeros((), dtype=out.dtype, device=out.device)
    )
