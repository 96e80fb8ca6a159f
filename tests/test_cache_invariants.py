"""Invariants of FrameKVCache checked at every frame through what `update` returns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fvkv import FrameKVCache, FrameKVConfig
from fvkv._spec import Tier
from fvkv.policies import FRAME, policy_names
from tests.streams import check_retention_invariants, decode_frame, frame_keys, frame_values, random_stats

L, H, N, D = 3, 2, 4, 8


def _cache(**opts) -> FrameKVCache:
    base = dict(
        num_layers=L,
        num_heads=H,
        head_dim=D,
        tokens_per_frame=N,
        dtype=torch.float32,
        anchor_gap=5,
        tau_conf=0.1,
        tau_novel=0.01,
        anchor_window=8,
    )
    base.update(opts)
    return FrameKVCache(FrameKVConfig(**base))


@pytest.mark.parametrize(
    "opts",
    [
        dict(mid_capacity=4, batch_size=1),
        dict(mid_capacity=3, num_anchors=2, recent=1, batch_size=3),
        dict(mid_capacity=2, num_anchors=1, keep_first=False, batch_size=2, policy="temporal"),
    ],
)
def test_every_retained_frame_attended_exactly_once(opts):
    check_retention_invariants(_cache(**opts))


@pytest.mark.parametrize("policy", policy_names(FRAME))
def test_every_registered_policy_keeps_its_budget_the_first_newest_and_recent_frames(policy):
    """Each frame-level policy of the registry, with anchors and a recent reserve: what every policy must keep."""
    check_retention_invariants(_cache(policy=policy, mid_capacity=3, num_anchors=1, recent=1, batch_size=2))


def test_pool_is_full_after_first_and_mid_bank_and_mask_goes_away():
    cache = _cache(mid_capacity=3)
    rng = np.random.default_rng(1)
    P = cache.cfg.num_slots
    for t in range(10):
        keys = frame_keys(rng, L, 1, H, N, D)
        for l in range(L):
            cache.update(keys[l], keys[l], l)
        mask = cache.attn_mask()
        if t < P - 1:
            assert mask is not None and int(mask.sum()) == (t + 1) * N
        else:
            assert mask is None  # every slot holds a frame from frame P-1 on
        cache.end_frame()
        assert cache.is_full == (t >= P - 2)


def test_ties_keep_the_older_frame():
    # Frames 1 and 2 have identical keys, so k-center sees an exact tie between them: the older stays.
    rng = np.random.default_rng(3)
    a, c, z = (torch.from_numpy(rng.normal(size=(1, 1, 2, 4))).float() for _ in range(3))
    new = -a  # farthest from a: both copies of a tie for the first farthest-first pick
    cache = FrameKVCache(
        FrameKVConfig(num_layers=1, num_heads=1, head_dim=4, tokens_per_frame=2, mid_capacity=3, dtype=torch.float32)
    )
    for k in (z, a, a.clone(), c, new):
        cache.update(k, k, 0)
        cache.end_frame()
    assert cache.frame_ids(0).tolist() == [[0, 1, 3, 4]]


def test_first_frame_never_evicted_even_when_duplicated():
    cache = _cache(mid_capacity=2)
    key = torch.ones(1, H, N, D)
    for _ in range(30):
        for l in range(L):
            cache.update(key, key, l)
        cache.end_frame()
    for l in range(L):
        assert cache.frame_ids(l)[0, 0].item() == 0


def test_slot_accessors_describe_the_pool_view_update_returns():
    cache = _cache(mid_capacity=3, num_anchors=1, recent=1, batch_size=2)
    cfg = cache.cfg
    B, P = cfg.batch_size, cfg.num_slots
    rng = np.random.default_rng(5)
    live = [
        (cache.slot_frames(l).data_ptr(), cache.slot_tiers(l).data_ptr(), cache.write_slots(l).data_ptr())
        for l in range(L)
    ]
    for t in range(20):
        keys, values = frame_keys(rng, L, B, H, N, D), frame_values(t, L, B, H, N, D)
        for l in range(L):
            _, v_all = cache.update(keys[l], values[l], l)
            frames, tiers, slot = cache.slot_frames(l), cache.slot_tiers(l), cache.write_slots(l)
            assert frames.shape == tiers.shape == (B, P) and slot.shape == (B,)
            assert frames.dtype == slot.dtype == torch.long and tiers.dtype == torch.int8
            occupied = cache.slot_occupied(l)
            assert torch.equal(occupied, (tiers != Tier.EMPTY) | (torch.arange(P) == slot[:, None]))
            mask = cache.attn_mask()
            if mask is not None:  # built from the same slots (layer 0's; every layer fills alike)
                assert torch.equal(mask[:, 0, 0], cache.slot_occupied(0).repeat_interleave(N, dim=1))
            token_frames = cache.token_frames(l)
            assert token_frames.shape == (B, 1, P * N)
            assert torch.equal(token_frames[:, 0], frames.repeat_interleave(N, dim=1))
            for b in range(B):
                written = v_all[b, 0, int(slot[b]) * N : (int(slot[b]) + 1) * N, 0]
                assert {decode_frame(v, l, b) for v in written.tolist()} == {t}  # this frame's slot
                held = [
                    (f, decode_frame(v_all[b, 0, p * N, 0].item(), l, b))
                    for p, f in enumerate(frames[b].tolist())
                    if f >= 0 and p != int(slot[b])
                ]
                assert all(f == g for f, g in held), held  # every registered slot holds its frame's K/V
        cache.end_frame(random_stats(rng, B))
        for l in range(L):
            kept = sorted(f for f in cache.slot_frames(l).flatten().tolist() if f >= 0)
            assert kept == sorted(f for f in cache.frame_ids(l).flatten().tolist() if f >= 0)
    assert live == [
        (cache.slot_frames(l).data_ptr(), cache.slot_tiers(l).data_ptr(), cache.write_slots(l).data_ptr())
        for l in range(L)
    ]  # live views of one static state
    assert cache.selection_state.slot_frame.data_ptr() == live[0][0]
