"""The cache on a GPU at StreamVGGT shapes: no host sync once full, CUDA-graph replay equals eager, constant memory.

CPU siblings: `tests/test_cache_steady_state.py` (no read-back, the same ops every steady frame).
"""

from __future__ import annotations

import pytest
import torch

from fvkv import FrameKVCache, FrameKVConfig, FrameStats
from fvkv.backend import triton_available

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")]
BACKENDS = ["torch"] + (["triton"] if triton_available() else [])
SHAPES = dict(num_layers=24, num_heads=16, head_dim=64, tokens_per_frame=1041)


def _bank(n=6, seed=0):
    gen = torch.Generator(device="cuda").manual_seed(seed)
    return [torch.randn(1, 16, 1041, 64, device="cuda", dtype=torch.bfloat16, generator=gen) for _ in range(n)]


def _stats(t):
    gen = torch.Generator(device="cuda").manual_seed(1000 + t)
    return FrameStats(
        confidence=torch.rand(1, 28, 37, device="cuda", generator=gen) + 1,
        image=torch.rand(1, 3, 56, 74, device="cuda", generator=gen),
        pose_enc=torch.randn(1, 9, device="cuda", generator=gen),
    )


def _frame(cache, keys, t, stats=None):
    for l in range(24):
        k = keys[(t + l) % len(keys)]
        cache.update(k, k, l)
    cache.end_frame(stats)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("anchors", [0, 2])
def test_no_host_sync_once_full(backend, anchors):
    cache = FrameKVCache(
        FrameKVConfig(
            **SHAPES, mid_capacity=12, num_anchors=anchors, anchor_gap=3, tau_conf=0.0, tau_novel=0.0, backend=backend
        ),
        device="cuda",
    )
    keys = _bank()
    t = 0
    while not cache.is_full and t < 60:
        _frame(cache, keys, t, _stats(t) if anchors else None)
        t += 1
    assert cache.is_full
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for _ in range(5):
            _frame(cache, keys, t, _stats(t) if anchors else None)
            t += 1
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert cache.attn_mask() is None


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("M", [12, 24])
def test_cuda_graph_replay_equals_eager_for_100_frames(backend, M):
    cfg = FrameKVConfig(**SHAPES, mid_capacity=M, backend=backend)
    eager, graphed = FrameKVCache(cfg, device="cuda"), FrameKVCache(cfg, device="cuda")
    keys = _bank(8)
    t = 0
    while not eager.is_full:
        _frame(eager, keys, t)
        _frame(graphed, keys, t)
        t += 1
    static = [torch.empty_like(keys[0]) for _ in range(24)]
    for l in range(24):
        static[l].copy_(keys[(t + l) % len(keys)])
    # warm the kernels once outside capture, on the same frame for both caches
    _frame(eager, keys, t)
    _frame(graphed, keys, t)
    t += 1
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        for l in range(24):
            graphed.update(static[l], static[l], l)
        graphed.end_frame()
    for i in range(100):
        for l in range(24):
            static[l].copy_(keys[(t + l) % len(keys)])
        graph.replay()
        if i:
            graphed.replayed()
        _frame(eager, keys, t)
        t += 1
        for l in (0, 11, 23):
            assert torch.equal(graphed.frame_ids(l), eager.frame_ids(l)), f"frame {t} layer {l}"
    assert graphed.frames_seen == eager.frames_seen
    assert torch.equal(graphed.selection_state.slot_frame, eager.selection_state.slot_frame)
    assert torch.equal(graphed.k_pool, eager.k_pool)


@pytest.mark.parametrize("backend", BACKENDS)
def test_memory_constant_in_steady_state(backend):
    cache = FrameKVCache(FrameKVConfig(**SHAPES, mid_capacity=16, backend=backend), device="cuda")
    keys = _bank()
    for t in range(20):
        _frame(cache, keys, t)
    torch.cuda.synchronize()
    before = torch.cuda.memory_allocated()
    for t in range(20, 60):
        _frame(cache, keys, t)
    torch.cuda.synchronize()
    assert torch.cuda.memory_allocated() == before


@pytest.mark.skipif(len(BACKENDS) < 2, reason="triton is not installed")
@pytest.mark.parametrize("batch", [1, 4])
def test_triton_and_torch_backends_select_the_same_frames(batch):
    shapes = dict(SHAPES, num_layers=6) if batch > 1 else SHAPES
    caches = [
        FrameKVCache(FrameKVConfig(**shapes, mid_capacity=12, batch_size=batch, backend=b), device="cuda")
        for b in ("torch", "triton")
    ]
    gen = torch.Generator(device="cuda").manual_seed(3)
    for t in range(40):
        ks = [
            torch.randn(batch, 16, 1041, 64, device="cuda", dtype=torch.bfloat16, generator=gen)
            for _ in range(shapes["num_layers"])
        ]
        for cache in caches:
            for l, k in enumerate(ks):
                cache.update(k, k, l)
            cache.end_frame()
        for l in range(shapes["num_layers"]):
            assert torch.equal(caches[0].frame_ids(l), caches[1].frame_ids(l)), f"frame {t} layer {l}"


@pytest.mark.parametrize("backend", BACKENDS)
def test_nonfinite_stats_raise_while_filling_and_are_dropped_without_a_sync_once_full(backend):
    """Issue 16: the host check of FrameStats runs where it costs no steady-state sync; after that the device
    drops a non-finite stream's statistics (the anchor tier stays finite), still without reading anything back."""
    shapes = dict(SHAPES, num_layers=4)
    cache = FrameKVCache(
        FrameKVConfig(
            **shapes, mid_capacity=4, num_anchors=2, anchor_gap=2, tau_conf=0.0, tau_novel=0.0, backend=backend
        ),
        device="cuda",
    )
    keys = _bank()

    def frame(t, stats):
        for l in range(4):
            k = keys[(t + l) % len(keys)]
            cache.update(k, k, l)
        cache.end_frame(stats)

    bad = _stats(0)
    bad.pose_enc[0, 3] = float("nan")
    with pytest.raises(ValueError, match=r"stats\.pose_enc contains NaN or inf"):
        frame(0, bad)  # during warm-up: raised, before anything changed
    cache.restart_frame()
    t = 0
    while not cache.is_full and t < 60:
        frame(t, _stats(t))
        t += 1
    assert cache.is_full
    recorded = t
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        for i in range(4):
            stats = _stats(t)
            # fill_ launches a kernel; `t[0, 0, 0] = x` on a 0-dim CUDA view copies a CPU scalar in, a blocking copy
            # that the sync check flags (the H200 failure of 2026-12-21 was this line, not end_frame).
            (stats.confidence if i % 2 else stats.image)[0, 0, 0].fill_(float("inf" if i % 2 else "nan"))
            frame(t, stats)
            t += 1
    finally:
        torch.cuda.set_sync_debug_mode("default")
    for name, value in cache.state_dict().items():
        if name.startswith("anchor_") and value.is_floating_point():
            assert bool(torch.isfinite(value).all()), name
    assert int(cache.state_dict()["anchor_stats_seen"][0]) == recorded  # the non-finite frames were not recorded
