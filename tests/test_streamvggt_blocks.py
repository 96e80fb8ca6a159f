"""The segmented frame step (fvkv.integrations.streamvggt.blocks) against the model's own blocks, on the CPU.

The protocol test model (tests/fake_streamvggt.py) has StreamVGGT's block layout (norm1, attn with q/k norms and
2-D RoPE, layer scales, norm2, mlp), so every check here runs without StreamVGGT's source; its GPU run (inductor,
CUDA graphs, bf16) is benchmarks/bench_frame.py's numerics section and tests/test_streamvggt_real.py.
"""

from __future__ import annotations

import pytest
import torch

from fvkv.integrations._compile import compile_enabled
from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream
from fvkv.integrations.streamvggt import blocks as streamvggt_blocks
from fvkv.integrations.streamvggt.blocks import CastWeights, apply_rope, needed_depths, rope_tables
from fvkv.integrations.streamvggt.step import FrameStep
from tests.fake_streamvggt import FakeStreamVGGT

H_IMG, W_IMG = 28, 42
OUTPUTS = ("depth", "depth_conf", "world_points", "pose_enc")


def _model(seed=0):
    torch.manual_seed(seed)
    return FakeStreamVGGT().eval()


def _frames(n, seed=1):
    return torch.rand(n, 3, H_IMG, W_IMG, generator=torch.Generator().manual_seed(seed))


def _run(model, frames, **options):
    with torch.no_grad():
        return list(stream(model, frames, outputs=OUTPUTS, progress=False, mid_capacity=3, **options))


def _hook_every_block(model):
    """A no-op forward hook on one block module: the step then runs the model's own blocks (see FrameStep)."""
    return model.aggregator.global_blocks[0].attn.register_forward_hook(lambda *args: None)


def test_segmented_step_equals_the_models_own_blocks_bit_for_bit():
    """fp32: the segments (RoPE from tables gathered once, no block forward) compute exactly the same values."""
    model, frames = _model(), _frames(8)
    segmented = _run(model, frames)
    hook = _hook_every_block(model)
    try:
        own = _run(model, frames)
    finally:
        hook.remove()
    for t, (a, b) in enumerate(zip(own, segmented)):
        for key in OUTPUTS:
            assert torch.equal(a[key], b[key]), f"{key} differs at frame {t}"


def test_the_step_runs_segmented_for_a_streamvggt_layout_and_by_blocks_otherwise():
    model = _model()
    handle = apply_fvkv_to_streamvggt(model)
    step = FrameStep(model, handle, (1, 3, H_IMG, W_IMG), "cpu", None, {"depth"})
    assert step.blocks is not None
    del model.aggregator.global_blocks[1].ls2  # no layer scale: not StreamVGGT's block
    with pytest.warns(RuntimeWarning, match="global_blocks\\[1\\] has no ls2"):
        step = FrameStep(model, handle, (1, 3, H_IMG, W_IMG), "cpu", None, {"depth"}, compile=True)
    assert step.blocks is None
    revert_fvkv(model)


def test_rope_tables_reproduce_the_models_rope_and_a_different_rope_is_refused():
    model = _model()
    agg = model.aggregator
    pos = agg.position_getter(1, 2, 3, "cpu") + 1
    tables = rope_tables(agg.rope, pos, 8, torch.float32)
    x = torch.randn(1, 4, 6, 8)
    assert torch.equal(apply_rope(x, tables), agg.rope(x, pos))
    agg.rope.frequency = 10.0  # the model's RoPE no longer matches the tables' assumptions
    with pytest.raises(ValueError, match="RoPE does not match"):
        streamvggt_blocks.check_rope(agg.rope, pos, tables, 8, torch.float32)


def test_cast_weights_hold_the_same_rounding_and_give_the_model_back_unchanged():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(16, 32), torch.nn.GELU(), torch.nn.Linear(32, 8), torch.nn.LayerNorm(8))
    params = {name: (p, p.detach().clone()) for name, p in net.named_parameters()}
    cast = CastWeights([net], dtype=torch.bfloat16)
    assert cast.nbytes() == 2 * sum(p.numel() for name, p in net.named_parameters() if not name.startswith("3."))
    x = torch.randn(4, 16)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        expected = net(x)
        with cast.swapped():
            assert net[0].weight.dtype == torch.bfloat16 and net[3].weight.dtype == torch.float32  # norms stay
            got = net(x)
    assert torch.equal(got, expected)  # autocast's per-call cast rounds the same way
    for name, p in net.named_parameters():
        original, value = params[name]
        assert p is original and p.dtype == torch.float32 and torch.equal(p, value), name


def test_compile_flag_and_heads_dtype_are_checked_before_the_model_is_patched():
    assert compile_enabled(True, torch.device("cpu")) is False  # on the CPU True compiles nothing
    assert compile_enabled(True, torch.device("cuda")) is True
    assert compile_enabled("always", torch.device("cpu")) is True and compile_enabled(False, "cuda") is False
    model = _model()
    with pytest.raises(ValueError, match="compile must be True, False or 'always'"):
        next(stream(model, _frames(2), compile="yes", progress=False))
    with pytest.raises(ValueError, match="heads_dtype"):
        next(stream(model, _frames(2), heads_dtype=torch.float32, progress=False))
    assert not hasattr(model, "_fvkv_handle")


def test_needed_depths_are_the_heads_layers_and_the_last():
    model = _model()
    assert needed_depths(model, 3, {"depth"}) == {0, 1, 2}  # the fake heads name no layers: every depth
    model.depth_head.intermediate_layer_idx = [0, -2]
    model.point_head.intermediate_layer_idx = [0]
    assert needed_depths(model, 3, {"depth", "points"}) == {0, 1, 2}
    assert needed_depths(model, 3, {"points"}) == {0, 2}
    assert needed_depths(model, 3, set()) == {2}


def test_compiled_step_traces_each_segment_once_without_graph_breaks_and_equals_eager(monkeypatch):
    """compile="always" on the CPU, through the aot_eager backend (the tracing without inductor's C++ build):
    one graph per segment kind for every depth and frame, no break, the same outputs (fp32, 1e-6)."""
    import torch._dynamo
    from torch._dynamo.utils import counters

    monkeypatch.setattr(streamvggt_blocks, "COMPILE_BACKEND", "aot_eager")
    torch._dynamo.reset()
    counters.clear()
    model, frames = _model(), _frames(6)
    eager = _run(model, frames, compile=False)
    compiled = _run(model, frames, compile="always")
    # embed, first, middle (emitting a depth's tokens or not: the fake heads read every depth, so one), last
    assert counters["stats"]["unique_graphs"] == 4, dict(counters["stats"])
    assert not counters["graph_break"], dict(counters["graph_break"])
    for t, (a, b) in enumerate(zip(eager, compiled)):
        for key in OUTPUTS:
            torch.testing.assert_close(b[key], a[key], rtol=1e-6, atol=1e-6, msg=f"{key} at frame {t}")
    torch._dynamo.reset()


def test_compiled_heads_trace_once_each_without_graph_breaks_and_equal_eager(monkeypatch):
    """step.COMPILE_HEADS: the depth and point heads as compiled functions too (aot_eager on the CPU): two more
    graphs, no break, no recompile over the frames, the same outputs (fp32, 1e-6)."""
    import torch._dynamo
    from torch._dynamo.utils import counters

    from fvkv.integrations.streamvggt import step as streamvggt_step

    monkeypatch.setattr(streamvggt_blocks, "COMPILE_BACKEND", "aot_eager")
    monkeypatch.setattr(streamvggt_step, "COMPILE_HEADS", True)
    torch._dynamo.reset()
    counters.clear()
    model, frames = _model(), _frames(6)
    eager = _run(model, frames, compile=False)
    compiled = _run(model, frames, compile="always")
    assert counters["stats"]["unique_graphs"] == 4 + 2, dict(counters["stats"])
    assert not counters["graph_break"], dict(counters["graph_break"])
    for t, (a, b) in enumerate(zip(eager, compiled)):
        for key in OUTPUTS:
            torch.testing.assert_close(b[key], a[key], rtol=1e-6, atol=1e-6, msg=f"{key} at frame {t}")
    torch._dynamo.reset()


def test_a_failing_compiler_warns_once_and_the_step_runs_uncompiled(monkeypatch):
    monkeypatch.setattr(streamvggt_blocks, "COMPILE_BACKEND", _broken_backend)
    model, frames = _model(), _frames(3)
    eager = _run(model, frames, compile=False)
    with pytest.warns(RuntimeWarning, match="torch.compile of the frame step failed"):
        compiled = _run(model, frames, compile="always")
    for a, b in zip(eager, compiled):
        assert torch.equal(a["depth"], b["depth"])


def _broken_backend(gm, example_inputs):
    raise RuntimeError("no C++ compiler found")
