"""Resume from a state dict equals the uninterrupted stream; reset equals a fresh cache."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fvkv import FrameKVCache, FrameKVConfig
from tests.streams import frame_keys, random_stats
from tests.test_cache_validation import _state_equal

L, H, N, D = 2, 2, 3, 8


def _cfg(**opts):
    base = dict(num_layers=L, num_heads=H, head_dim=D, tokens_per_frame=N, mid_capacity=3, num_anchors=2,
                recent=1, batch_size=2, dtype=torch.float32, anchor_gap=4, tau_conf=0.1, tau_novel=0.01,
                anchor_window=6)
    base.update(opts)
    return FrameKVConfig(**base)


def _inputs(frames: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [(frame_keys(rng, L, 2, H, N, D), frame_keys(rng, L, 2, H, N, D), random_stats(rng, 2))
            for _ in range(frames)]


def _step(cache, keys, values, stats):
    out = [cache.update(keys[l], values[l], l) for l in range(L)]
    out = [(k.clone(), v.clone()) for k, v in out]
    cache.end_frame(stats)
    return out, [cache.frame_ids(l) for l in range(L)]


@pytest.mark.parametrize("policy", ["kcenter", "random"])
def test_resume_equals_uninterrupted(policy):
    stream = _inputs(60)
    whole = FrameKVCache(_cfg(policy=policy))
    first = FrameKVCache(_cfg(policy=policy))
    for frame in stream[:30]:
        _step(whole, *frame)
        _step(first, *frame)
    resumed = FrameKVCache(_cfg(policy=policy))
    resumed.load_state_dict(first.state_dict())
    del first
    for t, frame in enumerate(stream[30:], start=30):
        (kv_a, ids_a), (kv_b, ids_b) = _step(whole, *frame), _step(resumed, *frame)
        for (ka, va), (kb, vb) in zip(kv_a, kv_b):
            assert torch.equal(ka, kb) and torch.equal(va, vb), f"K/V differ at frame {t}"
        assert all(torch.equal(a, b) for a, b in zip(ids_a, ids_b)), f"selections differ at frame {t}"
    assert _state_equal(whole.state_dict(), resumed.state_dict())


def test_reset_equals_fresh_cache():
    used = FrameKVCache(_cfg())
    for frame in _inputs(25, seed=1):
        _step(used, *frame)
    used.reset()
    fresh = FrameKVCache(_cfg())
    assert _state_equal(used.state_dict(), fresh.state_dict())
    for frame in _inputs(20, seed=2):
        _step(used, *frame)
        _step(fresh, *frame)
        assert _state_equal(used.state_dict(), fresh.state_dict())


def test_state_dict_is_a_snapshot():
    cache = FrameKVCache(_cfg())
    stream = _inputs(8)
    _step(cache, *stream[0])
    sd = cache.state_dict()
    _step(cache, *stream[1])
    assert sd["frames_seen"] == 1 and int(sd["step"]) == 1
    assert not torch.equal(sd["slot_frame"], cache.selection_state.slot_frame)


@pytest.mark.parametrize("num_anchors", [0, 2])
def test_replayed_advances_the_host_bookkeeping_as_end_frame_does(num_anchors):
    """A replayed graph runs no Python: ``replayed()`` must leave frames_seen and is_full as end_frame would."""
    cfg = _cfg(num_anchors=num_anchors, recent=1 if num_anchors else 0)
    ran, replayed = FrameKVCache(cfg), FrameKVCache(cfg)
    assert ran.warmup_replayable == replayed.warmup_replayable == (num_anchors == 0)
    if num_anchors:  # the anchors' fill level lives on the device: a warm-up replay cannot be booked
        before = replayed.state_dict()
        with pytest.raises(RuntimeError, match="warmup_replayable"):
            replayed.replayed()
        assert _state_equal(before, replayed.state_dict())
        return
    for keys, values, stats in _inputs(8):
        _step(ran, keys, values, stats)
        replayed.replayed()
        assert (replayed.frames_seen, replayed.is_full) == (ran.frames_seen, ran.is_full)
    assert ran.is_full


@pytest.mark.parametrize("opts", [dict(), dict(num_anchors=0), dict(policy="token_diversity", num_anchors=0, recent=0)])
def test_rehearsed_frames_are_undone(opts):
    """Steps inside rehearsal() (either phase) leave no trace: the stream equals one without them."""
    from fvkv.token_cache import TokenKVCache

    kind = TokenKVCache if opts.get("policy") == "token_diversity" else FrameKVCache
    stream, extra = _inputs(24), _inputs(3, seed=7)
    plain, rehearsed = kind(_cfg(**opts)), kind(_cfg(**opts))
    for t, frame in enumerate(stream):
        (kv_a, ids_a), (kv_b, ids_b) = _step(plain, *frame), _step(rehearsed, *frame)
        for (ka, va), (kb, vb) in zip(kv_a, kv_b):
            assert torch.equal(ka, kb) and torch.equal(va, vb), f"K/V differ at frame {t}"
        assert all(torch.equal(a, b) for a, b in zip(ids_a, ids_b)), f"selections differ at frame {t}"
        if t in (0, 5, 15):
            for full, other in zip((None, False, True), extra):
                with rehearsed.rehearsal(full=full):
                    _step(rehearsed, *other)
                assert rehearsed.frames_seen == t + 1 and rehearsed.is_full == plain.is_full
    assert plain.is_full and plain.frames_seen == rehearsed.frames_seen == 24


def test_rehearsal_refuses_an_open_frame_and_leaves_it_alone():
    cache = FrameKVCache(_cfg(num_anchors=0))
    keys, values, stats = _inputs(1)[0]
    cache.update(keys[0], values[0], 0)
    before = cache.state_dict()
    with pytest.raises(RuntimeError, match="open frame"):
        with cache.rehearsal():
            pass
    assert _state_equal(before, cache.state_dict())
