"""StreamVGGT's replayed frame step (``GraphedFrameStep``, what ``stream(..., cuda_graph=True)`` runs) on the CPU.

``tests/_graph_emulation.py`` stands in for ``torch.cuda.CUDAGraph``: a replay reruns the captured aten ops with
every host value of the capture baked in and none of the step's Python, so a replayed stream equals the eager
one only if nothing frame-dependent comes from the host. Runs in CI on the test model;
``tests/test_replay_with_anchors.py`` and ``tests/test_streamvggt_adapter.py`` run the real graphs on a GPU.
"""

from __future__ import annotations

import pytest
import torch

from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv
from fvkv.integrations.streamvggt.graph import GraphedFrameStep
from fvkv.integrations.streamvggt.step import FrameStep
from tests._graph_emulation import emulated_cuda_graphs
from tests.test_streamvggt_adapter import H_IMG, W_IMG, _frames, _inference, _model

# Anchors promoted every other frame with no thresholds: the tier fills, then cycles, within the stream.
ANCHORS = dict(mid_capacity=3, num_anchors=2, anchor_gap=2, tau_conf=0.0, tau_novel=0.0)
FRAMES = 16


def _stream(model, handle, frames, graphed: bool):
    step = FrameStep(model, handle, (1, 3, H_IMG, W_IMG), torch.device("cpu"), None, {"depth"})
    step.new_stream()
    runner = GraphedFrameStep(step) if graphed else step
    with torch.no_grad():
        outs = [{k: v.clone() for k, v in runner(f[None]).items()} for f in frames]
    return outs, runner


@pytest.mark.parametrize("options", [dict(mid_capacity=3), ANCHORS], ids=["no_anchors", "anchors"])
def test_every_frame_after_the_first_replays_and_equals_the_eager_stream(options):
    model, frames = _model(), _frames(FRAMES)
    handle = apply_fvkv_to_streamvggt(model, **options)
    eager, _ = _stream(model, handle, frames, graphed=False)
    cache = handle.cache
    layers = range(cache.cfg.num_layers)
    eager_ids = [cache.frame_ids(layer) for layer in layers]
    eager_tiers = cache.tiers(cache.cfg.num_layers - 1)
    with emulated_cuda_graphs():
        replayed, runner = _stream(model, handle, frames, graphed=True)
    assert runner.eager_steps == 1 and sum(runner.replays.values()) == FRAMES - 1
    assert runner.replays["warmup"] > 0 and runner.replays["steady"] > 0  # the pool filled during the replays
    for t, (got, want) in enumerate(zip(replayed, eager, strict=True)):
        for key in want:
            torch.testing.assert_close(
                got[key], want[key], atol=1e-5, rtol=1e-5, msg=lambda m, k=key, t=t: f"{t} {k}: {m}"
            )
    assert all(torch.equal(cache.frame_ids(layer), ids) for layer, ids in zip(layers, eager_ids))
    if options.get("num_anchors"):
        anchors = cache.tiers(cache.cfg.num_layers - 1)["anchors"][0]
        assert torch.equal(anchors, eager_tiers["anchors"][0]) and len(anchors) == 2
    revert_fvkv(model)


def test_a_replayed_stream_with_nothing_evicted_equals_the_unpatched_model():
    # An independent reference for the replays: the host model's own loop, not fvkv's eager step.
    model, frames = _model(), _frames(6)
    ref = _inference(model, frames)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=6)
    with emulated_cuda_graphs():
        replayed, runner = _stream(model, handle, frames, graphed=True)
    assert runner.eager_steps == 1 and sum(runner.replays.values()) == 5
    for t, (got, want) in enumerate(zip(replayed, ref, strict=True)):
        torch.testing.assert_close(got["depth"], want["depth"][..., 0], rtol=1e-5, atol=1e-5, msg=f"frame {t}")
    revert_fvkv(model)


@pytest.mark.parametrize("num_anchors", [0, 2])
def test_lanes_replay_every_step_after_the_first_and_equal_eager_lanes(num_anchors, monkeypatch):
    # CPU sibling of tests/test_stream_many.py::test_cuda_graph_lanes_equal_eager_lanes_and_every_later_step_is_a_replay
    from fvkv.integrations.streamvggt import lanes as streamvggt_lanes
    from fvkv.integrations.streamvggt.lanes import LaneRunner
    from tests.test_stream_many import OUTPUTS, _lanes, _model, _selection, _source, assert_lanes_equal

    model = _model()
    sources = [_source(n, seed) for seed, n in enumerate([9, 3, 5, 1, 7, 4, 6])]
    options = dict(mid_capacity=3, num_anchors=num_anchors)
    eager, _, _ = _lanes(model, sources, 3, **options)
    handle = apply_fvkv_to_streamvggt(model, **options)
    setup = streamvggt_lanes.frame_setup  # refuses cuda_graph off CUDA: ask it for the eager set-up
    monkeypatch.setattr(
        streamvggt_lanes, "frame_setup", lambda m, h, o, d, graph, dtype: setup(m, h, o, d, False, dtype)
    )
    runner = LaneRunner(model, handle, sources, lanes=3, outputs=OUTPUTS, device=None, cuda_graph=True)
    graphed = {i: [] for i in range(len(sources))}
    with emulated_cuda_graphs():
        for index, _, out in runner:
            graphed[index].append((out, _selection(handle.cache, runner.lane_sources.index(index))))
    replays = runner.graphed.replays
    assert runner.joins >= 3 and runner.graphed.eager_steps == 1 and replays["warmup"] > 0
    assert runner.graphed.eager_steps + sum(replays.values()) == runner.steps
    assert_lanes_equal(graphed, eager, rtol=1e-5)
    revert_fvkv(model)
