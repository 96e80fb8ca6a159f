"""A memory budget in bytes: the parts counted exactly as the caches allocate them, the largest capacity that
fits, and the budget read from text."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from fvkv import FrameKVCache, FrameKVConfig, RetentionOptions
from fvkv.integrations.streamvggt.camera_cache import CameraFollowerCache
from fvkv.memory import (
    ModelShapes,
    activation_bytes,
    parse_bytes,
    plan_memory,
    streamvggt_shapes,
    weight_bytes,
)
from tests.fake_streamvggt import FakeStreamVGGT

SMALL = ModelShapes(
    num_layers=3,
    num_heads=4,
    head_dim=8,
    tokens_per_frame=17,
    embed_dim=32,
    image_hw=(28, 56),
    dtype=torch.float32,
    camera_blocks=2,
    camera_heads=4,
    camera_head_dim=16,
    camera_iterations=4,
    head_features=16,
    weight_bytes=10_000,
)


def _built_bytes(shapes: ModelShapes, retention: RetentionOptions, batch_size: int = 1) -> tuple[int, int]:
    """(pool, camera) bytes of the caches built for ``retention``: what the adapter allocates."""
    cfg = FrameKVConfig.from_retention(
        retention,
        num_layers=shapes.num_layers,
        num_heads=shapes.num_heads,
        head_dim=shapes.head_dim,
        tokens_per_frame=shapes.tokens_per_frame,
        batch_size=batch_size,
        dtype=shapes.dtype,
    )
    cache = FrameKVCache(cfg)
    camera = CameraFollowerCache(
        cache,
        cfg.num_layers - 1,
        shapes.camera_blocks,
        shapes.camera_heads,
        shapes.camera_head_dim,
        shapes.camera_iterations,
        shapes.dtype,
    )
    return cache.nbytes(), camera.nbytes()


@pytest.mark.parametrize(
    ("options", "batch_size", "dtype"),
    [
        (dict(), 1, torch.float32),
        (dict(num_anchors=3), 1, torch.bfloat16),
        (dict(num_anchors=2, keep_first=False, recent=2), 2, torch.float16),
    ],
)
def test_the_predicted_pool_and_camera_bytes_are_the_built_caches(options, batch_size, dtype):
    shapes = dataclasses.replace(SMALL, dtype=dtype)
    plan = plan_memory(2_000_000, shapes, batch_size=batch_size, **options)
    assert plan.fits and plan.retention.mid_capacity > 1
    assert (plan.pool, plan.camera) == _built_bytes(shapes, plan.retention, batch_size)
    assert plan.retention == RetentionOptions(**options).replace(mid_capacity=plan.retention.mid_capacity)


def test_the_capacity_is_the_largest_that_fits():
    for budget in (400_000, 1_000_000, 1_234_567):
        plan = plan_memory(budget, SMALL, num_anchors=2)
        assert plan.fits and plan.total <= budget
        bigger = plan_memory(10**12, SMALL, num_anchors=2)  # the cost of one more slot, from a plan that fits
        slot = (bigger.pool + bigger.camera) // (bigger.retention.mid_capacity + 4)
        assert plan.total + slot > budget
        pool, camera = _built_bytes(SMALL, plan.retention.replace(mid_capacity=plan.retention.mid_capacity + 1))
        assert plan.weights + plan.activations + pool + camera > budget


def test_a_budget_below_the_model_does_not_fit_and_for_memory_refuses_it():
    fixed = SMALL.weight_bytes + activation_bytes(SMALL)
    plan = plan_memory(fixed + 10, SMALL, recent=3)
    assert not plan.fits and plan.retention.mid_capacity == 3  # the smallest capacity: recent <= M
    assert "cannot fit the model at all" in plan.describe()
    with pytest.raises(ValueError, match="nbytes: a memory budget of .* cannot fit the model at all"):
        RetentionOptions.for_memory(fixed + 10, SMALL, say=None)


def test_for_memory_says_what_it_picked():
    said = []
    retention = RetentionOptions.for_memory("1MB", SMALL, say=said.append, num_anchors=2, policy="fifo")
    plan = plan_memory(10**6, SMALL, num_anchors=2, policy="fifo")
    assert retention == plan.retention and retention.policy == "fifo" and retention.num_anchors == 2
    (line,) = said
    assert f"picked M={retention.mid_capacity} with 2 anchor(s)" in line
    for part in ("weights", "activations", "K/V pool", "camera cache", "of 977 KiB"):
        assert part in line


def test_for_memory_refuses_what_the_budget_decides_or_cannot():
    with pytest.raises(ValueError, match="mid_capacity is what the budget picks"):
        plan_memory("1MB", SMALL, mid_capacity=4)
    with pytest.raises(ValueError, match="retention must be bounded"):
        plan_memory("1MB", SMALL, retention=RetentionOptions.unbounded())
    with pytest.raises(ValueError, match="image_hw is needed with a model"):
        plan_memory("1MB", FakeStreamVGGT())
    with pytest.raises(ValueError, match="image_hw is part of the ModelShapes"):
        plan_memory("1MB", SMALL, image_hw=(28, 28))


@pytest.mark.parametrize(
    ("text", "expected"),
    [("8GiB", 8 * 2**30), ("500MB", 500 * 10**6), ("1.5 GiB", 3 * 2**29), ("4096", 4096), (12, 12), ("2kb", 2000)],
)
def test_a_budget_reads_as_text_or_int(text, expected):
    assert parse_bytes(text) == expected


@pytest.mark.parametrize(
    ("value", "error", "match"),
    [
        ("8 gigs", ValueError, "must be a size such as '8GiB'"),
        ("3PB", ValueError, "units: B, KB"),
        ("0.5B", ValueError, "whole number of bytes"),
        ("0", ValueError, "at least 1 byte"),
        (-1, ValueError, "at least 1 byte"),
        (8.0, TypeError, "nbytes must be an int or a text"),
        (True, TypeError, "nbytes must be an int or a text"),
    ],
)
def test_a_bad_budget_is_named(value, error, match):
    with pytest.raises(error, match=match):
        parse_bytes(value)


def test_the_shapes_of_a_streamvggt_layout_model_give_the_adapters_caches():
    """The plan from the model (the test model of StreamVGGT's layout) equals the caches the adapter builds."""
    import fvkv.integrations.streamvggt as adapter

    torch.manual_seed(0)
    model = FakeStreamVGGT().eval()
    frames = torch.rand(2, 3, 28, 42)
    plan = plan_memory("2MB", model, image_hw=(28, 42), dtype=torch.float32, num_anchors=1)
    shapes = streamvggt_shapes(model, (28, 42), dtype=torch.float32)
    assert shapes.tokens_per_frame == model.aggregator.patch_start_idx + 2 * 3 and shapes.camera_blocks == 2
    tensors = [*model.parameters(), *model.buffers()]
    assert plan.weights == weight_bytes(model) == sum(t.numel() * t.element_size() for t in tensors)
    handle = adapter.apply_fvkv_to_streamvggt(model, retention=plan.retention)
    try:
        for _ in adapter.stream(model, frames, outputs=("pose_enc",), progress=False, compile=False):
            pass
        assert handle.cache.nbytes() == plan.pool and handle.camera.nbytes() == plan.camera
    finally:
        adapter.revert_fvkv(model)
    with pytest.raises(ValueError, match="multiples of the patch size 14"):
        streamvggt_shapes(model, (30, 42))


def test_weights_count_the_aggregators_autocast_copy():
    model = FakeStreamVGGT()
    linear = sum(
        m.weight.numel() for m in model.aggregator.modules() if isinstance(m, (torch.nn.Linear, torch.nn.Conv2d))
    )
    assert weight_bytes(model, torch.bfloat16) == weight_bytes(model) + 2 * linear
    assert weight_bytes(model, torch.float32) == weight_bytes(model)


def test_the_activation_estimate_follows_its_formula():
    """StreamVGGT at 392 x 518 (N = 5 + 28 * 37): intermediates, one block, one DPT head's maps, the outputs."""
    shapes = ModelShapes(
        num_layers=24, num_heads=16, head_dim=64, tokens_per_frame=1041, embed_dim=1024, image_hw=(392, 518)
    )
    N, C, HW = 1041, 1024, 392 * 518
    expected = 4 * (24 * N * 2 * C + N * 8 * C + 3 * 128 * HW + 9 * HW)
    assert activation_bytes(shapes) == expected
    assert activation_bytes(shapes, batch_size=3) == 3 * expected


def test_the_capacity_stops_at_the_streams_length():
    free = plan_memory("1GB", SMALL, num_anchors=1)
    capped = plan_memory("1GB", SMALL, num_anchors=1, max_capacity=6)
    assert capped.retention.mid_capacity == 6 and capped.largest == free.retention.mid_capacity > 6
    assert (capped.pool, capped.camera) == _built_bytes(SMALL, capped.retention)
    assert f"picked M=6 (the stream's length; the budget fits M={free.largest})" in capped.describe()
    assert plan_memory("1GB", SMALL, num_anchors=1, max_capacity=10**9).retention == free.retention
    with pytest.raises(ValueError, match="max_capacity must be >= 1"):
        plan_memory("1GB", SMALL, max_capacity=0)
