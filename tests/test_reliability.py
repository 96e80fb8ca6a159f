"""Reliability of the caches at their entries (issue 16): bad input raises before anything changes.

- non-finite ``FrameStats`` raise naming the field (``nonfinite_stats="raise"``) or drop the stream's statistics
  for the frame (``"skip"``, and wherever the host does not look); the anchor tier is never poisoned;
- ``load_state_dict`` validates the whole dict before it copies anything;
- inputs that require grad never attach the pool (or the anchor windows) to autograd;
- the layer of every accessor, the seed and the device are checked with errors that name them;
- the fused Triton ``end_frame`` has a slot limit, which ``backend="auto"`` falls back from.

The mid-frame resume is in ``tests/test_cache_state.py``, the random call sequences in
``tests/test_cache_property.py``.
"""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest
import torch

from fvkv import FrameKVCache, FrameKVConfig, FrameStats, RetentionOptions
from fvkv.token_cache import TokenKVCache
from tests.oracle import Oracle
from tests.streams import frame_keys, random_stats

L, B, H, N, D = 2, 2, 2, 3, 4
ANCHORS = dict(mid_capacity=2, num_anchors=2, anchor_gap=2, tau_conf=0.05, tau_novel=0.01, anchor_window=5)


def full_state(cache) -> dict:
    """Everything a call may change: the state dict (tensors and host fields) and the attention mask."""
    state = cache.state_dict()
    mask = cache.attn_mask()
    state["__mask__"] = None if mask is None else mask.clone()
    state["__raw_mask__"] = cache._mask.clone()
    return state


def same_state(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for key, value in a.items():
        other = b[key]
        if isinstance(value, torch.Tensor) or isinstance(other, torch.Tensor):
            if not (isinstance(value, torch.Tensor) and isinstance(other, torch.Tensor)):
                return False
            if value.dtype != other.dtype or value.shape != other.shape or not torch.equal(value, other):
                return False
        elif value != other:
            return False
    return True


def _cfg(**opts) -> FrameKVConfig:
    base = dict(
        num_layers=L,
        num_heads=H,
        head_dim=D,
        tokens_per_frame=N,
        batch_size=B,
        dtype=torch.float32,
        backend="torch",
        **ANCHORS,
    )
    base.update(opts)
    return FrameKVConfig(**base)


def _frame(cache, rng, stats=None):
    for l, k in enumerate(frame_keys(rng, L, cache.cfg.batch_size, H, N, D)):
        cache.update(k, k.clone(), l)
    cache.end_frame(stats)


def _poison(stats: FrameStats, field: str, value: float, stream: int = 0) -> FrameStats:
    parts = {"confidence": stats.confidence.clone(), "image": stats.image.clone(), "pose_enc": stats.pose_enc.clone()}
    parts[field].view(parts[field].shape[0], -1)[stream, 1] = value
    return FrameStats(**parts)


# ---------------------------------------------------------------------------------------------- 1. FrameStats
@pytest.mark.parametrize("field", ["confidence", "image", "pose_enc"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
@pytest.mark.parametrize("anchors", [0, 2])
def test_nonfinite_stats_raise_naming_the_field_and_change_nothing(field, value, anchors):
    rng = np.random.default_rng(0)
    cache = FrameKVCache(_cfg(num_anchors=anchors))
    for _ in range(3):
        _frame(cache, rng, random_stats(rng, B))
    for l, k in enumerate(frame_keys(rng, L, B, H, N, D)):
        cache.update(k, k, l)
    before = full_state(cache)
    bad = _poison(random_stats(rng, B), field, value, stream=1)
    with pytest.raises(ValueError, match=rf"stats\.{field} .*NaN or inf"):
        cache.end_frame(bad)
    assert same_state(before, full_state(cache))
    cache.end_frame(random_stats(rng, B))  # the frame can still be closed
    assert cache.frames_seen == 4


class SkippingOracle(Oracle):
    """The oracle with ``nonfinite_stats="skip"``: a stream whose statistics hold NaN/inf has none this frame."""

    def _promote(self, b, stats):
        if stats is not None and not all(np.isfinite(np.asarray(x)[b]).all() for x in stats):
            return False
        return super()._promote(b, stats)


def _skip_stream(cfg: FrameKVConfig, frames: int, poison) -> tuple[FrameKVCache, SkippingOracle]:
    """A stream whose frame ``t`` statistics go through ``poison(t, stats)``; the cache checked against the oracle."""
    rng = np.random.default_rng(3)
    cache = FrameKVCache(cfg)
    opts = {
        k: getattr(cfg, k)
        for k in (
            "mid_capacity",
            "num_anchors",
            "recent",
            "keep_first",
            "policy",
            "anchor_gap",
            "tau_conf",
            "tau_novel",
            "anchor_window",
            "seed",
        )
    }
    oracle = SkippingOracle(layers=cfg.num_layers, batch=cfg.batch_size, **opts)
    for t in range(frames):
        keys = frame_keys(rng, L, cfg.batch_size, H, N, D)
        stats = poison(t, random_stats(rng, cfg.batch_size))
        for l in range(L):
            cache.update(keys[l], keys[l], l)
        cache.end_frame(stats)
        oracle.step([k.numpy() for k in keys], (stats.confidence.numpy(), stats.image.numpy(), stats.pose_enc.numpy()))
        for l in range(L):
            ids = cache.frame_ids(l)
            for b in range(cfg.batch_size):
                assert [f for f in ids[b].tolist() if f >= 0] == oracle.retained(l, b), (t, l, b)
                assert cache.tiers(l)["anchors"][b].tolist() == oracle.tiers(l, b)["anchors"], (t, l, b)
    return cache, oracle


@pytest.mark.parametrize("how", [dict(nonfinite_stats="skip"), dict(check_finite="never")])
def test_nonfinite_stats_unchecked_on_the_host_are_dropped_per_stream_on_the_device(how):
    """ "skip", and wherever the host does not look (check_finite="never", CUDA once full, graph capture)."""

    def poison(t, stats):
        if t == 0:  # issue 16: one NaN in frame 0's pose disabled the anchor tier for the whole stream
            return _poison(stats, "pose_enc", float("nan"), stream=0)
        if t % 5 == 2:  # one NaN confidence pixel blocked every promotion for anchor_window frames
            return _poison(stats, "confidence", float("nan"), stream=0)
        if t % 7 == 3:
            return _poison(stats, "image", float("inf"), stream=1)
        return stats

    cache, oracle = _skip_stream(_cfg(**how), 60, poison)
    assert all(len(a) == 2 for a in oracle.anchors)  # the tier keeps promoting in both streams
    for name, t in cache.state_dict().items():
        if isinstance(t, torch.Tensor) and t.is_floating_point() and name not in ("k_pool", "v_pool"):
            assert bool(torch.isfinite(t).all()), f"{name} holds NaN/inf"


def test_nonfinite_stats_option_is_validated():
    with pytest.raises(ValueError, match="nonfinite_stats"):
        _cfg(nonfinite_stats="ignore")
    assert RetentionOptions(nonfinite_stats="skip").nonfinite_stats == "skip"
    # a host policy, like check_finite: a state made under one setting loads under the other
    a, b = FrameKVCache(_cfg()), FrameKVCache(_cfg(nonfinite_stats="skip"))
    b.load_state_dict(a.state_dict())


def test_stats_finite_check_follows_check_finite():
    """The host check of stats runs exactly where the key check does (no host sync on CUDA once full)."""
    cache = FrameKVCache(_cfg(num_anchors=0))
    assert cache._check_stats_now()
    cache.device = torch.device("cuda")  # pretend: the decision looks at the device type and fill state only
    assert cache._check_stats_now()
    cache._full = True
    assert not cache._check_stats_now()
    assert not FrameKVCache(_cfg(nonfinite_stats="skip"))._check_stats_now()
    assert not FrameKVCache(_cfg(check_finite="never"))._check_stats_now()


# ---------------------------------------------------------------------------------------------- 3. atomic load
def _frame_source_and_target():
    """A target cache mid-frame, and a valid state dict of another stream (loading it would change everything)."""
    rng = np.random.default_rng(5)
    target, source = FrameKVCache(_cfg()), FrameKVCache(_cfg())
    for _ in range(4):
        _frame(target, rng, random_stats(rng, B))
    target.update(*(2 * [frame_keys(rng, 1, B, H, N, D)[0]]), 1)
    for _ in range(7):
        _frame(source, rng, random_stats(rng, B))
    return target, source.state_dict()


def _token_source_and_target():
    rng = np.random.default_rng(6)
    cfg = _cfg(policy="token_diversity", num_anchors=0, recent=0, mid_capacity=2)
    target, source = TokenKVCache(cfg), TokenKVCache(cfg)
    _frame(target, rng)
    target.update(*(2 * [frame_keys(rng, 1, B, H, N, D)[0]]), 0)
    for _ in range(6):
        _frame(source, rng)
    return target, source.state_dict()


def _set(key, value):
    def edit(sd):
        sd[key] = value(sd) if callable(value) else value

    return edit


def _drop(key):
    def edit(sd):
        del sd[key]

    return edit


def _tensor(key, fn):
    def edit(sd):
        sd[key] = fn(sd[key])

    return edit


def _config(key, value):
    def edit(sd):
        sd["config"] = {**sd["config"], key: value(sd["config"][key])}

    return edit


COMMON_BAD = [
    ("config", _drop("config")),
    ("config", _set("config", "kcenter")),
    ("mid_capacity", _config("mid_capacity", lambda m: m + 1)),
    ("frames_seen", _drop("frames_seen")),
    ("frames_seen", _set("frames_seen", -1)),
    ("frames_seen", _set("frames_seen", 2.0)),
    ("frames_seen", _set("frames_seen", True)),
    ("frames_seen", _set("frames_seen", "7")),
    ("frames_seen", _set("frames_seen", None)),
    # behind the device step (replays without replayed()); ahead of it is a lane reset, which is legitimate
    ("frames_seen", _set("frames_seen", lambda sd: sd["frames_seen"] - 1)),
    ("full", _drop("full")),
    ("full", _set("full", 1)),
    ("full", _set("full", "no")),
    ("full", _set("full", None)),
    ("full", _set("full", lambda sd: not sd["full"])),
    ("updated", _drop("updated")),
    ("updated", _set("updated", lambda sd: sd["updated"] + [False])),
    ("updated", _set("updated", [0, 1])),
    ("updated", _set("updated", "ab")),
    ("updated", _set("updated", None)),
    ("k_pool", _drop("k_pool")),
    ("k_pool", _tensor("k_pool", lambda t: t[None])),
    ("k_pool", _tensor("k_pool", lambda t: t.double())),
    ("k_pool", _tensor("k_pool", lambda t: t.numpy())),
    ("k_pool", _tensor("k_pool", lambda t: torch.empty_like(t, device="meta"))),
    ("v_pool", _tensor("v_pool", lambda t: t.to_sparse())),
    ("step", _tensor("step", lambda t: t[0])),  # a scalar: the state of a cache before per-lane counters
    ("step", _tensor("step", lambda t: t[None])),
    ("slot_frame", _tensor("slot_frame", lambda t: t.int())),
    ("unexpected", _set("unexpected", 1)),
]
FRAME_BAD = COMMON_BAD + [
    ("proto", _drop("proto")),
    ("dist", _tensor("dist", lambda t: t[..., :-1])),
    ("slot_tier", _tensor("slot_tier", lambda t: t.long())),
    ("slot_tier", _tensor("slot_tier", lambda t: t + 7)),
    ("slot_frame", _tensor("slot_frame", lambda t: t + 1000)),
    ("write_slot", _tensor("write_slot", lambda t: t + 99)),
    ("proto", _tensor("proto", lambda t: t.index_fill(0, torch.tensor([0]), float("nan")))),
    ("anchor_frame", _drop("anchor_frame")),
    ("anchor_conf_window", _tensor("anchor_conf_window", lambda t: t[:, :-1])),
    ("anchor_stats_seen", _tensor("anchor_stats_seen", lambda t: t + 1000)),
    ("anchor_signature", _tensor("anchor_signature", lambda t: t.half())),
    # NaN/inf in every float field a stream reads (issue 29: not only proto)
    ("dist", _tensor("dist", lambda t: t.index_fill(3, torch.tensor([1]), float("nan")))),
    ("anchor_signature", _tensor("anchor_signature", lambda t: t.index_fill(2, torch.tensor([0]), float("nan")))),
    ("anchor_conf_window", _tensor("anchor_conf_window", lambda t: t.index_fill(1, torch.tensor([0]), float("inf")))),
    ("anchor_sharp_window", _tensor("anchor_sharp_window", lambda t: t.index_fill(1, torch.tensor([0]), float("nan")))),
]
#: Non-finite K/V where a frame is retained. Kept out of COMMON_BAD: the property test's random states may
#: retain no frame, where the pools may hold anything.
POOL_BAD = [
    (
        "k_pool",
        _tensor("k_pool", lambda t: t.clone().view(-1).index_fill(0, torch.tensor([3]), float("nan")).view_as(t)),
    ),
    ("v_pool", _tensor("v_pool", lambda t: torch.full_like(t, float("inf")))),
]


def _at(key, index, value):
    """Set ``sd[key][index] = value`` on a copy."""

    def edit(sd):
        sd[key] = sd[key].clone()
        sd[key][index] = value

    return edit


def _edits(*edits):
    def edit(sd):
        for e in edits:
            e(sd)

    return edit


#: Slot tables that contradict themselves (issue 29), made from the frame source's state (7 frames, 2 lanes):
#: layer 0, lane 0 holds frames [0, 1, 5, 3, -1, 6] in tiers [first, mid, anchor, anchor, empty, mid] (codes 1, 3, 2,
#: 2, 0, 3); the anchors are [0 | 3, 5] and [0 | 2, 6]; the write slots [[4, 5], [2, 5]]. Each names its check.
FRAME_TABLE_BAD = [
    ("disagree on the first frame", _at("slot_frame", (0, 0, 0), 2)),  # the first-frame slot holds frame 2
    ("disagree on the first frame", _at("slot_tier", (0, 0, 0), 3)),  # frame 0 as a mid-term frame
    ("disagree on which slots are empty", _at("slot_frame", (0, 0, 1), -1)),  # a mid-term slot without a frame
    ("frame 3 twice in layer 0, lane 0", _at("slot_frame", (0, 0, 1), 3)),
    ("one first-frame slot", _edits(_at("slot_frame", (1, 1, 0), -1), _at("slot_tier", (1, 1, 0), 0))),
    ("write_slot.* holds frame 0", _at("write_slot", (0, 0), 0)),  # frame 0 would be dropped
    ("write_slot.* holds frame 5", _at("write_slot", (0, 0), 2)),  # an anchor's slot
    ("write_slot.* holds frame 1", _at("write_slot", (0, 0), 1)),  # a mid-term frame's
    ("more slots of a tier than mid_capacity", _at("slot_tier", (0, 0, 2), 3)),
    ("more slots of a tier than num_anchors", _edits(_at("slot_tier", (0, 0, 1), 2))),
    ("disagree on the anchors", _edits(_at("anchor_frame", (0, 2), 4), _at("anchor_last", 0, 4))),
    ("anchor_frame.*first frame's entry", _at("anchor_frame", (1, 0), 4)),
    ("anchor_frame.*distinct", _edits(_at("anchor_frame", (0, 1), 5))),
    ("anchor_last", _at("anchor_last", 0, 10**6)),
    ("anchor_last.*newest anchor", _at("anchor_last", 0, 3)),
]
#: Per-lane counters, made from a state whose lane 1 restarted 3 frames ago (state_dict['step'] = [10, 3]): lane 1's
#: tables may name frames below 3 only, whatever the host's count (10).
RESET_TABLE_BAD = [
    ("slot_frame.* has not seen yet", _at("slot_frame", (0, 1, 1), 5)),
    ("anchor_frame.*distinct frames each lane has seen", _at("anchor_frame", (1, 1), 5)),
    ("anchor_stats_seen.*counts more frames than its lanes saw", _at("anchor_stats_seen", 1, 5)),
]
#: The token cache's tables, from the token source's state (6 frames, 3 tokens a frame, 12 token slots): layer 0,
#: lane 0 holds frames [0, 0, 0, -1, 1, 1, 2, -1, -1, 4, 4, 4] (tokens [0, 1, 2, -1, 1, 2, 0, -1, -1, 0, 1, 2]) and
#: writes slots [3, 7, 8] next.
TOKEN_TABLE_BAD = [
    ("one token of a frame twice", _edits(_at("slot_frame", (0, 0, 0, 3), 1), _at("slot_token", (0, 0, 0, 3), 1))),
    ("first frame's 3 tokens", _at("slot_frame", (0, 0, 0, 1), 3)),  # frame 0's token 1 replaced
    ("write_idx.*distinct empty", _at("write_idx", (0, 0, 0, 1), 3)),  # twice slot 3
    ("write_idx.*distinct empty", _at("write_idx", (0, 0, 0, 0), 4)),  # frame 1's token 1 would be overwritten
    # frame 0's token 2 dropped (an empty slot)
    ("first frame's 3 tokens", _edits(_at("slot_frame", (0, 0, 0, 2), -1), _at("slot_token", (0, 0, 0, 2), -1))),
]
TOKEN_BAD = COMMON_BAD + [
    ("write_idx", _drop("write_idx")),
    ("write_idx", _tensor("write_idx", lambda t: t + 1000)),
    ("slot_token", _tensor("slot_token", lambda t: t[..., :-1])),
]


def _reset_source_and_target():
    rng = np.random.default_rng(8)
    target, source = FrameKVCache(_cfg()), FrameKVCache(_cfg())
    for _ in range(3):
        _frame(target, rng, random_stats(rng, B))
    for t in range(10):
        if t == 7:
            source.reset(lanes=[1])
        _frame(source, rng, random_stats(rng, B))
    return target, source.state_dict()


def _token_reset_source_and_target():
    rng = np.random.default_rng(9)
    cfg = _cfg(policy="token_diversity", num_anchors=0, recent=0, mid_capacity=2)
    target, source = TokenKVCache(cfg), TokenKVCache(cfg)
    _frame(target, rng)
    for t in range(8):
        if t == 6:
            source.reset(lanes=[1])
        _frame(source, rng)
    return target, source.state_dict()


#: The token source's lane 1 restarted 2 frames ago (state_dict['step'] = [8, 2]).
TOKEN_RESET_TABLE_BAD = [("slot_frame.* has not seen yet", _at("slot_frame", (0, 1, 0, 5), 4))]


@pytest.mark.parametrize(
    "kind", ["frame", "token", "frame_tables", "token_tables", "reset_tables", "token_reset_tables"]
)
def test_load_state_dict_is_atomic(kind):
    make, cases = {
        "frame": (_frame_source_and_target, FRAME_BAD + POOL_BAD),
        "token": (_token_source_and_target, TOKEN_BAD + POOL_BAD),
        "frame_tables": (_frame_source_and_target, FRAME_TABLE_BAD),
        "token_tables": (_token_source_and_target, TOKEN_TABLE_BAD),
        "reset_tables": (_reset_source_and_target, RESET_TABLE_BAD),
        "token_reset_tables": (_token_reset_source_and_target, TOKEN_RESET_TABLE_BAD),
    }[kind]
    for name, edit in cases:
        target, good = make()
        before = full_state(target)
        bad = dict(good)
        edit(bad)
        with pytest.raises((ValueError, TypeError), match=name):
            target.load_state_dict(bad)
        assert same_state(before, full_state(target)), f"a failed load ({name}) changed the cache"
    target, good = make()
    target.load_state_dict(good)  # the unedited dict loads
    assert same_state({k: v for k, v in full_state(target).items() if not k.startswith("__")}, good)


@pytest.mark.parametrize("kind", ["frame", "token"])
def test_a_reset_lanes_old_non_finite_keys_do_not_block_a_resume(kind):
    # With check_finite="never" a NaN frame is stored; a lane reset forgets it (never attended again) but leaves
    # its K/V in place: the state still loads. Retained NaN does not.
    opts = dict(check_finite="never")
    if kind == "token":
        opts.update(policy="token_diversity", num_anchors=0, recent=0)
    make = FrameKVCache if kind == "frame" else TokenKVCache
    cache = make(_cfg(**opts))
    bad = torch.randn(B, H, N, D)
    bad[1] = float("nan")
    for l in range(L):
        cache.update(bad, torch.randn(B, H, N, D), l)
    cache.end_frame(None)
    with pytest.raises(ValueError, match="NaN or inf"):
        make(cache.cfg).load_state_dict(cache.state_dict())
    cache.reset(lanes=[1])
    make(cache.cfg).load_state_dict(cache.state_dict())


def test_load_state_dict_rejects_what_is_not_a_state_dict():
    target, _ = _frame_source_and_target()
    before = full_state(target)
    for bad in (None, [], "state", {"config": {}}):
        with pytest.raises((ValueError, TypeError), match="state_dict"):
            target.load_state_dict(bad)
    assert same_state(before, full_state(target))


# ---------------------------------------------------------------------------------------------- 4. autograd
@pytest.mark.parametrize("kind", ["frame", "token"])
def test_inputs_that_require_grad_never_join_autograd(kind):
    rng = np.random.default_rng(2)
    if kind == "frame":
        cache = FrameKVCache(_cfg())
    else:
        cache = TokenKVCache(_cfg(policy="token_diversity", num_anchors=0, recent=0))
    leaves = []
    for _ in range(12):
        leaf = torch.randn(B, H, N, D, requires_grad=True)
        leaves.append(weakref.ref(leaf))
        for l in range(L):
            k_all, v_all = cache.update(leaf * (l + 1), leaf + l, l)
            assert k_all.grad_fn is None and not k_all.requires_grad and not v_all.requires_grad
        stats = random_stats(rng, B) if kind == "frame" else None
        if stats is not None:
            stats = FrameStats(*(x.requires_grad_() for x in (stats.confidence, stats.image, stats.pose_enc)))
        cache.end_frame(stats)
        del leaf, k_all, v_all, stats
    other = type(cache)(cache.cfg)
    other.load_state_dict(
        {
            k: v.requires_grad_() if isinstance(v, torch.Tensor) and v.is_floating_point() else v
            for k, v in cache.state_dict().items()
        }
    )
    for c in (cache, other):
        for name, t in c._state_tensors().items():
            assert t.grad_fn is None and not t.requires_grad, f"{name} joined autograd"
    gc.collect()
    assert all(ref() is None for ref in leaves), "the cache keeps the inputs' autograd graph alive"


# ---------------------------------------------------------------------------------------------- 7. entry checks
@pytest.mark.parametrize("layer", [-1, L, 99])
def test_every_layer_accessor_validates_the_layer(layer):
    cache = FrameKVCache(_cfg())
    for name in ("tiers", "frame_ids", "slot_frames", "slot_tiers", "write_slots", "slot_occupied", "token_frames"):
        with pytest.raises(ValueError, match=r"layer_idx must be in \[0, 2\)"):
            getattr(cache, name)(layer)
    token = TokenKVCache(_cfg(policy="token_diversity", num_anchors=0, recent=0))
    for name in ("frame_ids", "token_frames", "retained_tokens"):
        with pytest.raises(ValueError, match=r"layer_idx must be in \[0, 2\)"):
            getattr(token, name)(layer)
    with pytest.raises(TypeError, match="layer_idx"):
        cache.tiers(1.0)


def test_seed_beyond_32_bits_is_refused():
    for seed in (2**32, 2**40):
        with pytest.raises(ValueError, match="seed"):
            _cfg(seed=seed, policy="random")
        with pytest.raises(ValueError, match="seed"):
            RetentionOptions(seed=seed)
    assert _cfg(seed=2**32 - 1, policy="random").seed == 2**32 - 1


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error of a machine without CUDA")
@pytest.mark.parametrize("device", ["cuda", "cuda:1", torch.device("cuda", 0)])
@pytest.mark.parametrize("kind", [FrameKVCache, TokenKVCache])
def test_cuda_device_without_cuda_is_a_clear_error(device, kind):
    cfg = _cfg(backend="auto") if kind is FrameKVCache else _cfg(policy="token_diversity", num_anchors=0, recent=0)
    with pytest.raises(ValueError, match=r"device=.*CUDA is not available"):
        kind(cfg, device=device)


@pytest.mark.parametrize(
    "device,error", [("gpu", ValueError), ("cuda:x", ValueError), ("", ValueError), (1.5, TypeError), (None, TypeError)]
)
def test_unknown_device_is_a_clear_error(device, error):
    with pytest.raises(error, match="device"):
        FrameKVCache(_cfg(), device=device)


def test_end_frame_slot_limit_falls_back_or_raises(monkeypatch):
    from fvkv._spec import END_FRAME_MAX_SLOTS, end_frame_slots_unsupported
    from fvkv.backend import resolve_backend

    assert end_frame_slots_unsupported(END_FRAME_MAX_SLOTS) is None
    big = _cfg(num_anchors=0, mid_capacity=END_FRAME_MAX_SLOTS, backend="auto")  # P = limit + 2
    reason = FrameKVCache._triton_unsupported(big)
    assert reason is not None and str(END_FRAME_MAX_SLOTS) in reason and "slots" in reason
    assert FrameKVCache._triton_unsupported(big.replace(mid_capacity=END_FRAME_MAX_SLOTS - 2)) is None
    monkeypatch.delenv("FVKV_BACKEND", raising=False)
    assert resolve_backend("auto", "cuda", reason) == "torch"  # what "auto" does on a GPU
    monkeypatch.setattr("fvkv.backend.triton_available", lambda: True)
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    with pytest.raises(ValueError, match=rf"slots.*{END_FRAME_MAX_SLOTS}"):
        FrameKVCache(big.replace(backend="triton"))


def test_mid_policy_kernel_code_defaults_to_none():
    from fvkv.cache import FrameSelector
    from fvkv.policies import MidPolicy

    class Plain(MidPolicy):
        name = "plain"

        def evict(self, c):
            return c.new_slot

    assert MidPolicy.kernel_code is None and Plain.kernel_code is None
    monkeypatch = pytest.MonkeyPatch()
    monkeypatch.setattr("fvkv.cache.policy_class", lambda name: Plain)
    try:
        with pytest.raises(ValueError, match="no branch"):
            FrameSelector(_cfg(), "cpu", "triton")
    finally:
        monkeypatch.undo()
