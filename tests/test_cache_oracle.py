"""The cache's selections equal a plain-Python oracle of docs/design.md's algorithm over long streams."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from fvkv import FrameKVCache, FrameKVConfig
from fvkv._spec import Tier
from fvkv.policies import FRAME, policy_names
from tests.oracle import Oracle
from tests.streams import frame_keys, random_stats

L, H, N, D = 2, 2, 3, 8
FRAMES = 200


def _run(
    policy: str,
    M: int,
    recent: int,
    anchors: int,
    batch: int,
    *,
    keep_first: bool = True,
    frames: int = FRAMES,
    seed: int = 0,
) -> None:
    rng = np.random.default_rng(1000 * M + 10 * recent + anchors + batch)
    opts = dict(
        mid_capacity=M,
        recent=recent,
        num_anchors=anchors,
        keep_first=keep_first,
        policy=policy,
        anchor_gap=7,
        tau_conf=0.2,
        tau_novel=0.02,
        anchor_window=10,
        seed=seed,
    )
    cache = FrameKVCache(
        FrameKVConfig(
            num_layers=L,
            num_heads=H,
            head_dim=D,
            tokens_per_frame=N,
            batch_size=batch,
            dtype=torch.float32,
            backend="torch",
            **opts,
        )
    )
    oracle = Oracle(layers=L, batch=batch, **opts)
    promotions = 0
    for t in range(frames):
        keys = frame_keys(rng, L, batch, H, N, D)
        stats = random_stats(rng, batch) if anchors or t % 3 else None
        for l in range(L):
            cache.update(keys[l], torch.zeros_like(keys[l]), l)
        cache.end_frame(stats)
        oracle.step(
            [k.numpy() for k in keys],
            None if stats is None else (stats.confidence.numpy(), stats.image.numpy(), stats.pose_enc.numpy()),
        )
        for l in range(L):
            got = cache.frame_ids(l)
            tiers = cache.tiers(l)
            for b in range(batch):
                want = oracle.retained(l, b)
                row = [f for f in got[b].tolist() if f >= 0]
                assert row == want, f"frame {t} layer {l} stream {b}: cache {row} != oracle {want}"
                assert tiers["anchors"][b].tolist() == oracle.tiers(l, b)["anchors"]
                slots = zip(cache.slot_frames(l)[b].tolist(), cache.slot_tiers(l)[b].tolist())
                codes = {}
                for f, code in slots:
                    if f >= 0:
                        codes[f] = code
                    else:
                        assert code == Tier.EMPTY, f"frame {t} layer {l} stream {b}: an empty slot of tier {code}"
                assert codes == oracle.tier_codes(l, b), f"frame {t} layer {l} stream {b}: slot tiers {codes}"
        promotions = sum(len(a) for a in oracle.anchors)
    if anchors:
        assert promotions > 0, "the stream never promoted an anchor: the test would not exercise the tier"


CASES = [c for c in itertools.product([1, 4, 16], [0, 2], [0, 3], [1, 3]) if c[1] <= c[0]]


@pytest.mark.parametrize("M,recent,anchors,batch", CASES)
def test_kcenter_matches_oracle(M, recent, anchors, batch):
    _run("kcenter", M, recent, anchors, batch)


#: The registered frame policies the oracle has a rule for, k-center aside (its own test above covers more cases).
BASELINES = [p for p in policy_names(FRAME) if p in Oracle.RULES and p != "kcenter"]


@pytest.mark.parametrize("policy", BASELINES)
@pytest.mark.parametrize("recent,anchors,batch", [(0, 0, 1), (2, 3, 3)])
def test_baseline_policies_match_oracle(policy, recent, anchors, batch):
    _run(policy, 4, recent, anchors, batch, seed=7)


@pytest.mark.parametrize("policy", ["kcenter", "temporal"])
def test_without_keep_first_matches_oracle(policy):
    _run(policy, 4, 0, 2, 2, keep_first=False, frames=120)


def test_random_policy_depends_on_seed():
    def kept(seed):
        rng = np.random.default_rng(0)
        cache = FrameKVCache(
            FrameKVConfig(
                num_layers=1,
                num_heads=H,
                head_dim=D,
                tokens_per_frame=N,
                mid_capacity=4,
                policy="random",
                seed=seed,
                dtype=torch.float32,
            )
        )
        for _ in range(40):
            k = frame_keys(rng, 1, 1, H, N, D)[0]
            cache.update(k, k, 0)
            cache.end_frame()
        return cache.frame_ids(0).tolist()

    assert kept(1) == kept(1)
    assert kept(1) != kept(2)
