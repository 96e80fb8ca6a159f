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
    base = dict(
        num_layers=L,
        num_heads=H,
        head_dim=D,
        tokens_per_frame=N,
        mid_capacity=3,
        num_anchors=2,
        recent=1,
        batch_size=2,
        dtype=torch.float32,
        anchor_gap=4,
        tau_conf=0.1,
        tau_novel=0.01,
        anchor_window=6,
    )
    base.update(opts)
    return FrameKVConfig(**base)


def _inputs(frames: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return [
        (frame_keys(rng, L, 2, H, N, D), frame_keys(rng, L, 2, H, N, D), random_stats(rng, 2)) for _ in range(frames)
    ]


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
    assert sd["frames_seen"] == 1 and sd["step"].tolist() == [1] * cache.cfg.batch_size
    assert not torch.equal(sd["slot_frame"], cache.selection_state.slot_frame)


@pytest.mark.parametrize("num_anchors", [0, 2])
def test_replayed_advances_the_host_bookkeeping_as_end_frame_does(num_anchors):
    """A replayed graph runs no Python: ``replayed()`` must leave frames_seen and is_full as end_frame would.

    The replay's device work is stood in for by copying the eager cache's state tensors (what a graph of the
    same step would write); with anchors the fill level is then read from those tensors (on the CPU at once,
    on CUDA asynchronously: see tests/test_replay_with_anchors.py).
    """
    cfg = _cfg(num_anchors=num_anchors, recent=1 if num_anchors else 0, anchor_gap=3, tau_conf=0.0, tau_novel=0.0)
    ran, replayed = FrameKVCache(cfg), FrameKVCache(cfg)
    assert ran.warmup_replayable and replayed.warmup_replayable
    full_at = []
    for t, (keys, values, stats) in enumerate(_inputs(10)):
        _step(ran, keys, values, stats)
        for name, tensor in replayed._state_tensors().items():
            tensor.copy_(ran._state_tensors()[name])
        replayed.replayed()
        assert (replayed.frames_seen, replayed.is_full) == (ran.frames_seen, ran.is_full), f"frame {t}"
        full_at.append(ran.is_full)
    assert full_at[-1] and not full_at[0]  # the pool filled during the stream: the warm-up was booked too
    assert _state_equal(ran.state_dict(), replayed.state_dict())


def test_replayed_is_refused_inside_an_open_frame_and_for_a_bad_count():
    cache = FrameKVCache(_cfg(num_anchors=0))
    (keys, values, stats), (k2, v2, _) = list(_inputs(2))
    _step(cache, keys, values, stats)
    cache.update(k2[0], v2[0], 0)  # a frame opened: replaying now would drop it
    before = cache.state_dict()
    with pytest.raises(RuntimeError, match="replayed\\(\\) inside an open frame"):
        cache.replayed()
    for bad, error in ((-1, ValueError), (1.5, TypeError), (True, TypeError)):
        with pytest.raises(error, match="frames must be"):
            cache.replayed(bad)
    assert cache.frames_seen == 1 and _state_equal(cache.state_dict(), before)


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


def _cut_stream(kind: str):
    """(make cache, frames, stats per frame, layer order per frame) of a stream for the resume-anywhere test."""
    from fvkv.token_cache import TokenKVCache

    rng = np.random.default_rng(11)
    frames = 14
    inputs = [(frame_keys(rng, L, 2, H, N, D), frame_keys(rng, L, 2, H, N, D)) for _ in range(frames)]
    stats = [random_stats(rng, 2) if t % 4 != 1 else None for t in range(frames)]  # some frames without stats
    orders = [list(rng.permutation(L)) for _ in range(frames)]  # layers in any order within a frame
    cfgs = {
        "anchors": lambda: FrameKVCache(_cfg(anchor_gap=2)),
        "no-anchors": lambda: FrameKVCache(_cfg(num_anchors=0, recent=0, policy="temporal")),
        "token": lambda: TokenKVCache(_cfg(policy="token_diversity", num_anchors=0, recent=0)),
        "token-per-head": lambda: TokenKVCache(
            _cfg(policy="token_diversity", num_anchors=0, recent=0, token_per_head=True)
        ),
    }
    return cfgs[kind], inputs, stats, orders


def _observe(cache, inputs, stats, orders, start=(0, 0), stop=None):
    """Run the stream from (frame, updates done) `start`; record every output a caller sees, in order."""
    seen = []
    t0, j0 = start
    for t in range(t0, len(inputs) if stop is None else stop):
        keys, values = inputs[t]
        for j, l in enumerate(orders[t]):
            if t == t0 and j < j0:
                continue
            k, v = cache.update(keys[l], values[l], int(l))
            mask = cache.attn_mask()
            seen.append(("kv", t, int(l), k.clone(), v.clone(), None if mask is None else mask.clone()))
        cache.end_frame(stats[t] if isinstance(cache, FrameKVCache) else None)
        for l in range(L):
            row = [cache.frame_ids(l), cache.token_frames(l)]
            if isinstance(cache, FrameKVCache):
                row += [cache.slot_frames(l).clone(), cache.slot_tiers(l).clone(), cache.write_slots(l).clone()]
            seen.append(("frame", t, l, *row))
        seen.append(("host", t, cache.frames_seen, cache.is_full))
    return seen


def _same(a, b) -> bool:
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return (
            isinstance(a, torch.Tensor)
            and isinstance(b, torch.Tensor)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and torch.equal(a, b)
        )
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


@pytest.mark.parametrize("kind", ["anchors", "no-anchors", "token", "token-per-head"])
def test_resume_from_any_point_of_any_frame_equals_the_uninterrupted_stream(kind):
    """Snapshot between any two updates (warm-up and full), load into a fresh cache, go on: nothing differs."""
    make, inputs, stats, orders = _cut_stream(kind)
    whole = _observe(make(), inputs, stats, orders)
    assert whole[-1][-1], "the stream never filled the pool: the test would not cover the full phase"
    head = make()
    done = 0  # outputs of `whole` the running cache has produced so far
    for t in range(len(inputs)):
        for j in range(L + 1):  # after j updates of frame t (j = L: every layer updated, end_frame not yet)
            snapshot = head.state_dict()
            resumed = make()
            resumed.load_state_dict(snapshot)
            rest = _observe(resumed, inputs, stats, orders, start=(t, j), stop=min(len(inputs), t + 4))
            for got, want in zip(rest, whole[done:]):
                assert _same(got, want), f"cut at frame {t} after {j} updates: {want[:3]} differs"
            if j < L:  # advance the running cache by one update
                l = int(orders[t][j])
                head.update(inputs[t][0][l], inputs[t][1][l], l)
                done += 1
        head.end_frame(stats[t] if isinstance(head, FrameKVCache) else None)
        done += L + 1
