"""Issue 29, the core state and numerics on the torch path (the Triton twins: tests/test_kernels_fresh_state.py).

- a reset lane and a loaded state are exactly a fresh stream, whatever their empty slots held (NaN included):
  SDPA with ``attn_mask()``, ``ops.pool_attention`` and the token cache's selection never see them;
- finite keys near the ends of fp32's range give unit prototypes; scaled copies of one direction are ties;
- ``pool_attention``'s ``scale`` is bounded so that ``q @ k * scale`` stays finite in fp32;
- the ``random`` policy draws by the lane's own stream, not its batch row;
- a NaN frame is refused with a message that says so.

Each test here fails on the code before issue 29.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fvkv import FrameKVCache, FrameKVConfig, ops, reference
from fvkv.token_cache import TokenKVCache
from tests.streams import SMALL_SHAPES, frame_keys, small_config

L, H, N, D = SMALL_SHAPES


def _cfg(**opts) -> FrameKVConfig:
    return small_config(**opts)


def _token_cfg(**opts) -> FrameKVConfig:
    return _cfg(policy="token_diversity", **opts)


def _attend(cache, layer: int, q: torch.Tensor, k_all: torch.Tensor, v_all: torch.Tensor) -> torch.Tensor:
    """SDPA over what ``update`` returned, with the cache's own mask (what the adapters run)."""
    return F.scaled_dot_product_attention(q, k_all, v_all, attn_mask=cache.attn_mask())


def _run(cache, frames, lane: int | None = None):
    """Feed ``frames`` (each a list of per-layer [B, H, N, D] keys; values = keys + 1); return every layer's
    attention output of every frame (queries = the keys), of batch row ``lane`` only if given."""
    out = []
    for keys in frames:
        step = []
        for l, k in enumerate(keys):
            k_all, v_all = cache.update(k, k + 1, l)
            o = _attend(cache, l, k, k_all, v_all)
            step.append(o if lane is None else o[lane : lane + 1])
        cache.end_frame(None)
        out.append(step)
    return out


def _ids(cache, layer: int, lane: int) -> list[int]:
    """The frames ``lane`` retains in ``layer`` (frame_ids without its -1 padding)."""
    return [f for f in cache.frame_ids(layer)[lane].tolist() if f >= 0]


def _frames(seed: int, count: int, batch: int) -> list[list[torch.Tensor]]:
    rng = np.random.default_rng(seed)
    return [frame_keys(rng, L, batch, H, N, D) for _ in range(count)]


def _nan_frames(count: int, batch: int, lane: int) -> list[list[torch.Tensor]]:
    frames = _frames(7, count, batch)
    for keys in frames:
        for k in keys:
            k[lane] = float("nan")
    return frames


# ---------------------------------------------------------------------------------------------- 1. fresh lanes
@pytest.mark.parametrize("kind", ["frame", "token"])
def test_a_reset_lane_attends_exactly_like_a_fresh_stream_after_nan_keys(kind):
    make, cfg = (FrameKVCache, _cfg) if kind == "frame" else (TokenKVCache, _token_cfg)
    cache = make(cfg(check_finite="never"))
    _run(cache, _nan_frames(6, 2, lane=1))  # lane 1 stores NaN keys (and evicts some of them)
    cache.reset(lanes=[1])
    stream = _frames(1, 8, 2)
    solo = make(cfg(batch_size=1))
    got = _run(cache, stream, lane=1)
    want = _run(solo, [[k[1:2] for k in keys] for keys in stream])
    for t, (a, b) in enumerate(zip(got, want)):
        for l in range(L):
            assert torch.isfinite(a[l]).all(), f"frame {t} layer {l}: the restarted lane attends to NaN"
            torch.testing.assert_close(a[l], b[l], rtol=1e-6, atol=1e-6, msg=f"frame {t} layer {l}")
    for l in range(L):
        assert _ids(cache, l, 1) == _ids(solo, l, 0), f"layer {l} retains other frames"


@pytest.mark.parametrize("kind", ["frame", "token"])
def test_a_reset_lanes_pool_holds_zeros(kind):
    make, cfg = (FrameKVCache, _cfg) if kind == "frame" else (TokenKVCache, _token_cfg)
    cache = make(cfg(check_finite="never"))
    _run(cache, _nan_frames(3, 2, lane=0))
    cache.reset(lanes=torch.tensor([True, False]))
    assert (cache.k_pool[:, 0] == 0).all() and (cache.v_pool[:, 0] == 0).all()
    assert torch.isfinite(cache.k_pool[:, 1]).all() and (cache.k_pool[:, 1] != 0).any()  # the other lane is kept


@pytest.mark.parametrize("kind", ["frame", "token"])
@pytest.mark.parametrize("poison", [float("nan"), 3e38])
def test_nan_in_an_empty_slot_of_a_loaded_state_never_reaches_attention(kind, poison):
    make, cfg = (FrameKVCache, _cfg) if kind == "frame" else (TokenKVCache, _token_cfg)
    source = make(cfg())
    stream = _frames(2, 6, 2)
    _run(source, stream[:2])  # warm-up: most slots are empty
    state = source.state_dict()
    held = source._held_entries(state, state["updated"]).expand_as(state["k_pool"])
    assert not held.all()
    for name in ("k_pool", "v_pool"):
        state[name] = state[name].masked_fill(~held, poison)
    resumed = make(cfg())
    resumed.load_state_dict(state)
    got, want = _run(resumed, stream[2:]), _run(source, stream[2:])
    for t, (a, b) in enumerate(zip(got, want)):
        for l in range(L):
            assert torch.isfinite(a[l]).all(), f"frame {t} layer {l}: an empty slot's {poison} reached attention"
            torch.testing.assert_close(a[l], b[l], rtol=0, atol=0)


def test_a_mid_frame_snapshot_keeps_the_current_frames_keys():
    # The write slot of a layer updated in the open frame holds this frame's K/V: kept (and checked), not zeroed.
    cache = FrameKVCache(_cfg())
    stream = _frames(3, 4, 2)
    _run(cache, stream[:3])
    k = stream[3][0]
    cache.update(k, k + 1, 0)
    state = cache.state_dict()
    slots = state["write_slot"][0]
    for b in range(2):
        assert torch.equal(state["k_pool"][0, b, :, slots[b]], k[b])
    state["k_pool"][0, 1, 0, slots[1], 0, 0] = float("nan")
    with pytest.raises(ValueError, match="k_pool"):
        FrameKVCache(_cfg()).load_state_dict(state)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_pool_attention_torch_path_ignores_what_empty_slots_hold(dtype):
    g = torch.Generator().manual_seed(0)
    B, P = 2, 4
    q = torch.randn(B, H, 5, D, generator=g).to(dtype)
    k = torch.randn(B, H, P * N, D, generator=g).to(dtype)
    v = torch.randn(B, H, P * N, D, generator=g).to(dtype)
    valid = torch.tensor([[True, False, True, False], [False, True, True, True]])
    clean = ops.pool_attention(q, k, v, valid, N, backend="torch")
    keep = valid.repeat_interleave(N, dim=1)[:, None, :, None]
    for poison in (float("nan"), float("inf"), 1e30):
        bad_k, bad_v = k.masked_fill(~keep, poison), v.masked_fill(~keep, poison)
        out = ops.pool_attention(q, bad_k, bad_v, valid, N, backend="torch")
        assert torch.equal(out, clean), poison
        assert torch.equal(reference.pool_attention(q, bad_k, bad_v, valid, N), clean)


# ---------------------------------------------------------------------------------------------- 3. numerics
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("magnitude", [1e20, 1e30, 3e38, 1e-30])
def test_finite_keys_give_unit_prototypes(dtype, magnitude):
    g = torch.Generator().manual_seed(1)
    direction = torch.randn(3, 1, 1, 16, generator=g)
    keys = (direction + 0.1 * torch.randn(3, 4, 5, 16, generator=g)).clamp(-1, 1) * magnitude
    keys = keys.to(dtype)
    assert torch.isfinite(keys).all()
    proto = ops.segment_mean(keys, backend="torch")
    want = F.normalize(keys.double().mean(dim=(1, 2)), dim=-1).float()
    if magnitude < 1e-12:  # a mean below the documented floor: v / 1e-12, not a unit vector
        want = (keys.double().mean(dim=(1, 2)) / 1e-12).float()
        torch.testing.assert_close(proto, want, rtol=1e-5, atol=0)
        return
    torch.testing.assert_close(proto.norm(dim=-1), torch.ones(3), rtol=1e-6, atol=0)
    torch.testing.assert_close(proto, want, rtol=1e-5, atol=1e-6)


def test_prototype_floor_and_zero_keep_their_meaning():
    keys = torch.zeros(2, 2, 3, 4)
    keys[1, 0, 0, 0] = 6e-12  # mean 1e-12: at the floor, a unit prototype
    proto = ops.segment_mean(keys, backend="torch")
    assert torch.equal(proto[0], torch.zeros(4))
    torch.testing.assert_close(proto[1], torch.tensor([1.0, 0, 0, 0]))


def test_a_cache_fed_huge_finite_keys_keeps_unit_prototypes():
    cache = FrameKVCache(_cfg(batch_size=1))
    for keys in _frames(4, 5, 1):
        for l, k in enumerate(keys):
            cache.update(k * 1e20, k, l)
        cache.end_frame(None)
    state = cache.selection_state
    held = state.slot_tier != 0
    norms = state.proto.norm(dim=-1)[held]
    torch.testing.assert_close(norms, torch.ones_like(norms))


def test_token_cache_scores_huge_finite_keys_as_their_directions():
    # Cosine scores do not depend on the keys' scale: keys x 1e20 keep exactly the tokens of keys x 1 (the norm of
    # F.normalize overflowed and made every key 0, every score equal).
    caches = [TokenKVCache(_token_cfg(batch_size=1, mid_capacity=2)) for _ in range(2)]
    for keys in _frames(5, 8, 1):
        for cache, scale in zip(caches, (1.0, 1e20)):
            for l, k in enumerate(keys):
                cache.update(k * scale, k, l)
            cache.end_frame(None)
        for l in range(L):
            assert torch.equal(caches[0].retained_tokens(l), caches[1].retained_tokens(l)), l


def _scaled_copies(frames: int, batch: int, dtype=torch.float32) -> list[list[torch.Tensor]]:
    """Every frame's keys are one fixed tensor times a frame's own factor: one direction, any magnitude."""
    g = torch.Generator().manual_seed(2)
    base = [torch.randn(batch, H, N, D, generator=g) for _ in range(L)]
    factors = torch.empty(frames).uniform_(0.3, 7.0, generator=g)
    return [[(b * float(c)).to(dtype) for b in base] for c in factors]


def test_scaled_copies_of_one_direction_are_ties_kept_by_the_documented_rule():
    # Every distance is 0: k-center keeps the newest and, by the tie rule (ties -> the older frame), the M - 1
    # oldest candidates; rounding noise of +-1.8e-7 decided otherwise before.
    M = 3
    cache = FrameKVCache(_cfg(mid_capacity=M))
    for t, keys in enumerate(_scaled_copies(12, 2)):
        for l, k in enumerate(keys):
            cache.update(k, k, l)
        cache.end_frame(None)
        want = sorted({0, *range(1, min(M, t + 1)), t}) if t > M else list(range(t + 1))
        for l in range(L):
            for b in range(2):
                assert cache.frame_ids(l)[b].tolist() == want, (t, l, b)
    dist = cache.selection_state.dist
    held = (cache.selection_state.slot_tier != 0)[..., None] & (cache.selection_state.slot_tier != 0)[..., None, :]
    assert (dist[held] == 0).all()


def test_distance_tie_eps_is_derived_from_the_head_dim():
    assert reference.distance_tie_eps(64) == 4 * 66 * 2.0**-24
    d = torch.tensor([-3e-7, 1.8e-7, 2e-5, 0.5])
    assert reference.snap_ties(d, reference.distance_tie_eps(8)).tolist() == [0.0, 0.0, pytest.approx(2e-5), 0.5]


@pytest.mark.parametrize("scale", [1e38, -1e38, 3e37])
def test_pool_attention_refuses_a_scale_that_overflows_the_scores(scale):
    g = torch.Generator().manual_seed(3)
    q, k, v = (torch.randn(1, 2, 4, D, generator=g) for _ in range(3))
    valid = torch.ones(1, 4, dtype=torch.bool)
    k, v = k.repeat(1, 1, N, 1), v.repeat(1, 1, N, 1)
    with pytest.raises(ValueError, match="scale"):
        ops.pool_attention(q, k, v, valid, N, scale=scale, backend="torch")
    out = ops.pool_attention(q, k, v, valid, N, scale=1e3, backend="torch")  # large, but the scores stay finite
    assert torch.isfinite(out).all()


def test_pool_attention_refuses_keys_whose_scores_overflow_at_the_default_scale():
    q = torch.full((1, 1, 2, D), 1e19)
    k = torch.full((1, 1, 2 * N, D), 1e19)
    valid = torch.tensor([[True, False]])
    with pytest.raises(ValueError, match=r"scale \(the default"):
        ops.pool_attention(q, k, k.clone(), valid, N, backend="torch")
    k[:, :, :N] = 1.0  # only the empty slot holds the huge keys: they do not count
    assert torch.isfinite(ops.pool_attention(q / 1e18, k, k.clone(), valid, N, backend="torch")).all()


# ---------------------------------------------------------------------------------------------- 4. random lanes
@pytest.mark.parametrize("lane", [0, 1])
def test_random_policy_draws_the_same_in_any_lane_as_alone(lane):
    cfg = _cfg(policy="random", seed=11, mid_capacity=3)
    pair, solo = FrameKVCache(cfg), FrameKVCache(cfg.replace(batch_size=1))
    source, other = _frames(5, 25, 1), _frames(6, 25, 1)
    differ = 0
    for t in range(25):
        for l in range(L):
            both = [source[t][l], other[t][l]] if lane == 0 else [other[t][l], source[t][l]]
            k = torch.cat(both)
            pair.update(k, k, l)
            solo.update(source[t][l], source[t][l], l)
        pair.end_frame(None)
        solo.end_frame(None)
        for l in range(L):
            assert _ids(pair, l, lane) == _ids(solo, l, 0), (t, l)
            differ += _ids(pair, l, 0) != _ids(pair, l, 1)
    assert differ == 0  # the draw depends on the lane's own frame counter only: both lanes draw alike


def test_random_policy_restarts_its_draw_with_a_lane_reset():
    cfg = _cfg(policy="random", seed=3)
    pair, solo = FrameKVCache(cfg), FrameKVCache(cfg.replace(batch_size=1))
    _run(pair, _frames(8, 9, 2))
    pair.reset(lanes=[1])
    source = _frames(9, 20, 1)
    for t in range(20):
        for l in range(L):
            k = torch.cat([source[t][l] + 1, source[t][l]])
            pair.update(k, k, l)
            solo.update(source[t][l], source[t][l], l)
        pair.end_frame(None)
        solo.end_frame(None)
        for l in range(L):
            assert _ids(pair, l, 1) == _ids(solo, l, 0), (t, l)


# ---------------------------------------------------------------------------------------------- 5. NaN frames
@pytest.mark.parametrize("value,word", [(float("nan"), "NaN"), (float("inf"), "inf"), (float("-inf"), "inf")])
def test_a_non_finite_frame_is_named_for_what_it_holds(value, word):
    from fvkv.integrations.frames import prepare_tensor

    frame = torch.rand(3, 28, 28)
    frame[1, 2, 3] = value
    with pytest.raises(ValueError, match=rf"frames\[3\] .*holds {word} \(1 of 2352 values\)") as err:
        prepare_tensor(frame, 3)
    assert "values in [" not in str(err.value)
