"""fvkv.diagnostics against hand-computed values, brute-force definitions, the paper's bound and the two-group model."""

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
    keys = centres.repeat_interleave(per_frame, 0) + spread * torch.randn(n_frames * per_frame, d, generator=gen,
                                                                          dtype=torch.float64)
    return keys, torch.arange(n_frames).repeat_interleave(per_frame)


# ---------------------------------------------------------------------------------------------- contrast
def test_directional_contrast_hand_values():
    # R = {2 e0, e0}: one direction after normalisation, A_R = 1. N = {e0, e1}: mean (1/2, 1/2), A_N = 1/2.
    keys = torch.stack([2 * E[0], E[0], E[0], E[1]])
    local = torch.tensor([True, True, False, False])
    assert directional_contrast(keys, local) == pytest.approx(0.5, abs=1e-12)
    # R = {e0, -e0} cancels (A_R = 0); N = {3 e2, e2} is one direction (A_N = 1): Delta = -1.
    keys = torch.stack([E[0], -E[0], 3 * E[2], E[2]])
    assert directional_contrast(keys, local) == pytest.approx(-1.0, abs=1e-12)
    # Three orthogonal keys in R: A_R = |(e0 + e1 + e2) / 3|^2 = 1/3; N = {e3}: A_N = 1.
    keys = torch.stack([E[0], E[1], E[2], E[3]])
    local = torch.tensor([True, True, True, False])
    assert directional_contrast(keys, local) == pytest.approx(1 / 3 - 1, abs=1e-12)


def test_mean_direction_energy_is_mean_pairwise_cosine():
    gen = torch.Generator().manual_seed(1)
    for _ in range(20):
        keys = torch.randn(int(torch.randint(1, 30, (1,), generator=gen)), 6, generator=gen, dtype=torch.float64)
        u = _unit(keys)
        pairwise = float((u @ u.T).mean())  # every ordered pair, self-pairs included
        assert mean_direction_energy(keys) == pytest.approx(pairwise, abs=1e-12)


def test_directional_contrast_matches_brute_force_on_random_sets():
    gen = torch.Generator().manual_seed(2)
    for _ in range(30):
        keys = torch.randn(25, 5, generator=gen) * torch.rand(25, 1, generator=gen) * 4  # norms vary
        local = torch.rand(25, generator=gen) < 0.4
        local[0], local[1] = True, False
        u = _unit(keys.double())
        expected = float((u[local] @ u[local].T).mean() - (u[~local] @ u[~local].T).mean())
        assert directional_contrast(keys, local) == pytest.approx(expected, abs=1e-5)


def test_paper_bound_holds_on_random_sets():
    gen = torch.Generator().manual_seed(3)
    checked = 0
    slack_seen = []
    for trial in range(300):
        n_frames = int(torch.randint(2, 8, (1,), generator=gen))
        keys, frames = _clustered_keys(gen, n_frames, int(torch.randint(1, 12, (1,), generator=gen)),
                                       int(torch.randint(2, 10, (1,), generator=gen)), spread=float(trial % 5) * 0.4)
        window = int(torch.randint(1, n_frames, (1,), generator=gen))
        local = local_mask(frames, n_frames - 1, window)
        delta = directional_contrast(keys, local)
        bound = contrast_bound(keys, local, frames)
        assert delta <= bound + 1e-9
        # The tight form A_R <= 1 - sum_t w_t sigma_t^2, from the same per-frame dispersions.
        sigma = dispersion(keys[local], frames[local])
        w = torch.bincount(frames[local], minlength=sigma.numel()).double() / int(local.sum())
        weighted = float(torch.nansum(w * sigma))
        a_r = mean_direction_energy(keys[local])
        a_n = mean_direction_energy(keys[~local])
        assert a_r <= 1 - weighted + 1e-9
        assert bound == pytest.approx(1 - 0.5 * weighted - a_n, abs=1e-9)
        slack_seen.append(bound - delta)
        checked += 1
    assert checked == 300
    assert min(slack_seen) < 0.05  # the bound is exercised close to equality, not only far from it


def test_bound_is_tight_without_the_half_when_frame_means_agree():
    # Two frames of R with the same mean (1/2, 1/2): A_R = 1/2 = 1 - sum_t w_t sigma_t^2 exactly.
    keys = torch.stack([E[0], E[1], E[1], E[0], E[2], E[3]])
    frames = torch.tensor([0, 0, 1, 1, 2, 2])
    local = frames < 2
    a_r, a_n, spread = contrast_terms(keys, local, frames)
    assert float(a_r) == pytest.approx(0.5, abs=1e-12)
    assert float(spread) == pytest.approx(0.5, abs=1e-12)
    assert float(a_n) == pytest.approx(0.5, abs=1e-12)
    assert contrast_bound(keys, local, frames) == pytest.approx(1 - 0.25 - 0.5, abs=1e-12)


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


@pytest.mark.parametrize("call, match", [
    (lambda: local_mask(torch.tensor([0, 4]), 3, 2), "frames"),
    (lambda: local_mask(torch.tensor([0, 1]), 3, 0), "window"),
    (lambda: local_mask(torch.tensor([-1, 1]), 3, 2), "frames"),
    (lambda: directional_contrast(torch.ones(3, 2), torch.ones(3, dtype=torch.bool)), "local"),
    (lambda: directional_contrast(torch.ones(3, 2), torch.tensor([True, False])), "local"),
    (lambda: directional_contrast(torch.ones(3, 2), torch.tensor([1, 0, 0])), "local"),
    (lambda: directional_contrast(torch.ones(3), torch.tensor([True, False, False])), "keys"),
    (lambda: directional_contrast(torch.tensor([[1.0, math.nan], [0.0, 1.0]]), torch.tensor([True, False])), "keys"),
    (lambda: contrast_bound(torch.ones(2, 2), torch.tensor([True, False]), torch.tensor([0, -1])), "groups"),
])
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


@pytest.mark.parametrize("scores, match", [
    (torch.tensor([float("-inf"), float("-inf")]), "masked"),
    (torch.tensor([0.0, math.nan]), "NaN"),
    (torch.tensor([0.0, math.inf]), r"\+inf"),
    (torch.tensor([1, 2]), "floating"),
    (torch.zeros(3, 0), "non-empty"),
])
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
    keys = torch.randn(60, 7, generator=gen, dtype=torch.float64) + 2 * torch.randn(7, generator=gen,
                                                                                     dtype=torch.float64)
    groups = torch.randint(0, 5, (60,), generator=gen)
    out = dispersion(keys, groups)
    u = _unit(keys)
    for g in range(5):
        members = u[groups == g]
        mu = members.mean(0)
        assert float(out[g]) == pytest.approx(float((members - mu).pow(2).sum(-1).mean()), abs=1e-12)
        assert float(out[g]) == pytest.approx(1 - float(mu.pow(2).sum()), abs=1e-12)


@pytest.mark.parametrize("call, match", [
    (lambda: dispersion(torch.ones(3, 2), torch.tensor([0, -1, 0])), "groups"),
    (lambda: dispersion(torch.ones(3, 2), torch.tensor([0, 1])), "groups"),
    (lambda: dispersion(torch.ones(3, 2), torch.tensor([0.0, 1.0, 1.0])), "groups"),
    (lambda: dispersion(torch.ones(3, 2), torch.tensor([0, 1, 2]), num_groups=2), "num_groups"),
])
def test_dispersion_rejects_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ---------------------------------------------------------------------------------------------- coverage
def test_covering_radius_hand_values_and_brute_force():
    history = torch.stack([E[0], E[1], -E[0]])
    assert covering_radius(E[:1], history) == pytest.approx(2.0)          # -e0 is opposite e0
    assert covering_radius(torch.stack([E[0], -E[0]]), history) == pytest.approx(1.0)  # e1 is orthogonal
    assert covering_radius(history, 5 * history) == 0.0                    # everything retained, any scale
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
