"""Held lanes: a lane whose stream has no frame at a batched step keeps its memory exactly, while the others step.

What ``fvkv serve`` needs (a session between two frames): :meth:`fvkv.FrameKVCache.holding` around the step, and
``LaneStep(..., hold=...)`` on the StreamVGGT lanes.
"""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

from fvkv import FrameKVCache
from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream
from fvkv.integrations.streamvggt.lanes import LaneStep
from tests.fake_streamvggt import FakeStreamVGGT
from tests.streams import frame_keys, frame_values, small_config

H_IMG, W_IMG = 28, 42
OUTPUTS = ("pose_enc", "depth", "depth_conf")
TOL = dict(rtol=1e-5, atol=1e-5)


def _model(seed=0):
    torch.manual_seed(seed)
    return FakeStreamVGGT().eval()


def _source(n, seed):
    gen = torch.Generator().manual_seed(500 + seed)
    return torch.rand(n, 3, H_IMG, W_IMG, generator=gen)


def _lane_state(sd: dict, lane: int) -> dict:
    """Every tensor of a cache state dict, restricted to one lane."""
    out = {}
    for name, t in sd.items():
        if not isinstance(t, torch.Tensor):
            continue
        dim = 0 if name == "step" or name.startswith("anchor_") else 1
        out[name] = t.select(dim, lane).clone()
    return out


def _solo(model, frames, **options):
    handle = apply_fvkv_to_streamvggt(model, **options)
    runs = []
    for out in stream(model, frames, outputs=OUTPUTS, progress=False):
        runs.append((out, handle.cache.frame_ids(handle.num_layers - 1)[0].clone()))
    revert_fvkv(model)
    return runs


def _gappy_run(model, options, *, cuda_graph=False):
    """Three sessions through three lanes, each frame late at random (its lane held), one joining later."""
    gappy, steady, late = _source(9, 0), _source(14, 1), _source(6, 2)
    handle = apply_fvkv_to_streamvggt(model, **options)
    step = LaneStep(model, handle, lanes=3, outputs=OUTPUTS, cuda_graph=cuda_graph)
    rng = random.Random(3)
    got = {0: [], 1: [], 2: []}
    pos = [0, 0, 0]
    sources = [gappy, steady, late]
    held_steps = 0
    with torch.no_grad():
        for t in range(40):
            images, joining, hold = [None] * 3, [False] * 3, [False] * 3
            for lane, source in enumerate(sources):
                if lane == 2 and t < 5:  # the third session joins later, in a lane that ran empty
                    continue
                if pos[lane] >= len(source):
                    continue
                if t > 0 and pos[lane] > 0 and rng.random() < 0.4:  # no frame ready: the lane waits
                    hold[lane] = True
                    continue
                images[lane] = source[pos[lane]]
                joining[lane] = pos[lane] == 0
            if all(i is None for i in images):
                if all(p >= len(s) for p, s in zip(pos, sources)):
                    break
                continue
            result = step(images, joining, hold)
            held_steps += sum(hold)
            last = handle.cache.frame_ids(handle.num_layers - 1)
            for lane in range(3):
                if images[lane] is not None and not hold[lane]:
                    out = {k: result[k][lane : lane + 1].clone() for k in OUTPUTS}
                    ids = last[lane][last[lane] >= 0].clone()
                    got[lane].append((out, ids))
                    pos[lane] += 1
    revert_fvkv(model)
    assert held_steps > 5
    return sources, got, step


def _assert_equal_to_solo(model, sources, got, options):
    for lane, source in enumerate(sources):
        solo = _solo(model, source, **options)
        assert len(got[lane]) == len(solo) == len(source)
        for t, ((a, ids_a), (b, ids_b)) in enumerate(zip(solo, got[lane])):
            assert torch.equal(ids_a[ids_a >= 0], ids_b), f"lane {lane} frame {t}: retained frames differ"
            for key in OUTPUTS:
                torch.testing.assert_close(b[key], a[key], **TOL, msg=f"{key}: lane {lane} frame {t}")


@pytest.mark.parametrize("num_anchors", [0, 2])
def test_a_session_with_gaps_equals_its_solo_run(num_anchors):
    model = _model()
    options = dict(mid_capacity=3, num_anchors=num_anchors)
    sources, got, _ = _gappy_run(model, options)
    _assert_equal_to_solo(model, sources, got, options)


@pytest.mark.parametrize("num_anchors", [0, 2])
def test_held_lanes_in_the_replayed_step_equal_their_solo_runs(num_anchors, monkeypatch):
    # The CUDA-graph step on the CPU (tests._graph_emulation): holding() sits around each replay, device work only.
    from fvkv.integrations.streamvggt import lanes as streamvggt_lanes
    from tests._graph_emulation import emulated_cuda_graphs

    setup = streamvggt_lanes.frame_setup  # refuses cuda_graph off CUDA: ask it for the eager set-up
    monkeypatch.setattr(
        streamvggt_lanes, "frame_setup", lambda m, h, o, d, graph, dtype: setup(m, h, o, d, False, dtype)
    )
    model = _model()
    options = dict(mid_capacity=3, num_anchors=num_anchors)
    with emulated_cuda_graphs():
        sources, got, step = _gappy_run(model, options, cuda_graph=True)
    assert step.graphed.eager_steps == 1 and sum(step.graphed.replays.values()) == step.steps - 1
    _assert_equal_to_solo(model, sources, got, options)


@pytest.mark.parametrize("num_anchors", [0, 2])
def test_a_held_lane_state_is_bit_equal_before_and_after_a_held_step(num_anchors):
    model = _model(1)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2, num_anchors=num_anchors)
    step = LaneStep(model, handle, lanes=2, outputs=OUTPUTS)
    frames = _source(12, 3)
    with torch.no_grad():
        for t in range(6):  # past the pool's capacity: evictions have happened
            step([frames[t], frames[t + 6]], [t == 0, t == 0])
        cache, camera = handle.cache, handle.camera
        before = _lane_state(cache.state_dict(), 0)
        cam_before = camera.k_pool[:, 0].clone(), camera.v_pool[:, 0].clone()
        held_slots = cache.slot_tiers(handle.num_layers - 1)[0] != 0
        for _ in range(3):
            step([frames[11], frames[6]], [False, False], [True, False])
        after = _lane_state(cache.state_dict(), 0)
        other = cache.selection_state.step[1].item()
    revert_fvkv(model)
    assert before.keys() == after.keys()
    for name in before:
        assert torch.equal(before[name], after[name]), f"{name} of the held lane changed"
    # The camera head's entries of every frame the lane retains are untouched (its write slot holds nothing).
    for got, want in zip((camera.k_pool[:, 0], camera.v_pool[:, 0]), cam_before):
        assert torch.equal(got[:, :, held_slots], want[:, :, held_slots])
    assert other == 9  # the other lane stepped three more frames


def test_holding_the_cache_keeps_the_held_lanes_and_steps_the_others():
    cfg = small_config(batch_size=3, mid_capacity=2, num_anchors=0)
    cache = FrameKVCache(cfg)
    L, B, H, N, D = cfg.num_layers, cfg.batch_size, cfg.num_heads, cfg.tokens_per_frame, cfg.head_dim

    rng = np.random.default_rng(0)

    def frame(t):
        keys, values = frame_keys(rng, L, B, H, N, D), frame_values(t, L, B, H, N, D)
        for l in range(L):
            cache.update(keys[l], values[l], l)
        cache.end_frame(None)

    for t in range(4):
        frame(t)
    before = cache.state_dict()
    with cache.holding([1]):
        frame(4)
    after = cache.state_dict()
    for lane in range(B):
        a, b = _lane_state(before, lane), _lane_state(after, lane)
        same = all(torch.equal(a[k], b[k]) for k in a)
        assert same == (lane == 1), f"lane {lane}"
    assert cache.selection_state.step.tolist() == [5, 4, 5]


def test_holding_refuses_bad_lanes_and_an_open_frame_and_changes_nothing():
    cfg = small_config(batch_size=2)
    cache = FrameKVCache(cfg)
    with pytest.raises(ValueError, match="lanes"):
        with cache.holding([5]):
            pass
    with pytest.raises(TypeError, match="lanes"):
        with cache.holding(torch.zeros(2)):
            pass
    L, B, H, N, D = cfg.num_layers, cfg.batch_size, cfg.num_heads, cfg.tokens_per_frame, cfg.head_dim
    cache.update(frame_keys(np.random.default_rng(0), L, B, H, N, D)[0], frame_values(0, L, B, H, N, D)[0], 0)
    before = cache.state_dict()
    with pytest.raises(RuntimeError, match="open frame"):
        with cache.holding([0]):
            pass
    after = cache.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if isinstance(before[k], torch.Tensor))


def test_the_lane_step_refuses_a_first_step_with_every_lane_held_and_a_frame_of_another_size():
    model = _model()
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2)
    step = LaneStep(model, handle, lanes=2, outputs=OUTPUTS)
    frames = _source(2, 0)
    with torch.no_grad():
        with pytest.raises(ValueError, match="first step"):
            step([None, frames[0]], [False, True], [False, True])
        step([frames[0], None], [True, False])
        with pytest.raises(ValueError, match="lane 1"):
            step([frames[1], torch.rand(3, 14, 14)], [False, True])
    revert_fvkv(model)
