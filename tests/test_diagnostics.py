"""fvkv.diagnostics against hand-computed values, the paper's formulas written out, its bound, the two-group model."""

from __future__ import annotations

import math

import pytest
import torch

from fvkv.diagnostics import (
    attention_entropy,
    contrast_bound,
    contrast_terms,
    covering_radius,
    directional_contrast,
    dispersion,
    effective_memory_size,
    frame_prototypes,
    local_mask,
    mean_direction_energy,
    retention_timeline,
    token_retention,
)

E = torch.eye(4, dtype=torch.float64)


def _unit(x):
    return x / x.norm(dim=-1, keepdim=True)


def _clustered_keys(gen, n_frames, per_frame, d, spread):
    """Keys of n_frames frames around random directions; frame labels [n]."""
    centres = torch.randn(n_frames, d, generator=gen, dtype=torch.float64)
    keys = centres.repeat_interleave(per_frame, 0) + spread * torch.randn(
        n_frames * per_frame, d, generator=gen, dtype=torch.float64
    )
    return keys, torch.arange(n_frames).repeat_interleave(per_frame)


# ---------------------------------------------------------------------------------------------- contrast
def _paper_terms(keys, local, frames):
    """The paper's A_R, A_N and bound written out key by key (fp64, no shared code with fvkv)."""
    k = keys.double()
    r = [i for i in range(k.shape[0]) if bool(local[i])]
    n = [j for j in range(k.shape[0]) if not bool(local[j])]
    m_r = sum(k[i] / k[i].norm() for i in r) / len(r)
    mu_r = m_r / m_r.norm()
    cos = [float(k[i] @ mu_r / k[i].norm()) for i in range(k.shape[0])]
    a_r = sum(cos[i] for i in r) / len(r)
    a_n = sum(cos[j] for j in n) / len(n)
    weighted = 0.0
    for t in sorted({int(frames[i]) for i in r}):
        s_t = [k[i] / k[i].norm() for i in r if int(frames[i]) == t]
        mean_t = sum(s_t) / len(s_t)
        sigma2 = sum(float((u - mean_t).pow(2).sum()) for u in s_t) / len(s_t)
        weighted += len(s_t) / len(r) * sigma2
    return a_r, a_n, 1.0 - 0.5 * weighted - a_n


def test_directional_contrast_hand_values_where_the_paper_and_the_squared_energies_disagree():
    # Each case: (keys, local, frames, Delta_k by the paper, bound by the paper). The earlier statistic,
    # |mean_R u|^2 - |mean_N u|^2 (each set against its own mean), is given in the comment: it differs.
    r2, r3 = math.sqrt(2.0), math.sqrt(3.0)
    cases = [
        # R = {e0, e1}: mu_R = (e0 + e1)/sqrt2, A_R = 1/sqrt2; N = {e0}: A_N = cos(e0, mu_R) = 1/sqrt2.
        # Delta = 0 (squared energies: 1/2 - 1 = -1/2). Frames {0}, {1}: sigma_t = 0, bound = 1 - 1/sqrt2.
        (torch.stack([E[0], E[1], E[0]]), [True, True, False], [0, 1, 2], 0.0, 1 - 1 / r2),
        # R = {2 e0, e0} is one direction: A_R = 1. N = {-e0, e1}: A_N = (-1 + 0)/2 = -1/2, negative.
        # Delta = 3/2 (squared energies: 1 - 1/2 = 1/2). One frame of R, no spread: bound = 1 + 1/2.
        (torch.stack([2 * E[0], E[0], -E[0], E[1]]), [True, True, False, False], [0, 0, 1, 1], 1.5, 1.5),
        # R = {e0, e1, e2} (one frame): A_R = |(1,1,1)/3| = 1/sqrt3; N = {e3}: A_N = 0. Delta = 1/sqrt3
        # (squared energies: 1/3 - 1 = -2/3). sigma^2 = 1 - 1/3: bound = 1 - 1/3 - 0 = 2/3.
        (torch.stack([E[0], E[1], E[2], E[3]]), [True, True, True, False], [0, 0, 0, 1], 1 / r3, 2 / 3),
        # R = {e0, e1} in one frame, N = {e0 + e1, e2}: A_R = 1/sqrt2, A_N = (1 + 0)/2 = 1/2.
        # Delta = 1/sqrt2 - 1/2 (squared energies: 1/2 - |(e0 + e1)/(2 sqrt2) + e2/2|^2 = 1/2 - 1/2 = 0).
        # sigma^2 = 1/2: bound = 1 - 1/4 - 1/2 = 1/4.
        (torch.stack([E[0], E[1], E[0] + E[1], E[2]]), [True, True, False, False], [0, 0, 1, 1], 1 / r2 - 0.5, 0.25),
    ]
    for keys, local, frames, delta, bound in cases:
        local, frames = torch.tensor(local), torch.tensor(frames)
        assert directional_contrast(keys, local) == pytest.approx(delta, abs=1e-12)
        assert contrast_bound(keys, local, frames) == pytest.approx(bound, abs=1e-12)
        assert delta <= bound + 1e-12
        a_r, a_n, _ = _paper_terms(keys, local, frames)
        assert a_r - a_n == pytest.approx(delta, abs=1e-12)  # the hand values are the paper's


def test_a_n_is_measured_against_the_recent_direction_and_can_be_negative():
    keys = torch.stack([E[0], E[0], -E[0], -E[0]])
    local = torch.tensor([True, True, False, False])
    a_r, a_n, spread = contrast_terms(keys, local, torch.tensor([0, 0, 1, 1]))
    assert (float(a_r), float(a_n), float(spread)) == pytest.approx((1.0, -1.0, 0.0), abs=1e-12)
    assert directional_contrast(keys, local) == pytest.approx(2.0, abs=1e-12)  # N opposes R: the maximum
    assert contrast_bound(keys, local, torch.tensor([0, 0, 1, 1])) == pytest.approx(2.0, abs=1e-12)  # tight


def test_a_r_identity_one_minus_half_the_mean_squared_distance_to_mu_r():
    gen = torch.Generator().manual_seed(11)
    for _ in range(50):
        n, d = int(torch.randint(3, 40, (1,), generator=gen)), int(torch.randint(2, 12, (1,), generator=gen))
        keys = torch.randn(n, d, generator=gen, dtype=torch.float64) + torch.randn(
            d, generator=gen, dtype=torch.float64
        )
        local = torch.rand(n, generator=gen) < 0.5
        local[0], local[1] = True, False
        a_r, _, _ = contrast_terms(keys, local, torch.zeros(n, dtype=torch.long))
        u = _unit(keys)[local]
        mu_r = _unit(u.mean(0))
        assert float(a_r) == pytest.approx(1 - float((u - mu_r).pow(2).sum(-1).mean()) / 2, abs=1e-12)
        assert float(a_r) == pytest.approx(float(u.mean(0).norm()), abs=1e-12)  # = |mean_R u| for unit keys


def test_directional_contrast_and_bound_equal_the_direct_formula_on_random_sets():
    gen = torch.Generator().manual_seed(2)
    for _ in range(40):
        n = int(torch.randint(2, 30, (1,), generator=gen))
        keys = torch.randn(n, 5, generator=gen) * torch.rand(n, 1, generator=gen).add(0.05) * 4  # norms vary
        keys = keys + torch.randn(5, generator=gen) * float(torch.rand(1, generator=gen)) * 2  # a common pull
        local = torch.rand(n, generator=gen) < 0.4
        local[0], local[1] = True, False
        frames = torch.randint(0, 4, (n,), generator=gen)
        a_r, a_n, bound = _paper_terms(keys, local, frames)
        assert directional_contrast(keys, local) == pytest.approx(a_r - a_n, abs=1e-6)  # fp32 input
        assert contrast_bound(keys, local, frames) == pytest.approx(bound, abs=1e-6)
        assert directional_contrast(keys.double(), local) == pytest.approx(a_r - a_n, abs=1e-12)
        assert contrast_bound(keys.double(), local, frames) == pytest.approx(bound, abs=1e-12)


def test_paper_bound_holds_on_random_partitions():
    slack_seen = []
    for seed in range(400):
        gen = torch.Generator().manual_seed(1000 + seed)
        n_frames = int(torch.randint(2, 8, (1,), generator=gen))
        keys, frames = _clustered_keys(
            gen,
            n_frames,
            int(torch.randint(1, 12, (1,), generator=gen)),
            int(torch.randint(2, 10, (1,), generator=gen)),
            spread=float(seed % 5) * 0.4,
        )
        if seed % 2:  # a random partition of the keys, not only a window of frames
            local = torch.rand(keys.shape[0], generator=gen) < float(torch.rand(1, generator=gen))
            local[0], local[-1] = True, False
        else:
            local = local_mask(frames, n_frames - 1, int(torch.randint(1, n_frames, (1,), generator=gen)))
        delta = directional_contrast(keys, local)
        bound = contrast_bound(keys, local, frames)
        assert delta <= bound + 1e-9
        # The intermediate steps of the proof: A_R <= sum_t w_t |mu_t| <= 1 - (1/2) sum_t w_t sigma_t^2.
        a_r, a_n, spread = contrast_terms(keys, local, torch.unique(frames, return_inverse=True)[1])
        u, fr = _unit(keys)[local], frames[local]
        w_mu = sum(float((fr == t).sum()) / fr.numel() * float(u[fr == t].mean(0).norm()) for t in fr.unique())
        assert float(a_r) <= w_mu + 1e-12 <= 1 - 0.5 * float(spread) + 2e-12
        assert bound == pytest.approx(1 - 0.5 * float(spread) - float(a_n), abs=1e-12)
        slack_seen.append(bound - delta)
    assert min(slack_seen) < 0.02  # exercised close to equality (tight, well-clustered frames), not only far


def test_bound_is_an_equality_when_r_is_one_direction():
    # R = {e0, 3 e0} over two frames: A_R = 1 and every sigma_t = 0, so Delta = 1 - A_N = the bound.
    keys = torch.stack([E[0], 3 * E[0], E[0] + E[1], E[2]])
    frames = torch.tensor([0, 1, 2, 3])
    local = frames < 2
    assert directional_contrast(keys, local) == pytest.approx(contrast_bound(keys, local, frames), abs=1e-12)
    # ... and is strict once R spreads: {e0, e1} as one frame has A_R = 1/sqrt2 < 1 - (1/2)(1/2).
    keys = torch.stack([E[0], E[1], E[2], E[3]])
    frames = torch.tensor([0, 0, 1, 1])
    local = frames < 1
    assert directional_contrast(keys, local) == pytest.approx(1 / math.sqrt(2), abs=1e-12)
    assert contrast_bound(keys, local, frames) == pytest.approx(0.75, abs=1e-12)


def test_mean_direction_energy_is_mean_pairwise_cosine():
    gen = torch.Generator().manual_seed(1)
    for _ in range(20):
        keys = torch.randn(int(torch.randint(1, 30, (1,), generator=gen)), 6, generator=gen, dtype=torch.float64)
        u = _unit(keys)
        pairwise = float((u @ u.T).mean())  # every ordered pair, self-pairs included
        assert mean_direction_energy(keys) == pytest.approx(pairwise, abs=1e-12)


def test_contrast_terms_batched_equals_per_head_calls():
    gen = torch.Generator().manual_seed(4)
    keys = torch.randn(3, 40, 8, generator=gen)
    frames = torch.randint(0, 6, (40,), generator=gen)
    valid = torch.rand(40, generator=gen) < 0.8
    local = frames >= 4
    a_r, a_n, spread = contrast_terms(keys, local, frames, valid)
    for h in range(3):
        k, loc, fr = keys[h][valid], local[valid], frames[valid]
        assert float(a_r[h] - a_n[h]) == pytest.approx(directional_contrast(k, loc), abs=1e-5)
        assert float(1 - 0.5 * spread[h] - a_n[h]) == pytest.approx(contrast_bound(k, loc, fr), abs=1e-5)


def test_local_mask_window():
    frames = torch.tensor([0, 5, 6, 7, 9])
    assert local_mask(frames, 9, 3).tolist() == [False, False, False, True, True]
    assert local_mask(frames, 9, 1).tolist() == [False, False, False, False, True]
    assert local_mask(frames, 9, 10).tolist() == [True] * 5


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: local_mask(torch.tensor([0, 4]), 3, 2), "frames"),
        (lambda: local_mask(torch.tensor([0, 1]), 3, 0), "window"),
        (lambda: local_mask(torch.tensor([-1, 1]), 3, 2), "frames"),
        (lambda: directional_contrast(torch.ones(3, 2), torch.ones(3, dtype=torch.bool)), "local"),
        (lambda: directional_contrast(torch.ones(3, 2), torch.tensor([True, False])), "local"),
        (lambda: directional_contrast(torch.ones(3, 2), torch.tensor([1, 0, 0])), "local"),
        (lambda: directional_contrast(torch.ones(3), torch.tensor([True, False, False])), "keys"),
        (
            lambda: directional_contrast(torch.tensor([[1.0, math.nan], [0.0, 1.0]]), torch.tensor([True, False])),
            "keys",
        ),
        (lambda: contrast_bound(torch.ones(2, 2), torch.tensor([True, False]), torch.tensor([0, -1])), "groups"),
    ],
)
def test_contrast_rejects_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ---------------------------------------------------------------------------------------------- entropy
def test_attention_entropy_hand_values():
    assert float(attention_entropy(torch.zeros(4))) == pytest.approx(math.log(4), abs=1e-6)
    # softmax([log 1, log 3]) = (1/4, 3/4).
    p = torch.tensor([0.25, 0.75], dtype=torch.float64)
    h = attention_entropy(torch.log(torch.tensor([1.0, 3.0], dtype=torch.float64)))
    assert float(h) == pytest.approx(float(-(p * p.log()).sum()), abs=1e-12)
    # A masked key (-inf) has probability 0: two equal live keys give log 2, not NaN.
    masked = torch.tensor([0.0, float("-inf"), 0.0])
    assert float(attention_entropy(masked)) == pytest.approx(math.log(2), abs=1e-6)
    assert float(effective_memory_size(masked)) == pytest.approx(2.0, abs=1e-5)
    assert float(effective_memory_size(torch.zeros(7))) == pytest.approx(7.0, abs=1e-5)
    assert float(attention_entropy(torch.tensor([200.0, 0.0, 0.0]))) == pytest.approx(0.0, abs=1e-6)


def test_attention_entropy_shapes_dtypes_and_invariance():
    gen = torch.Generator().manual_seed(5)
    scores = torch.randn(2, 3, 9, generator=gen, dtype=torch.float64) * 3
    h = attention_entropy(scores)
    assert h.shape == (2, 3) and h.dtype == torch.float64
    p = scores.softmax(-1)
    torch.testing.assert_close(h, -(p * p.log()).sum(-1))
    torch.testing.assert_close(attention_entropy(scores + 17.0), h)  # softmax is shift invariant
    assert attention_entropy(scores.to(torch.bfloat16)).dtype == torch.float32
    s_eff = effective_memory_size(scores)
    assert bool((s_eff >= 1 - 1e-9).all()) and bool((s_eff <= 9 + 1e-9).all())


@pytest.mark.parametrize(
    "scores, match",
    [
        (torch.tensor([float("-inf"), float("-inf")]), "masked"),
        (torch.tensor([0.0, math.nan]), "NaN"),
        (torch.tensor([0.0, math.inf]), r"\+inf"),
        (torch.tensor([1, 2]), "floating"),
        (torch.zeros(3, 0), "non-empty"),
    ],
)
def test_attention_entropy_rejects_bad_scores(scores, match):
    with pytest.raises(ValueError, match=match):
        attention_entropy(scores)


@pytest.mark.parametrize("n, m", [(20, 5), (64, 1), (10, 9), (1041, 100)])
def test_two_group_entropy_decreases_monotonically_with_the_gap(n, m):
    # The paper's two-group model: m keys score `gap` above the other n - m.
    gaps = torch.linspace(0.0, 15.0, 301, dtype=torch.float64)
    scores = torch.zeros(gaps.numel(), n, dtype=torch.float64)
    scores[:, :m] = gaps[:, None]
    h = attention_entropy(scores)
    assert bool((h[1:] < h[:-1]).all()), "entropy must fall strictly as the gap grows"
    assert float(h[0]) == pytest.approx(math.log(n), abs=1e-12)
    assert float(h[-1]) == pytest.approx(math.log(m), abs=1e-3)  # concentrated on the m high keys
    # Closed form H = log Z - gap * m e^gap / Z, Z = m e^gap + n - m.
    z = m * gaps.exp() + (n - m)
    torch.testing.assert_close(h, z.log() - gaps * m * gaps.exp() / z)
    s_eff = effective_memory_size(scores)
    assert float(s_eff[0]) == pytest.approx(n) and float(s_eff[-1]) == pytest.approx(m, rel=1e-3)


# ---------------------------------------------------------------------------------------------- dispersion
def test_dispersion_hand_values():
    keys = torch.stack([E[0], E[1], 3 * E[0], E[0], E[0], -E[0]])
    groups = torch.tensor([0, 0, 1, 1, 2, 2])
    # {e0, e1}: mean (1/2, 1/2), each key 1/2 away squared -> 1/2; {3 e0, e0}: one direction -> 0;
    # {e0, -e0}: mean 0, each key 1 away -> 1.
    torch.testing.assert_close(dispersion(keys, groups), torch.tensor([0.5, 0.0, 1.0], dtype=torch.float64))
    out = dispersion(keys.float(), torch.tensor([0, 0, 1, 1, 4, 4]), num_groups=6)
    assert out.shape == (6,) and out.dtype == torch.float32
    assert out[[2, 3, 5]].isnan().all() and not out[[0, 1, 4]].isnan().any()
    # A zero key stays 0 after normalisation: {e0, 0} has mean e0/2 and spread (1/4 + 1/4) / 2.
    assert float(dispersion(torch.stack([E[0], 0 * E[0]]), torch.tensor([0, 0]))) == pytest.approx(0.25)


def test_dispersion_matches_brute_force_and_one_minus_mean_norm():
    gen = torch.Generator().manual_seed(6)
    keys = torch.randn(60, 7, generator=gen, dtype=torch.float64) + 2 * torch.randn(
        7, generator=gen, dtype=torch.float64
    )
    groups = torch.randint(0, 5, (60,), generator=gen)
    out = dispersion(keys, groups)
    u = _unit(keys)
    for g in range(5):
        members = u[groups == g]
        mu = members.mean(0)
        assert float(out[g]) == pytest.approx(float((members - mu).pow(2).sum(-1).mean()), abs=1e-12)
        assert float(out[g]) == pytest.approx(1 - float(mu.pow(2).sum()), abs=1e-12)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: dispersion(torch.ones(3, 2), torch.tensor([0, -1, 0])), "groups"),
        (lambda: dispersion(torch.ones(3, 2), torch.tensor([0, 1])), "groups"),
        (lambda: dispersion(torch.ones(3, 2), torch.tensor([0.0, 1.0, 1.0])), "groups"),
        (lambda: dispersion(torch.ones(3, 2), torch.tensor([0, 1, 2]), num_groups=2), "num_groups"),
    ],
)
def test_dispersion_rejects_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ---------------------------------------------------------------------------------------------- coverage
def test_covering_radius_hand_values_and_brute_force():
    history = torch.stack([E[0], E[1], -E[0]])
    assert covering_radius(E[:1], history) == pytest.approx(2.0)  # -e0 is opposite e0
    assert covering_radius(torch.stack([E[0], -E[0]]), history) == pytest.approx(1.0)  # e1 is orthogonal
    assert covering_radius(history, 5 * history) == 0.0  # everything retained, any scale
    gen = torch.Generator().manual_seed(7)
    protos = torch.randn(30, 6, generator=gen, dtype=torch.float64)
    kept = protos[[0, 4, 9]]
    u, k = _unit(protos), _unit(kept)
    expected = max(min(1 - float(u[i] @ k[j]) for j in range(3)) for i in range(30))
    assert covering_radius(kept, protos) == pytest.approx(expected, abs=1e-12)
    with pytest.raises(ValueError, match="retained_protos"):
        covering_radius(torch.zeros(0, 6), protos)
    with pytest.raises(ValueError, match="dimension"):
        covering_radius(torch.ones(2, 5), protos)


def test_frame_prototypes_mean_over_heads_and_tokens():
    keys = torch.zeros(2, 3, 4, 4)  # [frames, H, N, D]
    keys[0, :, :, 0] = 2.0
    keys[1, 0, :, 1] = 3.0
    protos = frame_prototypes(keys)
    torch.testing.assert_close(protos, torch.stack([E[0], E[1]]).float())


# ---------------------------------------------------------------------------------------------- retention
def test_retention_timeline_and_token_retention():
    timeline = retention_timeline([[0], [0, 1], [0, 2, -1]])
    assert timeline.tolist() == [[True, False, False], [True, True, False], [True, False, True]]
    assert retention_timeline([[0, 1]], num_frames=5).shape == (1, 5)
    with pytest.raises(ValueError, match="num_frames"):
        retention_timeline([[0, 3]], num_frames=2)
    # Two slots of frame 0 (of N = 2), one of frame 1, one empty.
    share = token_retention(torch.tensor([[0, 0, 1, -1]]), num_frames=3, tokens_per_frame=2)
    assert share.tolist() == [1.0, 0.5, 0.0]
    # Per-head selections are averaged over heads: frame 1 held by one head of two.
    share = token_retention(torch.tensor([[0, 1], [0, -1]]), num_frames=2, tokens_per_frame=1)
    assert share.tolist() == [1.0, 0.5]
    with pytest.raises(ValueError, match="num_frames"):
        token_retention(torch.tensor([0, 3]), num_frames=2, tokens_per_frame=1)
