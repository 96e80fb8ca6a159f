"""Resuming a StreamVGGT stream: ``handle.state_dict()`` / ``load_state_dict()`` and ``stream(..., resume=state)``.

On the protocol test model (``tests.fake_streamvggt``) in fp32 on the CPU, a stream cut at frame ``c``, its state
saved (through ``torch.save``, as a checkpoint is), and resumed in a fresh model equals the uninterrupted stream
bit for bit: every output of every frame, the retained frames, the tiers and the camera head's cache. The cut is
placed before eviction starts, during the anchor tier's filling and in the steady state.
``tests/test_streamvggt_real.py`` runs the same check on StreamVGGT's own classes.
"""

from __future__ import annotations

import io

import pytest
import torch

from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, patched_handle, revert_fvkv, stream
from tests._graph_emulation import emulated_cuda_graphs
from tests.test_streamvggt_adapter import _frames, _model

# Anchors promoted every other frame with no thresholds: the tier fills, then cycles, within the stream.
ANCHORS = dict(mid_capacity=3, num_anchors=2, anchor_gap=2, tau_conf=0.0, tau_novel=0.0, anchor_window=4)
OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")
FRAMES = 14


def _saved(state: dict) -> dict:
    """``state`` through ``torch.save`` / ``torch.load`` (weights_only), as a checkpoint on disk holds it."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def _run(frames, cut=None, resume=None, **options):
    """The stream's results (and the state after frame ``cut - 1``) on a fresh model patched with ``options``."""
    model = _model()
    handle = apply_fvkv_to_streamvggt(model, **options)
    results, state = [], None
    for r in stream(model, frames, outputs=OUTPUTS, progress=False, resume=resume):
        results.append({k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in r.items()})
        if cut is not None and r["frame"] == cut - 1:
            state = _saved(handle.state_dict())
            break
    return results, state, handle


def _assert_same(got: list, want: list) -> None:
    assert [r["frame"] for r in got] == [r["frame"] for r in want]
    for g, w in zip(got, want, strict=True):
        for key in OUTPUTS:
            assert torch.equal(g[key], w[key]), (w["frame"], key)


@pytest.mark.parametrize(
    "options, cut",
    [
        (dict(mid_capacity=3), 2),  # before anything is evicted
        (dict(mid_capacity=3), 9),  # in the steady state
        (ANCHORS, 3),  # while the anchor tier fills
        (ANCHORS, 10),  # anchors cycling, the bank evicting
    ],
    ids=["warmup", "steady", "anchors-filling", "anchors-steady"],
)
def test_a_resumed_stream_equals_the_uninterrupted_one_bit_for_bit(options, cut):
    frames = _frames(FRAMES)
    whole, _, uninterrupted = _run(frames, **options)
    first, state, _ = _run(frames, cut=cut, **options)
    assert state["frames"] == cut
    _assert_same(first, whole[:cut])
    rest, _, resumed = _run(frames, resume=state, **options)
    assert rest[0]["frame"] == cut  # frame indices go on from the cut
    _assert_same(rest, whole[cut:])
    a, b = resumed.cache, uninterrupted.cache
    for layer in range(a.cfg.num_layers):
        assert torch.equal(a.frame_ids(layer), b.frame_ids(layer))
    assert a.frames_seen == b.frames_seen == FRAMES
    last = a.cfg.num_layers - 1
    ta, tb = a.tiers(last), b.tiers(last)
    assert all(torch.equal(x, y) for name in tb for x, y in zip(ta[name], tb[name], strict=True))
    if options.get("num_anchors"):
        assert len(b.tiers(last)["anchors"][0]) == 2  # the anchor tier did fill
    assert torch.equal(resumed.camera.k_pool, uninterrupted.camera.k_pool)


def test_state_dict_round_trips_in_one_handle_and_the_next_frame_goes_on():
    model, frames = _model(), _frames(8)
    handle = apply_fvkv_to_streamvggt(model, **ANCHORS)
    results = list(stream(model, frames[:5], outputs=("pose_enc",), progress=False))
    state = handle.state_dict()
    assert state["frames"] == 5 and state["format"] == "fvkv.streamvggt.handle"
    again = handle.state_dict()
    handle.load_state_dict(state)  # in place: the same cache object
    assert handle.cache.frames_seen == 5
    after = handle.state_dict()
    for key in ("frames", "model", "retention"):
        assert after[key] == again[key]
    assert all(torch.equal(after["camera"][k], again["camera"][k]) for k in ("k_pool", "v_pool"))
    rest = list(stream(model, frames, outputs=("pose_enc",), progress=False, resume=state))
    assert [r["frame"] for r in rest] == [5, 6, 7] and len(results) == 5
    revert_fvkv(model)


def test_a_state_before_the_first_frame_resumes_as_a_new_stream():
    model, frames = _model(), _frames(4)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2)
    state = handle.state_dict()
    assert state["cache"] is None and state["frames"] == 0
    got = [r["pose_enc"] for r in stream(model, frames, outputs=("pose_enc",), progress=False, resume=state)]
    want = [r["pose_enc"] for r in stream(_model(), frames, outputs=("pose_enc",), progress=False, mid_capacity=2)]
    assert all(torch.equal(g, w) for g, w in zip(got, want, strict=True))
    assert handle.cache.frames_seen == 4


def _started(frames=5, **options):
    model = _model()
    handle = apply_fvkv_to_streamvggt(model, **(options or dict(mid_capacity=3)))
    list(stream(model, _frames(frames), outputs=("pose_enc",), progress=False))
    return model, handle


def _snapshot(handle) -> dict:
    state = handle.state_dict()
    return {"frames": state["frames"], "cache": state["cache"], "camera": state["camera"]}


def _unchanged(before: dict, handle) -> None:
    after = _snapshot(handle)
    assert after["frames"] == before["frames"]
    for key, value in before["cache"].items():
        other = after["cache"][key]
        assert torch.equal(value, other) if isinstance(value, torch.Tensor) else value == other, key
    assert all(torch.equal(before["camera"][k], after["camera"][k]) for k in ("k_pool", "v_pool"))


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda s: s.update(format="something else"), "not a fvkv.streamvggt.handle handle state"),
        (lambda s: s.update(version=99), "format version 99"),
        (lambda s: s.update(model="0" * 16), "another model"),
        (lambda s: s["retention"].update(mid_capacity=4), r"other retention options \(differs in \['mid_capacity'\]"),
        # The configuration and the tensors disagree:
        (lambda s: s["cache"]["config"].update(tokens_per_frame=7), r"state_dict\[.k_pool.\] must be"),
        (lambda s: s["cache"]["k_pool"].fill_(float("nan")), "NaN or inf"),
        (lambda s: s["camera"].update(k_pool=s["camera"]["k_pool"][..., :1]), r"camera state\['k_pool'\]"),
        (lambda s: s["camera"]["v_pool"].fill_(float("inf")), r"camera state\['v_pool'\] holds NaN"),
        (
            lambda s: s["camera"].update(iterations=9),
            r"camera state\['k_pool'\] must be .* shape \[2, 1, 4, 5, 9, 16\]",
        ),
        (lambda s: s.update(frames=3), r"state\['frames'\] \(3\)"),
        (lambda s: s["cache"].update(updated=[True] + s["cache"]["updated"][1:]), "inside an open frame"),
        (lambda s: s.update(extra=1), "keys"),
    ],
)
def test_a_bad_state_is_refused_and_leaves_the_handle_as_it_was(edit, match):
    model, handle = _started(5)
    before = _snapshot(handle)
    cache, camera = handle.cache, handle.camera
    _, other = _started(7)  # another stream's state, which is loaded into this handle after each failed edit
    bad = other.state_dict()
    edit(bad)
    with pytest.raises((ValueError, TypeError), match=match):
        handle.load_state_dict(bad)
    assert handle.cache is cache and handle.camera is camera
    _unchanged(before, handle)


def test_a_state_of_another_model_or_options_is_refused_before_the_first_frame():
    _, handle = _started(4)
    state = handle.state_dict()
    bigger = _model()
    bigger.aggregator.global_blocks.append(bigger.aggregator.global_blocks[0].__class__(32, 4, qk_norm=True))
    apply_fvkv_to_streamvggt(bigger, mid_capacity=3)
    with pytest.raises(ValueError, match="another model"):
        patched_handle(bigger).load_state_dict(state)
    model = _model()
    with pytest.raises(ValueError, match="other retention options"):
        next(stream(model, _frames(6), progress=False, mid_capacity=5, resume=state))
    assert patched_handle(model) is None  # stream() reverted what it patched
    with pytest.raises(ValueError, match="tokens each"):
        next(stream(_model(), torch.rand(6, 3, 42, 42), progress=False, mid_capacity=3, resume=state))
    with pytest.raises(TypeError, match="resume must be"):
        next(stream(_model(), _frames(6), progress=False, resume=[1]))


def test_resuming_past_the_end_of_the_frames_is_refused():
    _, handle = _started(5)
    state = handle.state_dict()
    with pytest.raises(ValueError, match="fewer than the 5 to skip"):
        next(stream(_model(), _frames(3), progress=False, mid_capacity=3, resume=state))
    with pytest.raises(ValueError, match="past max_frames"):
        next(stream(_model(), _frames(9), progress=False, mid_capacity=3, max_frames=4, resume=state))
    # Exactly at the end: nothing left, and no error.
    assert list(stream(_model(), _frames(5), progress=False, mid_capacity=3, resume=state)) == []


def test_state_dict_is_refused_inside_an_open_frame():
    model, handle = _started(3)
    handle.frame_open = True  # as between a frame's first global layer and its end_frame
    with pytest.raises(RuntimeError, match="inside an open frame"):
        handle.state_dict()
    with pytest.raises(RuntimeError, match="inside an open frame"):
        handle.load_state_dict({})
    handle.frame_open = False


@pytest.mark.parametrize("cut", [2, 9])
def test_a_replayed_stream_resumes_by_capturing_again(cut, monkeypatch):
    # CPU sibling of the CUDA-graph path: the resumed runner's first frame is eager and captures both phases
    # against the loaded buffers; every later frame replays and equals the eager uninterrupted stream.
    from fvkv.integrations.streamvggt import streaming as streamvggt_stream
    from fvkv.integrations.streamvggt.graph import GraphedFrameStep

    frames = _frames(FRAMES)
    whole, _, _ = _run(frames, **ANCHORS)
    _, state, _ = _run(frames, cut=cut, **ANCHORS)
    setup = streamvggt_stream.frame_setup  # refuses cuda_graph off CUDA: ask it for the eager set-up
    monkeypatch.setattr(
        streamvggt_stream, "frame_setup", lambda m, h, o, d, graph, dtype: setup(m, h, o, d, False, dtype)
    )
    runners = []
    monkeypatch.setattr(
        streamvggt_stream, "GraphedFrameStep", lambda step: runners.append(GraphedFrameStep(step)) or runners[-1]
    )
    with emulated_cuda_graphs():
        rest = _run_graphed(frames, state)
    (runner,) = runners
    assert runner.eager_steps == 1 and sum(runner.replays.values()) == FRAMES - cut - 1
    assert [r["frame"] for r in rest] == list(range(cut, FRAMES))
    for g, w in zip(rest, whole[cut:], strict=True):
        for key in OUTPUTS:
            torch.testing.assert_close(g[key], w[key], rtol=1e-5, atol=1e-5)


def _run_graphed(frames, state):
    model = _model()
    apply_fvkv_to_streamvggt(model, **ANCHORS)
    results = [
        {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in r.items()}
        for r in stream(model, frames, outputs=OUTPUTS, progress=False, resume=state, cuda_graph=True)
    ]
    return results


def test_iter_frames_start_skips_without_reading(tmp_path):
    from fvkv.integrations.frames import iter_frames
    from tests.streams import write_image_folder

    folder = write_image_folder(tmp_path / "f", 4, size=(28, 42))
    (folder / "00.png").write_bytes(b"not an image")  # skipped, so never decoded
    assert len(list(iter_frames(folder, start=1))) == 3
    assert len(list(iter_frames(folder, start=4))) == 0  # exactly at the end: nothing, no error
    with pytest.raises(ValueError, match="fewer than the 5 to skip"):
        list(iter_frames(folder, start=5))
    frames = _frames(6)
    got = list(iter_frames(frames, stride=2, start=1))  # frames 2 and 4 of the tensor
    assert len(got) == 2 and torch.equal(got[0], frames[2]) and torch.equal(got[1], frames[4])
    paths = [folder / "01.png", folder / "02.png", tmp_path / "missing.png"]
    assert len(list(iter_frames(paths, start=0, max_frames=2))) == 2
    assert len(list(iter_frames([tmp_path / "missing.png", *paths[:2]], start=1))) == 2  # the missing one is skipped
    assert len(list(iter_frames(iter(frames), start=4, max_frames=5))) == 1  # max_frames counts the skipped
    with pytest.raises(ValueError, match="ended after 6 frames"):
        list(iter_frames(iter(frames), start=7))
    with pytest.raises(ValueError, match=r"start \(frames to skip\) must be >= 0"):
        list(iter_frames(frames, start=-1))


def test_resume_with_frames_the_caller_skipped():
    # skip_resumed=False: `frames` starts at the state's frame (as fvkv stream --resume passes them); max_frames
    # still counts the whole stream.
    frames = _frames(FRAMES)
    whole, _, _ = _run(frames, **ANCHORS)
    _, state, _ = _run(frames, cut=5, **ANCHORS)
    model = _model()
    apply_fvkv_to_streamvggt(model, **ANCHORS)
    rest = list(stream(model, frames[5:], outputs=OUTPUTS, progress=False, resume=state, skip_resumed=False))
    _assert_same(rest, whole[5:])
    capped = stream(
        model, frames[5:], outputs=("pose_enc",), progress=False, resume=state, skip_resumed=False, max_frames=7
    )
    assert [r["frame"] for r in capped] == [5, 6]
    assert list(stream(model, frames[5:], progress=False, resume=state, skip_resumed=False, max_frames=5)) == []
