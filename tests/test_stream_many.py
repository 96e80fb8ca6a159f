"""stream_many: lanes of one batched step equal each source's solo stream() run (outputs and selections).

CPU, fp32, the protocol-faithful test model. Tolerance 1e-5 (rtol and atol): a lane is the same math as
the solo run on a batch of B rows instead of 1 (matmul blocking may differ by rounding), and a full lane
runs under an all-True mask while another lane warms up (SDPA's masked and unmasked paths round apart).
Selections must be identical: every layer's slot table (frame per slot) and tiers, per lane.
"""

from __future__ import annotations

import random

import pytest
import torch

from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, patched_handle, revert_fvkv, stream, stream_many
from fvkv.integrations.streamvggt.lanes import LaneRunner, SourcesFailed
from tests.fake_streamvggt import FakeStreamVGGT

H_IMG, W_IMG = 28, 42
OUTPUTS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
TOL = dict(rtol=1e-5, atol=1e-5)


def _model(seed=0):
    torch.manual_seed(seed)
    return FakeStreamVGGT().eval()


def _source(n, seed):
    gen = torch.Generator().manual_seed(1000 + seed)
    return torch.rand(n, 3, H_IMG, W_IMG, generator=gen)


def _selection(cache, lane):
    """Every layer's slot table and tiers of one lane: [L, P] each."""
    L = cache.cfg.num_layers
    frames = torch.stack([cache.slot_frames(l)[lane] for l in range(L)]).clone()
    tiers = torch.stack([cache.slot_tiers(l)[lane] for l in range(L)]).clone()
    return frames, tiers


def _solo(model, frames, **options):
    handle = apply_fvkv_to_streamvggt(model, **options)
    runs = [(out, _selection(handle.cache, 0)) for out in stream(model, frames, outputs=OUTPUTS, progress=False)]
    nbytes = (handle.cache.nbytes(), handle.camera.nbytes()) if runs else None
    revert_fvkv(model)
    return runs, nbytes


def _lanes(model, sources, lanes, **options):
    """{source: [(outputs, selection)]} of a lanes run, and the runner."""
    handle = apply_fvkv_to_streamvggt(model, **options)
    runner = LaneRunner(model, handle, sources, lanes=lanes, outputs=OUTPUTS)
    got = {i: [] for i in range(len(sources))}
    for index, frame, out in runner:
        lane = runner.lane_sources.index(index)
        assert frame == len(got[index]) == out["frame"]
        got[index].append((out, _selection(handle.cache, lane)))
    return got, runner, handle


def _assert_equal_to_solo(model, sources, got, **options):
    for i, source in enumerate(sources):
        solo, _ = _solo(model, source, **options)
        assert len(got[i]) == len(solo) == len(source), f"source {i}"
        for t, ((a, sel_a), (b, sel_b)) in enumerate(zip(solo, got[i], strict=True)):
            assert torch.equal(sel_a[0], sel_b[0]), f"source {i} frame {t}: slot frames differ"
            assert torch.equal(sel_a[1], sel_b[1]), f"source {i} frame {t}: slot tiers differ"
            assert a["cache_bytes"] == b["cache_bytes"] and a["frame"] == b["frame"] == t
            for key in OUTPUTS:
                assert b[key].shape == a[key].shape, key
                torch.testing.assert_close(b[key], a[key], **TOL, msg=f"{key}: source {i} frame {t}")


@pytest.mark.parametrize("num_anchors", [0, 2])
def test_lanes_equal_solo_runs_with_joins_mid_stream(num_anchors):
    model = _model()
    # Lengths differ so that sources leave at different steps and later ones join lanes mid-stream; one
    # source is longer than the pool (eviction in a lane while its neighbours warm up).
    sources = [_source(n, seed) for seed, n in enumerate([9, 3, 5, 1, 7, 4])]
    options = dict(mid_capacity=3, num_anchors=num_anchors)
    got, runner, _ = _lanes(model, sources, 3, **options)
    assert runner.joins == 3 and runner.frames == 29 and runner.steps < 29
    _assert_equal_to_solo(model, sources, got, **options)


def test_sixteen_sources_of_random_lengths_through_four_lanes():
    rng = random.Random(19)
    model = _model(1)
    lengths = [rng.randint(1, 14) for _ in range(16)]
    sources = [_source(n, seed) for seed, n in enumerate(lengths)]
    options = dict(mid_capacity=3, num_anchors=2)
    got, runner, _ = _lanes(model, sources, 4, **options)
    assert runner.frames == sum(lengths) and runner.joins == 12
    assert runner.steps < sum(lengths) // 2  # the lanes ran side by side
    _assert_equal_to_solo(model, sources, got, **options)


def test_stream_many_patches_reverts_and_yields_solo_outputs():
    model = _model()
    sources = [_source(5, 0), [f for f in _source(2, 1)], _source(4, 2)]  # a tensor, a list of frames
    results = {i: [] for i in range(3)}
    order = []
    for index, frame, out in stream_many(
        model, sources, lanes=2, outputs=("pose_enc", "depth"), progress=False, mid_capacity=2
    ):
        assert set(out) == {"frame", "cache_bytes", "pose_enc", "depth"} and out["frame"] == frame
        results[index].append(out)
        order.append(index)
    assert patched_handle(model) is None  # patched for the run, reverted after
    assert order[:5] == [0, 1, 0, 1, 0] and order[5] == 2  # source 2 joins lane 1 at step 3, after source 1
    for i, source in enumerate(sources):
        solo = list(stream(model, source, outputs=("pose_enc", "depth"), progress=False, mid_capacity=2))
        assert len(solo) == len(results[i])
        for a, b in zip(solo, results[i]):
            assert a["cache_bytes"] == b["cache_bytes"]
            for key in ("pose_enc", "depth"):
                torch.testing.assert_close(b[key], a[key], **TOL)


def test_idle_lanes_and_empty_sources_do_not_change_results():
    model = _model()
    sources = [_source(4, 0), _source(0, 1), _source(6, 2)]
    got, runner, _ = _lanes(model, sources, 4, mid_capacity=2)  # more lanes than sources: two stay idle
    assert runner.frames == 10 and runner.steps == 6 and got[1] == []
    _assert_equal_to_solo(model, [sources[0], sources[2]], {0: got[0], 1: got[2]}, mid_capacity=2)


def test_cache_bytes_are_lanes_times_one_stream_and_never_reallocated():
    model = _model()
    sources = [_source(n, s) for s, n in enumerate([6, 2, 3, 5, 2])]
    _, (solo_kv, solo_camera) = _solo(model, sources[0], mid_capacity=3, num_anchors=2)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=3, num_anchors=2)
    runner = LaneRunner(model, handle, sources, lanes=3, outputs=("pose_enc",))
    pointers = set()
    for _, _, out in runner:
        assert out["cache_bytes"] == solo_kv  # one lane's share is the solo stream's pool
        pointers.add((handle.cache.k_pool.data_ptr(), handle.cache.v_pool.data_ptr(), handle.camera.k_pool.data_ptr()))
    assert runner.joins == 2
    assert handle.cache.nbytes() == 3 * solo_kv and handle.camera.nbytes() == 3 * solo_camera
    assert len(pointers) == 1  # the same pools from the first step to the last, through joins and leaves
    revert_fvkv(model)


def test_stride_and_max_frames_apply_per_source():
    model = _model()
    sources = [_source(7, 0), _source(3, 1)]
    got = {}
    for index, _, out in stream_many(
        model, sources, lanes=2, outputs=("pose_enc",), progress=False, stride=2, max_frames=3, mid_capacity=2
    ):
        got.setdefault(index, []).append(out["pose_enc"])
    for i, source in enumerate(sources):
        solo = [
            o["pose_enc"]
            for o in stream(
                model, source, outputs=("pose_enc",), progress=False, stride=2, max_frames=3, mid_capacity=2
            )
        ]
        assert len(solo) == len(got[i]) == min(3, (len(source) + 1) // 2)
        for a, b in zip(solo, got[i]):
            torch.testing.assert_close(b, a, **TOL)


def test_bad_arguments_raise_clearly_and_leave_the_model_unpatched():
    model = _model()
    sources = [_source(2, 0)]
    with pytest.raises(ValueError, match="lanes must be >= 1"):
        stream_many(model, sources, lanes=0)
    with pytest.raises(TypeError, match="lanes must be an int"):
        stream_many(model, sources, lanes=2.0)
    with pytest.raises(TypeError, match="sources must be a list or tuple"):
        stream_many(model, _source(2, 0), lanes=2)
    with pytest.raises(ValueError, match="outputs"):
        stream_many(model, sources, lanes=2, outputs=("normals",))
    with pytest.raises(ValueError, match="frame-level policy"):
        stream_many(model, sources, lanes=2, policy="token_diversity")
    with pytest.raises(ValueError, match="dtype must be None or one of"):
        stream_many(model, sources, lanes=2, dtype=torch.float64)
    with pytest.raises(TypeError):
        stream_many(model, sources, lanes=2, no_such_option=1)
    with pytest.raises(ValueError, match="cuda_graph=True needs"):
        next(stream_many(model, sources, lanes=2, cuda_graph=True, progress=False))
    assert patched_handle(model) is None


def test_a_model_patched_with_a_token_level_policy_is_refused_before_any_step():
    model = _model()
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2, policy="token_diversity")
    try:
        with pytest.raises(ValueError, match="stream_many needs a frame-level policy"):
            next(stream_many(model, [_source(2, 0)], lanes=2, progress=False))
        assert patched_handle(model) is handle and handle.cache is None  # as it was: patched, nothing allocated
    finally:
        revert_fvkv(model)


def test_sources_of_another_frame_size_are_refused_when_they_join():
    model = _model()
    other = torch.rand(2, 3, 2 * H_IMG, W_IMG)
    run = stream_many(model, [_source(2, 0), other], lanes=2, progress=False, mid_capacity=2)
    with pytest.raises(SourcesFailed, match=r"sources\[1\] has frames of shape \[3, 56, 42\].*once per frame size"):
        list(run)
    assert patched_handle(model) is None
    mixed = [torch.rand(3, H_IMG, W_IMG), torch.rand(3, 2 * H_IMG, W_IMG)]
    with pytest.raises(SourcesFailed, match=r"frame 1 of sources\[0\].*one size"):
        list(stream_many(model, [mixed], lanes=2, progress=False, mid_capacity=2))


def test_unbounded_retention_is_resolved_to_the_longest_source():
    from fvkv import RetentionOptions

    model = _model()
    sources = [_source(5, 0), _source(3, 1)]
    got = {0: [], 1: []}
    for index, _, out in stream_many(
        model, sources, lanes=2, outputs=("pose_enc",), progress=False, retention=RetentionOptions.unbounded()
    ):
        got[index].append(out["pose_enc"])
    for i, source in enumerate(sources):  # nothing evicted in either run: the same outputs as the solo run
        solo = stream(model, source, outputs=("pose_enc",), progress=False, retention=RetentionOptions.unbounded())
        for a, b in zip(solo, got[i], strict=True):
            torch.testing.assert_close(b, a["pose_enc"], **TOL)
    with pytest.raises(ValueError, match=r"sources \[1\] is unknown"):
        list(
            stream_many(
                model, [sources[0], iter(sources[1])], lanes=2, progress=False, retention=RetentionOptions.unbounded()
            )
        )


@pytest.mark.gpu
@pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="CUDA graphs need a CUDA device (CPU siblings: test_lanes_equal_solo_runs_with_joins_mid_stream and "
    "test_sixteen_sources_of_random_lengths_through_four_lanes, eager)",
)
@pytest.mark.parametrize("num_anchors", [0, 2])
def test_cuda_graph_lanes_equal_eager_lanes_and_every_later_step_is_a_replay(num_anchors):
    model = _model().cuda()
    sources = [_source(n, seed).cuda() for seed, n in enumerate([9, 3, 5, 1, 7, 4, 6])]
    options = dict(mid_capacity=3, num_anchors=num_anchors)
    eager, _, _ = _lanes(model, sources, 3, **options)
    handle = apply_fvkv_to_streamvggt(model, **options)
    runner = LaneRunner(model, handle, sources, lanes=3, outputs=OUTPUTS, device=None, cuda_graph=True)
    graphed = {i: [] for i in range(len(sources))}
    for index, _, out in runner:
        graphed[index].append((out, _selection(handle.cache, runner.lane_sources.index(index))))
    assert runner.joins >= 3
    replays = runner.graphed.replays
    assert runner.graphed.eager_steps + sum(replays.values()) == runner.steps
    if handle.cache.warmup_replayable:
        # The first step runs eagerly and captures both phases; every later step, joins included, replays.
        assert runner.graphed.eager_steps == 1, replays
        assert replays["warmup"] > 0
    if num_anchors == 0:  # the pool fills between joins (anchors fill only when frames are promoted)
        assert replays["steady"] > 0
    # fp32 math on the GPU; eager and replay run the same kernels, but the eager step's warm-up and the captured
    # one may pick different SDPA backends.
    assert_lanes_equal(graphed, eager, rtol=1e-4)
    revert_fvkv(model)


def assert_lanes_equal(graphed: dict, eager: dict, rtol: float) -> None:
    """Per source and frame, ``(outputs, selection)`` of a graphed run equal the eager run's (selections exactly)."""
    for i in eager:
        for t, ((a, sel_a), (b, sel_b)) in enumerate(zip(eager[i], graphed[i], strict=True)):
            assert torch.equal(sel_a[0], sel_b[0]) and torch.equal(sel_a[1], sel_b[1]), f"source {i} frame {t}"
            for key in OUTPUTS:
                torch.testing.assert_close(b[key], a[key], rtol=rtol, atol=1e-5, msg=f"{key}: source {i} frame {t}")


class _OpTrace:
    """The aten ops (name, input shapes) a block of code runs: what a CUDA graph of it would record."""

    def __init__(self):
        from torch.utils._python_dispatch import TorchDispatchMode

        trace = self.ops = []

        class Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                shapes = tuple(tuple(a.shape) for a in args if isinstance(a, torch.Tensor))
                trace.append((str(func), shapes))
                return func(*args, **(kwargs or {}))

        self.mode = Mode()


def test_every_step_after_the_first_runs_one_program_per_phase_whatever_the_lanes_ages():
    """CPU sibling of the CUDA-graph test: the ops of a step (what a graph records) depend on the phase only.

    Steps where lanes join (the restart runs between steps), leave or warm up beside full lanes run the same
    ops with the same shapes as any other step of their phase, and none reads a value back to the host, so one
    captured graph per phase replays them all.
    """
    from fvkv.integrations.streamvggt import lanes as streamvggt_lanes

    model = _model()
    sources = [_source(n, seed) for seed, n in enumerate([7, 2, 4, 1, 6, 3])]
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2, check_finite="never")
    traces = []  # (phase, ops) per step

    class Traced(streamvggt_lanes.FrameStep):
        def __call__(self, image):
            phase = "steady" if handle.cache is not None and handle.cache.is_full else "warmup"
            trace = _OpTrace()
            with trace.mode:
                out = super().__call__(image)
            traces.append((phase, trace.ops))
            return out

    original = streamvggt_lanes.FrameStep
    streamvggt_lanes.FrameStep = Traced
    try:
        runner = LaneRunner(model, handle, sources, lanes=3, outputs=("pose_enc", "depth"))
        list(runner)
    finally:
        streamvggt_lanes.FrameStep = original
        revert_fvkv(model)
    assert runner.joins == 3 and len(traces) == runner.steps
    later = traces[1:]  # the first step allocates the caches and starts every lane
    programs = {phase: {tuple(ops) for p, ops in later if p == phase} for phase in ("warmup", "steady")}
    assert len(programs["warmup"]) == 1 and len(programs["steady"]) == 1, {k: len(v) for k, v in programs.items()}
    assert sum(p == "warmup" for p, _ in later) > 1  # joins took the pool back to the warm-up program
    for phase, ops in later:
        assert not any("_local_scalar_dense" in name or "item" in name for name, _ in ops), phase
