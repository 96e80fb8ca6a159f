"""Bad input raises a clear error naming the argument and leaves the cache exactly as it was."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fvkv import FrameKVCache, FrameKVConfig, FrameStats
from tests.streams import frame_keys, random_stats

L, B, H, N, D = 2, 2, 2, 3, 4


def _state_equal(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for key in a:
        if isinstance(a[key], torch.Tensor):
            if not torch.equal(a[key], b[key]):
                return False
        elif a[key] != b[key]:
            return False
    return True


@pytest.fixture
def cache():
    c = FrameKVCache(
        FrameKVConfig(
            num_layers=L,
            num_heads=H,
            head_dim=D,
            tokens_per_frame=N,
            mid_capacity=2,
            num_anchors=1,
            batch_size=B,
            dtype=torch.float32,
        )
    )
    rng = np.random.default_rng(0)
    for _ in range(5):  # a stream under way, pool full
        for l, k in enumerate(frame_keys(rng, L, B, H, N, D)):
            c.update(k, k, l)
        c.end_frame(random_stats(rng, B))
    c.update(torch.randn(B, H, N, D), torch.randn(B, H, N, D), 0)  # mid-frame: layer 0 done
    return c


def good():
    return torch.randn(B, H, N, D)


UPDATE_CASES = [
    ("key_states", lambda: (torch.randn(B, H, N), good(), 1), ValueError),
    ("key_states", lambda: (torch.randn(B, H, N + 1, D), good(), 1), ValueError),
    ("value_states", lambda: (good(), torch.randn(B + 1, H, N, D), 1), ValueError),
    ("key_states", lambda: (good().double(), good(), 1), ValueError),
    ("value_states", lambda: (good(), good().half(), 1), ValueError),
    ("key_states", lambda: (torch.empty(B, H, N, D, device="meta"), good(), 1), ValueError),
    ("key_states", lambda: ([[1.0]], good(), 1), TypeError),
    ("layer_idx", lambda: (good(), good(), L), ValueError),
    ("layer_idx", lambda: (good(), good(), -1), ValueError),
    ("layer_idx", lambda: (good(), good(), 1.0), TypeError),
    ("layer 0", lambda: (good(), good(), 0), RuntimeError),  # twice in one frame
    ("key_states", lambda: (good().index_fill(2, torch.tensor([1]), float("nan")), good(), 1), ValueError),
    ("value_states", lambda: (good(), good().index_fill(3, torch.tensor([0]), float("inf")), 1), ValueError),
]


@pytest.mark.parametrize("name,make,error", UPDATE_CASES)
def test_bad_update_names_argument_and_changes_nothing(cache, name, make, error):
    before = cache.state_dict()
    with pytest.raises(error, match=name):
        cache.update(*make())
    assert _state_equal(before, cache.state_dict())


def test_end_frame_before_every_layer_changes_nothing(cache):
    before = cache.state_dict()
    with pytest.raises(RuntimeError, match=r"layers \[1\]"):
        cache.end_frame()
    assert _state_equal(before, cache.state_dict())


STATS_CASES = [
    ("stats.confidence", lambda s: FrameStats(torch.rand(B + 1, 4), s.image, s.pose_enc)),
    ("stats.image", lambda s: FrameStats(s.confidence, torch.rand(B, 3, 8), s.pose_enc)),
    ("stats.image", lambda s: FrameStats(s.confidence, torch.rand(B, 2, 8, 8), s.pose_enc)),
    ("stats.pose_enc", lambda s: FrameStats(s.confidence, s.image, torch.rand(B, 5))),
    ("stats.pose_enc", lambda s: FrameStats(s.confidence, s.image, torch.rand(B, 9, dtype=torch.float64))),
    ("stats", lambda s: {"confidence": s.confidence}),
]


@pytest.mark.parametrize("name,make", STATS_CASES)
def test_bad_stats_names_field_and_changes_nothing(cache, name, make):
    cache.update(good(), good(), 1)
    before = cache.state_dict()
    with pytest.raises((ValueError, TypeError), match=name):
        cache.end_frame(make(random_stats(np.random.default_rng(1), B)))
    assert _state_equal(before, cache.state_dict())
    cache.end_frame(None)  # the cache still works


@pytest.mark.parametrize(
    "field,value,error",
    [
        ("mid_capacity", 0, ValueError),
        ("num_layers", 0, ValueError),
        ("num_heads", -1, ValueError),
        ("tokens_per_frame", 0, ValueError),
        ("batch_size", 0, ValueError),
        ("num_anchors", -1, ValueError),
        ("recent", 5, ValueError),
        ("policy", "lru", ValueError),
        ("backend", "cuda", ValueError),
        ("dtype", torch.int32, ValueError),
        ("tau_conf", float("nan"), ValueError),
        ("anchor_gap", 0, ValueError),
        ("mid_capacity", 2.5, TypeError),
        ("keep_first", 1, TypeError),
        ("check_finite", "sometimes", ValueError),
    ],
)
def test_bad_config_names_field(field, value, error):
    opts = dict(num_layers=1, num_heads=1, head_dim=4, tokens_per_frame=2, mid_capacity=4)
    opts[field] = value
    with pytest.raises(error, match=field):
        FrameKVConfig(**opts)


def test_triton_backend_on_cpu_without_interpreter_raises(monkeypatch):
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    monkeypatch.delenv("FVKV_BACKEND", raising=False)
    cfg = FrameKVConfig(num_layers=1, num_heads=1, head_dim=4, tokens_per_frame=2, backend="triton")
    with pytest.raises(RuntimeError, match="triton"):
        FrameKVCache(cfg, device="cpu")


def test_frame_ids_rejects_bad_layer(cache):
    with pytest.raises(ValueError, match="layer_idx"):
        cache.frame_ids(L)


def test_load_state_dict_rejects_other_config(cache):
    other = FrameKVCache(
        FrameKVConfig(
            num_layers=L,
            num_heads=H,
            head_dim=D,
            tokens_per_frame=N,
            mid_capacity=3,
            num_anchors=1,
            batch_size=B,
            dtype=torch.float32,
        )
    )
    before = other.state_dict()
    with pytest.raises(ValueError, match="mid_capacity"):
        other.load_state_dict(cache.state_dict())
    assert _state_equal(before, other.state_dict())


def test_selection_state_rejects_tensors_that_do_not_fit():
    """What the fused kernel indexes as contiguous arrays of one shape: checked when the state is built."""
    import dataclasses

    from fvkv._selection import SelectionState

    state = SelectionState.empty(2, 3, 4, 8)
    assert state.shape == (2, 3, 4, 8)
    assert set(state.tensors()) == {"proto", "dist", "slot_frame", "slot_tier", "write_slot", "step"}
    for name, value in (
        ("dist", torch.zeros(2, 3, 4, 5)),
        ("slot_tier", torch.zeros(2, 3, 4, dtype=torch.long)),
        ("write_slot", torch.zeros(2, 3, 2, dtype=torch.long)[..., 0]),
        ("step", torch.zeros(3, dtype=torch.long, device="meta")),
        ("step", torch.zeros((), dtype=torch.long)),
    ):
        with pytest.raises(ValueError, match=name):
            dataclasses.replace(state, **{name: value})
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.proto = torch.zeros(2, 3, 4, 8)
    copy = state.clone()
    copy.slot_frame.fill_(7)
    assert int(state.slot_frame.max()) == -1  # an independent copy
    copy.clear()
    assert all(torch.equal(a, b) for a, b in zip(copy.tensors().values(), state.tensors().values()))
