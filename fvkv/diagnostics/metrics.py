"""Measures of what a bounded KV memory keeps: directional contrast, attention entropy, dispersion, coverage.

These measure the FrameVGGT paper's argument on real caches: token-level retention concentrates attention
(low entropy, small effective memory) and fragments frames, while frame-level retention keeps the
directional dispersion of whole frames and covers the history.

Definitions (the FrameVGGT paper's, over L2-normalised keys ``u_i = k_i / max(|k_i|, 1e-12)``, as for
prototypes), for a query's key set split into R, the keys of the frames within the last ``w`` frames of the
query (its own frame included), and N, the rest:

- **Reference direction** ``mu_R = m_R / max(|m_R|, 1e-12)`` with ``m_R = mean_{i in R} u_i``: the normalised
  mean direction of R (0 when R's keys cancel).
- **Agreements** ``A_R = mean_{i in R} cos(u_i, mu_R)`` and ``A_N = mean_{j in N} cos(u_j, mu_R)``, **both
  against the same** ``mu_R``. For unit keys ``A_R = <m_R, mu_R> = |m_R|`` in ``[0, 1]``, and
  ``A_N = <m_N, mu_R>``, the projection of N's mean on R's direction, in ``[-1, 1]`` (negative when the
  history points away from the recent keys).
- **Directional contrast** ``Delta_k = A_R - A_N``, in ``[-1, 2]``.
- **Identity**: for unit keys ``|u_i - mu_R|^2 = 2 - 2 cos(u_i, mu_R)``, so
  ``A_R = 1 - (1 / (2 |R|)) sum_{i in R} |u_i - mu_R|^2``.
- **Dispersion** of a group t (a frame's keys): ``sigma_t^2 = mean_{i in t} |u_i - mu_t|^2`` with
  ``mu_t = mean_{i in t} u_i`` (the mean, not normalised); for unit keys ``sigma_t^2 = 1 - |mu_t|^2``.
- **The bound** (paper): with S_t the keys of frame t in R and ``w_t = |S_t| / |R|`` its share,
  ``Delta_k <= 1 - (1/2) sum_t w_t sigma_t^2 - A_N``.
  Proof: ``m_R = sum_t w_t mu_t``, so ``A_R = |m_R| <= sum_t w_t |mu_t|`` (triangle inequality). For each
  frame ``|mu_t|^2 = mean_{i in t} |u_i|^2 - sigma_t^2 <= 1 - sigma_t^2``, and ``sqrt(1 - x) <= 1 - x / 2``
  for ``x`` in ``[0, 1]`` (square both sides: ``1 - x <= 1 - x + x^2 / 4``), so ``|mu_t| <= 1 - sigma_t^2 / 2``.
  Hence ``A_R <= 1 - (1/2) sum_t w_t sigma_t^2``; subtract ``A_N``. Equality needs every frame of R to point
  one way (``mu_t`` parallel) and no spread (``sigma_t = 0``); the slack grows with the spread as
  ``1 - x/2 - sqrt(1 - x)``, i.e. about ``x^2 / 8``.
- **Mean-direction energy** ``|mean_{i in S} u_i|^2`` of a key set S: the mean pairwise cosine over all
  ordered pairs of S, self-pairs included (``A_R^2`` for the set R of unit keys); kept as an inspection helper.
- **Attention entropy** ``H = -sum_j p_j log p_j``, ``p = softmax(scores)``, natural log; the **effective
  memory size** ``s_eff = exp(H)`` is the number of keys a uniform attention with that entropy would read.
- **Covering radius** of a retained set Q over the history F: ``max_{f in F} min_{q in Q} (1 - <v_f, v_q>)``,
  the k-center objective greedy farthest-first minimises.

Everything is pure torch; half-precision inputs are computed in fp32, fp64 stays fp64. Bad input raises a
``ValueError`` naming the argument. Reading results back (``float(...)``) is a host sync: these are for
inspection, never for the hot path.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from fvkv import _validate as check

_EPS = 1e-12


# ---------------------------------------------------------------------------------------------- helpers
def _float(t: torch.Tensor) -> torch.Tensor:
    """fp64 stays fp64; everything else is computed in fp32."""
    return t if t.dtype == torch.float64 else t.float()


def _check_keys(name: str, keys, *, ndim: int | None = 2) -> torch.Tensor:
    check.tensor(name, keys, ndim=ndim)
    if not keys.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got {keys.dtype}")
    if keys.dim() < 2:
        raise ValueError(f"{name} must have at least 2 dimensions [..., n, d], got shape {tuple(keys.shape)}")
    if keys.shape[-1] < 1:
        raise ValueError(f"{name} must have a non-empty last (feature) dimension, got shape {tuple(keys.shape)}")
    if not bool(torch.isfinite(keys).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return keys


def _check_index(name: str, value, n: int, *, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    check.tensor(name, value, ndim=1)
    if value.dtype != dtype:
        raise ValueError(f"{name} must have dtype {str(dtype).replace('torch.', '')}, got {value.dtype}")
    if value.shape[0] != n:
        raise ValueError(f"{name} must have shape [{n}] (one entry per key), got {list(value.shape)}")
    if value.device != device:
        raise ValueError(f"{name} must be on {device} (the keys' device), got {value.device}")
    return value


def normalize_keys(keys: torch.Tensor) -> torch.Tensor:
    """L2-normalise the last dimension with a floor, ``u = k / max(|k|, 1e-12)`` (an all-zero key stays 0).

    Parameters
    ----------
    keys : Tensor[..., d], floating point

    Returns
    -------
    Tensor[..., d]
        fp32 (fp64 for fp64 input).
    """
    k = _float(keys)
    return k / k.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def mean_direction_energy(keys: torch.Tensor) -> float:
    """``|mean of the normalised keys|^2``, the mean pairwise cosine similarity of S (self-pairs included).

    Not the paper's agreement: for unit keys ``A_R = |mean_R u|`` (:func:`contrast_terms`), whose square this is.

    Parameters
    ----------
    keys : Tensor[n, d], n >= 1

    Returns
    -------
    float in [0, 1]
    """
    _check_keys("keys", keys)
    if keys.shape[0] < 1:
        raise ValueError("keys must hold at least one key (shape [n >= 1, d])")
    return float(normalize_keys(keys).mean(dim=0).pow(2).sum())


# ---------------------------------------------------------------------------------------------- contrast
def local_mask(frames: torch.Tensor, query_frame: int, window: int) -> torch.Tensor:
    """Which keys belong to R, the frames within the last ``window`` frames of the query.

    Parameters
    ----------
    frames : LongTensor[n]
        Stream index of the frame each key came from (all >= 0 and <= ``query_frame``).
    query_frame : int
        Stream index of the query's frame.
    window : int
        w >= 1: R holds the frames ``query_frame - w + 1 ... query_frame`` (w = 1: the query's own frame).

    Returns
    -------
    BoolTensor[n]
        True for keys in R, False for keys in N.
    """
    check.tensor("frames", frames, ndim=1, dtypes=(torch.long,))
    query_frame = check.integer("query_frame", query_frame, minimum=0)
    window = check.integer("window", window, minimum=1)
    if frames.numel() and (bool((frames < 0).any()) or bool((frames > query_frame).any())):
        raise ValueError(
            f"frames must lie in [0, query_frame={query_frame}] (a key cannot come from a later "
            f"frame; pass only occupied slots), got range [{int(frames.min())}, {int(frames.max())}]"
        )
    return query_frame - frames < window


def directional_contrast(keys: torch.Tensor, local: torch.Tensor) -> float:
    """Directional contrast ``Delta_k = A_R - A_N`` of a key set split into recent (R) and non-recent (N) keys.

    Parameters
    ----------
    keys : Tensor[n, d]
        The keys a query attends to (any norm: they are L2-normalised here).
    local : BoolTensor[n]
        True for keys in R (frames within the last w frames of the query, see :func:`local_mask`).
        Both R and N must be non-empty.

    Returns
    -------
    float in [-1, 2]
        ``A_R - A_N`` with ``mu_R`` the normalised mean of R's normalised keys, ``A_R = mean_{i in R}
        cos(k_i, mu_R)`` and ``A_N = mean_{j in N} cos(k_j, mu_R)`` (the same reference ``mu_R``).
        Positive: the recent keys agree with their own direction more than the retained history does.
    """
    _check_keys("keys", keys)
    _check_index("local", local, keys.shape[0], dtype=torch.bool, device=keys.device)
    n_r = int(local.sum())
    if n_r == 0 or n_r == keys.shape[0]:
        raise ValueError(
            f"local must mark at least one key True (R) and one False (N); got {n_r} of {keys.shape[0]} True"
        )
    a_r, a_n, _ = contrast_terms(keys, local, torch.zeros_like(local, dtype=torch.long))
    return float(a_r - a_n)


def contrast_bound(keys: torch.Tensor, local: torch.Tensor, groups: torch.Tensor) -> float:
    """The paper's upper bound on :func:`directional_contrast`: ``1 - (1/2) sum_t w_t sigma_t^2 - A_N``.

    Parameters
    ----------
    keys : Tensor[n, d]
    local : BoolTensor[n]
        True for keys in R (both R and N non-empty).
    groups : LongTensor[n]
        Frame of each key (any non-negative labels); the groups t are the frames of R's keys.

    Returns
    -------
    float
        The bound; ``directional_contrast(keys, local) <= contrast_bound(keys, local, groups)``.
    """
    _check_keys("keys", keys)
    _check_index("local", local, keys.shape[0], dtype=torch.bool, device=keys.device)
    _check_index("groups", groups, keys.shape[0], dtype=torch.long, device=keys.device)
    if groups.numel() and bool((groups < 0).any()):
        raise ValueError("groups must be >= 0")
    n_r = int(local.sum())
    if n_r == 0 or n_r == keys.shape[0]:
        raise ValueError(
            f"local must mark at least one key True (R) and one False (N); got {n_r} of {keys.shape[0]} True"
        )
    _, a_n, spread = contrast_terms(keys, local, torch.unique(groups, return_inverse=True)[1])
    return float(1.0 - 0.5 * spread - a_n)


def contrast_terms(
    keys: torch.Tensor, local: torch.Tensor, groups: torch.Tensor, valid: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched core of the contrast diagnostics: ``A_R``, ``A_N`` and ``sum_t w_t sigma_t^2`` over R.

    Unvalidated (callers validate); used per head and layer on whole caches, where a Python loop over
    heads with boolean indexing would cost more than the attention itself.

    Parameters
    ----------
    keys : Tensor[..., n, d]
    local : BoolTensor broadcastable to keys.shape[:-1]
        True for keys in R.
    groups : LongTensor broadcastable to keys.shape[:-1]
        Group (frame) of each key as ids in ``[0, G)`` (compact them, e.g. ``torch.unique(...,
        return_inverse=True)``: the work is O(G d) per leading index).
    valid : BoolTensor broadcastable to keys.shape[:-1], optional
        Keys to consider (e.g. occupied cache slots); default all.

    Returns
    -------
    a_r, a_n, spread : Tensor[...]
        ``A_R = mean_R cos(u, mu_R)``, ``A_N = mean_N cos(u, mu_R)`` (``mu_R`` the normalised mean of R's
        normalised keys ``u``) and ``sum_{t in R} w_t sigma_t^2``; NaN where R (or, for ``a_n``, N) is empty.
        ``directional_contrast = a_r - a_n`` and ``contrast_bound = 1 - spread / 2 - a_n``.
    """
    u = normalize_keys(keys)
    shape = u.shape[:-1]
    valid = torch.ones(shape, dtype=torch.bool, device=u.device) if valid is None else valid.expand(shape)
    in_r = (local.expand(shape) & valid).to(u.dtype)
    in_n = (~local.expand(shape) & valid).to(u.dtype)
    n_r, n_n = in_r.sum(-1), in_n.sum(-1)
    m_r = (in_r[..., None] * u).sum(-2) / n_r[..., None]  # mean of R's unit keys
    m_n = (in_n[..., None] * u).sum(-2) / n_n[..., None]
    mu_r = m_r / m_r.norm(dim=-1, keepdim=True).clamp_min(_EPS)  # the common reference direction
    # mean_i cos(u_i, mu_R) = <mean_i u_i, mu_R>: cos with a unit key is a dot product, a zero key scores 0.
    a_r = (m_r * mu_r).sum(-1)
    a_n = (m_n * mu_r).sum(-1)
    # sum_t w_t sigma_t^2 = (1/|R|) sum_t (sum_{i in t} |u_i|^2 - |sum_{i in t} u_i|^2 / n_t).
    count, sums, sq = _group_sums(u, groups.expand(shape), in_r)
    spread = (sq.sum(-1) - (sums.pow(2).sum(-1) / count.clamp_min(1)).sum(-1)) / n_r
    return a_r, a_n, spread


def group_dispersion(
    keys: torch.Tensor, groups: torch.Tensor, valid: torch.Tensor | None = None, num_groups: int | None = None
) -> torch.Tensor:
    """Batched :func:`dispersion`: ``sigma_t^2`` of every group, for every leading index (unvalidated).

    Parameters
    ----------
    keys : Tensor[..., n, d]
    groups : LongTensor broadcastable to keys.shape[:-1]
        Ids in ``[0, G)``.
    valid : BoolTensor broadcastable to keys.shape[:-1], optional
        Keys to count; default all.
    num_groups : int, optional
        G; default ``groups.max() + 1``.

    Returns
    -------
    Tensor[..., G]
        NaN for a group with no (valid) key.
    """
    u = normalize_keys(keys)
    shape = u.shape[:-1]
    weight = torch.ones(shape, dtype=torch.bool, device=u.device) if valid is None else valid.expand(shape)
    count, sums, sq = _group_sums(u, groups.expand(shape), weight.to(u.dtype), num_groups)
    # mean |u - mu|^2 = mean |u|^2 - |mu|^2 (exact for any key, zero keys included); clamp the rounding.
    return (sq / count - (sums / count[..., None]).pow(2).sum(-1)).clamp_min(0.0)


def _group_sums(u: torch.Tensor, groups: torch.Tensor, weight: torch.Tensor, num_groups: int | None = None):
    """Per-group weighted count [..., G], sum of u [..., G, d] and sum of |u|^2 [..., G] (scatter, no one-hot)."""
    G = num_groups if num_groups is not None else (int(groups.max()) + 1 if groups.numel() else 1)
    lead = u.shape[:-2]
    count = torch.zeros(*lead, G, dtype=u.dtype, device=u.device).scatter_add_(-1, groups, weight)
    sums = torch.zeros(*lead, G, u.shape[-1], dtype=u.dtype, device=u.device).scatter_add_(
        -2, groups[..., None].expand(u.shape), u * weight[..., None]
    )
    sq = torch.zeros(*lead, G, dtype=u.dtype, device=u.device).scatter_add_(-1, groups, weight * u.pow(2).sum(-1))
    return count, sums, sq


# ---------------------------------------------------------------------------------------------- attention
def attention_entropy(scores: torch.Tensor) -> torch.Tensor:
    """Entropy of ``softmax(scores)`` over the last dimension (natural log).

    Parameters
    ----------
    scores : Tensor[..., n]
        Attention logits (e.g. ``q @ k^T / sqrt(d)``); ``-inf`` marks masked keys (probability 0). Every
        row needs at least one finite score; NaN and ``+inf`` are rejected.

    Returns
    -------
    Tensor[...]
        ``H = logsumexp(s) - sum_j p_j s_j`` in ``[0, log n_valid]``; fp32 (fp64 for fp64 input).
    """
    check.tensor("scores", scores)
    if not scores.is_floating_point():
        raise ValueError(f"scores must be a floating-point tensor, got {scores.dtype}")
    if scores.dim() < 1 or scores.shape[-1] < 1:
        raise ValueError(f"scores must have a non-empty last dimension, got shape {tuple(scores.shape)}")
    if bool(torch.isnan(scores).any()) or bool(torch.isposinf(scores).any()):
        raise ValueError("scores contains NaN or +inf (use -inf to mask a key)")
    s = _float(scores)
    finite = torch.isfinite(s)
    if not bool(finite.any(dim=-1).all()):
        raise ValueError("scores has a row with every key masked (-inf): its attention is undefined")
    lse = torch.logsumexp(s, dim=-1)
    p = torch.exp(s - lse[..., None])
    # Masked keys have p = 0 and s = -inf: their term p * s is 0 by the limit, not NaN.
    expected = torch.where(finite, p * s, torch.zeros_like(s)).sum(-1)
    return (lse - expected).clamp_min(0.0)


def effective_memory_size(scores: torch.Tensor) -> torch.Tensor:
    """``s_eff = exp(H(softmax(scores)))``: how many keys the attention effectively reads.

    Parameters
    ----------
    scores : Tensor[..., n]
        As for :func:`attention_entropy`.

    Returns
    -------
    Tensor[...]
        In ``[1, n_valid]``: 1 for one-hot attention, n for uniform attention over n keys.
    """
    return torch.exp(attention_entropy(scores))


# ---------------------------------------------------------------------------------------------- dispersion
def dispersion(keys: torch.Tensor, groups: torch.Tensor, num_groups: int | None = None) -> torch.Tensor:
    """Directional dispersion ``sigma_t^2`` of each group of normalised keys around the group's mean.

    Parameters
    ----------
    keys : Tensor[n, d]
        Any norm (L2-normalised here).
    groups : LongTensor[n]
        Group of each key, ids in ``[0, n_groups)`` (e.g. a frame index per key).
    num_groups : int, optional
        n_groups; default ``groups.max() + 1``.

    Returns
    -------
    Tensor[n_groups]
        ``sigma_t^2 = mean_{i in t} |u_i - mu_t|^2 = 1 - |mu_t|^2`` (for non-zero keys), in [0, 1];
        NaN for a group with no key. fp32 (fp64 for fp64 input).
    """
    _check_keys("keys", keys)
    _check_index("groups", groups, keys.shape[0], dtype=torch.long, device=keys.device)
    if groups.numel() and bool((groups < 0).any()):
        raise ValueError("groups must be >= 0")
    largest = int(groups.max()) + 1 if groups.numel() else 0
    if num_groups is None:
        num_groups = largest
    num_groups = check.integer("num_groups", num_groups, minimum=largest, minimum_is="groups.max() + 1")
    return group_dispersion(keys, groups, num_groups=num_groups)


# ---------------------------------------------------------------------------------------------- coverage
def covering_radius(retained_protos: torch.Tensor, all_protos: torch.Tensor) -> float:
    """k-center covering radius of the retained frames over every frame seen, in cosine distance.

    Parameters
    ----------
    retained_protos : Tensor[m, d], m >= 1
        Prototypes of the frames a layer retains (normalised here).
    all_protos : Tensor[n, d], n >= 1
        Prototypes of every frame seen so far (the retained ones included).

    Returns
    -------
    float in [0, 2]
        ``max_f min_q (1 - <v_f, v_q>)``: the worst distance from a past frame to its nearest retained
        frame. 0 when every past frame is retained (or duplicated).
    """
    _check_keys("retained_protos", retained_protos)
    _check_keys("all_protos", all_protos)
    if retained_protos.shape[0] < 1 or all_protos.shape[0] < 1:
        raise ValueError(
            f"retained_protos and all_protos must each hold at least one row, got "
            f"{retained_protos.shape[0]} and {all_protos.shape[0]}"
        )
    if retained_protos.shape[1] != all_protos.shape[1]:
        raise ValueError(
            f"retained_protos and all_protos must have the same dimension d, got "
            f"{retained_protos.shape[1]} and {all_protos.shape[1]}"
        )
    check.same_device(retained_protos=retained_protos, all_protos=all_protos)
    dist = 1.0 - normalize_keys(all_protos) @ normalize_keys(retained_protos).to(_float(all_protos).dtype).T
    # Clamp the rounding of 1 - <v, v> for retained frames (it can print as -0.0 or -1e-8).
    return max(float(dist.min(dim=1).values.max()), 0.0)


def frame_prototypes(keys: torch.Tensor) -> torch.Tensor:
    """Frame prototypes as the cache defines them: mean key over heads and tokens, L2-normalised.

    Parameters
    ----------
    keys : Tensor[..., H, N, D]
        One frame segment per leading index.

    Returns
    -------
    Tensor[..., D]
    """
    _check_keys("keys", keys, ndim=None)
    if keys.dim() < 3:
        raise ValueError(f"keys must have shape [..., H, N, D], got {tuple(keys.shape)}")
    return normalize_keys(_float(keys).mean(dim=(-3, -2)))


# ---------------------------------------------------------------------------------------------- retention
def retention_timeline(retained: Sequence[Sequence[int]], num_frames: int | None = None) -> torch.Tensor:
    """Which frames a layer holds, frame by frame, as a boolean matrix.

    Parameters
    ----------
    retained : sequence of S sequences of int
        ``retained[s]``: stream indices retained after step s (e.g. ``cache.frame_ids(l)[0].tolist()``);
        negative entries (the -1 padding of ``frame_ids``) are ignored.
    num_frames : int, optional
        Columns F; default: the largest index + 1 (at least S).

    Returns
    -------
    BoolTensor[S, F]
        ``out[s, f]`` is True when frame f was retained after step s.
    """
    rows = [[int(f) for f in step if int(f) >= 0] for step in retained]
    largest = max((max(r) for r in rows if r), default=-1) + 1
    if num_frames is None:
        num_frames = max(largest, len(rows))
    num_frames = check.integer("num_frames", num_frames, minimum=largest, minimum_is="the largest retained index + 1")
    out = torch.zeros(len(rows), num_frames, dtype=torch.bool)
    for s, r in enumerate(rows):
        out[s, r] = True
    return out


def token_retention(token_frames: torch.Tensor, num_frames: int, tokens_per_frame: int) -> torch.Tensor:
    """Fraction of each frame's tokens a token-level cache holds (one row of a token-level timeline).

    Parameters
    ----------
    token_frames : LongTensor[..., T]
        Frame index of the token in each slot, -1 for empty slots (``cache.token_frames(l)[b]`` of either
        cache);
        leading dimensions (e.g. heads of a per-head selection) are averaged.
    num_frames : int
        Columns F (frames seen so far, or more).
    tokens_per_frame : int
        N, tokens one frame contributes.

    Returns
    -------
    Tensor[F], fp32 in [0, 1]
    """
    check.tensor("token_frames", token_frames, dtypes=(torch.long,))
    if token_frames.dim() < 1:
        raise ValueError("token_frames must have at least one dimension [..., T]")
    check.positive_int("num_frames", num_frames)
    check.positive_int("tokens_per_frame", tokens_per_frame)
    flat = token_frames.reshape(-1, token_frames.shape[-1])
    if bool((flat >= num_frames).any()):
        raise ValueError(f"token_frames holds a frame index >= num_frames={num_frames}")
    kept = flat[flat >= 0]
    counts = torch.bincount(kept.cpu(), minlength=num_frames).float()
    return counts / (flat.shape[0] * tokens_per_frame)
