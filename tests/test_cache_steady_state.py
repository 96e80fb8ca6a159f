"""Once the pool is full, a frame step is a fixed program: no value read back, the same ops every frame.

These are the CPU siblings of `tests/test_cache_gpu.py` (sync-debug mode and CUDA-graph replay): a
step that reads no tensor value on the host and launches the same ops with the same non-tensor
arguments every frame is exactly what a CUDA graph can capture once and replay.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from fvkv import FrameKVCache, FrameKVConfig
from fvkv.cache import FrameSelector
from fvkv.policies import FRAME, policy_names
from tests.streams import frame_keys, random_stats

L, H, N, D = 3, 2, 5, 8


class OpLog(TorchDispatchMode):
    """Records every aten op with its non-tensor arguments (tensors by shape and dtype only)."""

    def __init__(self):
        super().__init__()
        self.ops = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        flat, _ = tree_flatten((args, kwargs or {}))
        sig = tuple(("T", tuple(a.shape), a.dtype) if isinstance(a, torch.Tensor) else a for a in flat)
        self.ops.append((str(func), sig))
        return func(*args, **(kwargs or {}))


def _step(cache, keys, stats):
    for l in range(L):
        cache.update(keys[l], keys[l], l)
    cache.end_frame(stats)


#: Every registered frame-level policy, and the tiers that change the selection step.
STEADY_CASES = [dict(policy=p) for p in policy_names(FRAME)] + [
    dict(policy="kcenter", recent=1),
    dict(policy="kcenter", num_anchors=2),
]


@pytest.mark.parametrize("opts", STEADY_CASES, ids=lambda o: "-".join(f"{k}={v}" for k, v in o.items()))
def test_steady_frames_run_the_same_ops_and_read_nothing_back(opts):
    check_steady_frames_read_nothing_back(**opts)


def check_steady_frames_read_nothing_back(**opts) -> None:
    """Fill a cache with ``opts``, then check three steady frames: no read-back, the same ops each time."""
    cfg = FrameKVConfig(
        num_layers=L,
        num_heads=H,
        head_dim=D,
        tokens_per_frame=N,
        mid_capacity=3,
        batch_size=2,
        dtype=torch.float32,
        check_finite="never",
        anchor_gap=3,
        tau_conf=0.0,
        tau_novel=0.0,
        **opts,
    )
    cache = FrameKVCache(cfg)
    rng = np.random.default_rng(0)
    for _ in range(40):
        if cache.is_full:
            break
        _step(cache, frame_keys(rng, L, 2, H, N, D), random_stats(rng, 2))
    assert cache.is_full
    logs = []
    for _ in range(3):
        keys, stats = frame_keys(rng, L, 2, H, N, D), random_stats(rng, 2)
        with OpLog() as log:
            _step(cache, keys, stats)
        logs.append(log.ops)
    names = {name for name, _ in logs[0]}
    assert "aten._local_scalar_dense.default" not in names  # .item(), bool(), int() of a tensor
    assert not any("nonzero" in name for name in names)  # boolean-mask indexing also reads back
    # A Python value turned into a tensor (`x[idx] = False`, torch.tensor(...)) is a host-to-device copy
    # from pageable memory on CUDA, which synchronises (and fails the GPU tests' sync-debug mode).
    assert not any("lift_fresh" in name for name in names)
    assert logs[0] == logs[1] == logs[2]


def test_check_finite_auto_reads_back_only_while_filling_on_cuda_like_devices():
    cfg = FrameKVConfig(num_layers=1, num_heads=1, head_dim=2, tokens_per_frame=2, mid_capacity=1)
    cache = FrameKVCache(cfg)
    assert cache._check_finite_now()  # on the CPU a check costs no device sync, so it always runs
    cache.device = torch.device("cuda")  # pretend: the decision only looks at the device type and fill state
    assert cache._check_finite_now()
    cache._full = True
    assert not cache._check_finite_now()


def test_compiled_selection_equals_eager_once_full():
    """The end-of-frame selection traces as one graph (what the benchmark's torch.compile provider times)."""
    cfg = FrameKVConfig(
        num_layers=L,
        num_heads=H,
        head_dim=D,
        tokens_per_frame=N,
        mid_capacity=3,
        batch_size=2,
        dtype=torch.float32,
        check_finite="never",
        backend="torch",
    )
    eager = FrameKVCache(cfg)
    rng = np.random.default_rng(1)
    # end_frame minus its host-side checks, as the benchmark calls it, on a copy of the cache's state
    select = torch.compile(FrameSelector(cfg, "cpu", "torch").__call__, backend="eager", fullgraph=True, dynamic=False)
    promote, dropped = torch.zeros(2, dtype=torch.bool), torch.full((2,), -1)
    compiled = None
    for frame in range(12):
        keys = frame_keys(rng, L, 2, H, N, D)
        for l in range(L):
            eager.update(keys[l], keys[l], l)
        if compiled is None and eager.is_full:
            compiled = eager.selection_state.clone()
        if compiled is not None:  # reads the frame eager.update just wrote, at the same write slots
            select(eager.k_pool, compiled, promote, dropped)
        eager.end_frame()
        if compiled is None:
            continue
        state = eager.selection_state
        assert torch.equal(state.slot_frame, compiled.slot_frame), frame
        assert torch.equal(state.write_slot, compiled.write_slot), frame
        torch.testing.assert_close(state.proto, compiled.proto, rtol=0, atol=0)
    assert compiled is not None
