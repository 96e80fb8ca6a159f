"""LingBot-Map's replayed frame steps (``stream(..., cuda_graph=True)``) on the CPU, through emulated graphs.

A CUDA graph records a step's kernels with every host value of the capture baked in, and a replay runs none of
the step's Python. ``tests/_graph_emulation.py`` reproduces that on the CPU: a replay reruns the captured aten
ops as they were recorded. A replayed stream can then equal the eager one only if nothing frame-dependent comes
from the host: the RoPE frame index, the special ring's next entry, the pool's write slot. With the RoPE refill
or the device-side ring taken out, these tests fail. ``tests/test_lingbot_map_gpu.py`` runs the real graphs.
"""

from __future__ import annotations

import pytest
import torch

from fvkv.integrations.lingbot_map import apply_fvkv_to_lingbot_map, revert_fvkv, stream
from fvkv.integrations.lingbot_map import streaming as lingbot_map_stream
from fvkv.integrations.lingbot_map.graph import GraphedLingBotStep
from tests._graph_emulation import EmulatedGraphs
from tests.test_lingbot_map import SCALE, WanRotaryPosEmbed, _model

KEYS = ("pose_enc", "depth", "depth_conf")
FRAMES = 24


def _graph_model(rope3d: bool):
    model = _model(window=3, rope3d=rope3d)
    if rope3d:  # the camera head's 3-D RoPE too, configured for its head dim of 16
        head = model.camera_head
        head.enable_3d_rope = True
        head.rope3d = WanRotaryPosEmbed(attention_head_dim=16, patch_size=(64, 1, 1), max_seq_len=64, fhw_dim=[8, 4, 4])
    return model


def _stream(model, images, *, graphs=None, keyframe_interval=1):
    handle = model._fvkv_lingbot_handle
    run = lingbot_map_stream._run(
        model, handle, images, KEYS, torch.device("cpu"), graphs is not None, False, None, 1, None,
        keyframe_interval, graphs=graphs,
    )  # fmt: skip
    with torch.no_grad():
        return [{k: r[k].clone() for k in KEYS} for r in run]


@pytest.fixture(scope="module")
def images():
    torch.manual_seed(2)
    return torch.rand(FRAMES, 3, 28, 42)


@pytest.mark.parametrize("keyframe_interval", [1, 2])
@pytest.mark.parametrize("rope3d", [False, True], ids=["rope2d", "rope3d"])
def test_replayed_stream_equals_the_eager_one(images, rope3d, keyframe_interval):
    model = _graph_model(rope3d)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2, policy="kcenter", special_capacity=3)
    eager = _stream(model, images, keyframe_interval=keyframe_interval)
    eager_state = (handle.stored, handle.tiers.ring_count, handle.cache.frame_ids(0).tolist())
    eager_ring = handle.tiers.ring_k.clone()
    counters = (model.aggregator.total_frames_processed, model.camera_head.frame_idx)

    graphs = EmulatedGraphs()
    replayed = _stream(model, images, graphs=graphs, keyframe_interval=keyframe_interval)
    step = graphs.step
    # the same ops on the same data: equal up to summation order inside the kernels (none differs on the CPU)
    for i, (got, want) in enumerate(zip(replayed, eager)):
        for key in KEYS:
            torch.testing.assert_close(
                got[key], want[key], atol=1e-6, rtol=0, msg=lambda m, k=key, i=i: f"{i} {k}: {m}"
            )
    assert (handle.stored, handle.tiers.ring_count, handle.cache.frame_ids(0).tolist()) == eager_state
    assert torch.equal(handle.tiers.ring_k, eager_ring)
    assert (model.aggregator.total_frames_processed, model.camera_head.frame_idx) == counters
    # every program came up: the pool filling, the special ring filling (3 evictions), then both full
    phases = {phase for phase, _ in step.replays}
    assert phases == {"warmup", "filling", "steady"}
    assert step.replays[("steady", True)] >= 3
    if keyframe_interval == 2:
        assert ("steady", False) in step.replays
    assert step.eager_steps + sum(step.replays.values()) == FRAMES - SCALE
    if rope3d:  # the stream is over: its RoPE modules have their own forward back
        assert "forward" not in vars(model.aggregator.rope3d) and "forward" not in vars(model.camera_head.rope3d)
    revert_fvkv(model)


def test_with_anchors_every_program_replays_and_equals_the_eager_stream(images):
    model = _graph_model(rope3d=True)
    handle = apply_fvkv_to_lingbot_map(
        model, mid_capacity=2, num_anchors=2, anchor_gap=3, tau_conf=0.0, tau_novel=0.0, special_capacity=2
    )
    eager = _stream(model, images)
    anchors, ring = handle.cache.tiers(0)["anchors"][0], handle.tiers.ring_k.clone()
    graphs = EmulatedGraphs()
    replayed = _stream(model, images, graphs=graphs)
    for got, want in zip(replayed, eager):
        for key in KEYS:
            torch.testing.assert_close(got[key], want[key], atol=1e-6, rtol=0)
    assert torch.equal(handle.cache.tiers(0)["anchors"][0], anchors) and len(anchors) == 2
    assert torch.equal(handle.tiers.ring_k, ring)
    # the warm-up replays too: the pool's fill level comes from an asynchronous read-back
    assert {phase for phase, _ in graphs.step.replays} == {"warmup", "filling", "steady"}
    revert_fvkv(model)


def test_live_positions_follow_the_host_frame_counter():
    model = _graph_model(rope3d=True)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2)
    step = GraphedLingBotStep(model, handle, lambda image, keyframe: {}, keep=KEYS, graphs=EmulatedGraphs())
    agg_positions = step.positions[0]
    rope = model.aggregator.rope3d
    with pytest.raises(RuntimeError, match="single-frame call"):
        agg_positions.refresh()
    args = dict(ppf=1, pph=2, ppw=3, patch_start_idx=model.aggregator.num_special_tokens, device=torch.device("cpu"))
    first = rope(**args, f_start=5, f_end=6)  # eager: the module as before, its arguments recorded
    assert agg_positions.ready
    model.aggregator.total_frames_processed = 9
    agg_positions.refresh()
    assert torch.equal(agg_positions.buffer, type(rope).forward(rope, **args, f_start=9, f_end=10))
    assert not torch.equal(agg_positions.buffer, first)
    with step.frozen_positions():
        assert rope(**args, f_start=0, f_end=1) is agg_positions.buffer  # what a captured program reads
    revert_fvkv(model)
    assert "forward" not in vars(rope)


def test_graphs_need_a_cuda_device_and_the_bounded_camera(images):
    model = _graph_model(rope3d=False)
    with pytest.raises(ValueError, match="CUDA device"):
        next(stream(model, images, cuda_graph=True, progress=False))
    assert not hasattr(model, "_fvkv_lingbot_handle")
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2, camera="host")
    with pytest.raises(ValueError, match="camera='bounded'"):
        GraphedLingBotStep(model, handle, lambda image, keyframe: {}, keep=KEYS)
    revert_fvkv(model)


def test_a_replayed_frame_past_the_rope_table_raises_naming_max_frame_num(images):
    model = _graph_model(rope3d=True)
    model.aggregator.rope3d.max_seq_len = 14  # as if built with max_frame_num=14
    apply_fvkv_to_lingbot_map(model, mid_capacity=2, special_capacity=1)
    graphs = EmulatedGraphs()
    with pytest.raises(ValueError, match="aggregator's 3-D RoPE table .*max_frame_num"):
        _stream(model, images, graphs=graphs)
    # frames 2..13 streamed, the later ones replayed: the replay's own refill found the table's end
    assert graphs.step is not None and sum(graphs.step.replays.values()) > 0
    assert model.aggregator.total_frames_processed == 14
    revert_fvkv(model)


class _FailingGraphs:
    def capture(self, fn, host):
        fn()  # runs the step's Python, as a capture does, then fails (a sync inside it, say)
        raise RuntimeError("operation not permitted when stream is capturing")


def test_a_capture_that_raises_leaves_the_stream_as_it_was(images):
    model = _graph_model(rope3d=True)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2)
    eager = _stream(model, images[:6])
    state = (handle.stored, handle.cache.frame_ids(0).tolist(), model.aggregator.total_frames_processed)
    with pytest.raises(RuntimeError, match="capturing"):
        _stream(model, images, graphs=_FailingGraphs())
    # frames 0-1 (scale phase) and 2 (the warm-up program's first, eager) ran; frame 3's capture failed and its
    # Python left nothing behind
    assert (handle.stored, model.aggregator.total_frames_processed) == (3, 3) and not handle.frame_open
    assert not any(handle.cache._host_bookkeeping()[2])  # no layer marked updated
    assert state[0] == 6 and len(eager) == 6
    revert_fvkv(model)
