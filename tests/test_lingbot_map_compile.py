"""``stream(..., compile=...)`` for LingBot-Map: compiled blocks equal eager ones, the flag, the model given back.

The compiled segments are traced with ``backend="aot_eager"``: the very graphs inductor would get, without its
code generation, which takes minutes on a small CPU (inductor's CPU backend on the tiny GCTStream with 3-D RoPE
gave a max error of 7.7e-7 against eager, by hand). The first part runs on a stand-in of LingBot-Map's layout
(no LingBot-Map needed); the second on LingBot-Map's own code at a tiny size, skipped when it does not import.
"""

from __future__ import annotations

import warnings

import pytest
import torch

from fvkv.integrations.lingbot_map import apply_fvkv_to_lingbot_map, revert_fvkv
from fvkv.integrations.lingbot_map import compile as lingbot_map_compile
from fvkv.integrations.lingbot_map.compile import CompiledBlocks, resolve_compile, start
from tests.test_lingbot_map_adapter import PATCHES, C, _Model


def _snapshot(model) -> dict:
    """Every parameter and buffer: the object, its storage and a copy of its values."""
    return {name: (t, t.data_ptr(), t.detach().clone()) for name, t in model.state_dict(keep_vars=True).items()}


def _assert_given_back(model, before: dict) -> None:
    after = model.state_dict(keep_vars=True)
    assert after.keys() == before.keys()
    for name, (obj, ptr, values) in before.items():
        assert after[name] is obj and after[name].data_ptr() == ptr, name  # the user's own Parameter object
        assert after[name].dtype == values.dtype and torch.equal(after[name], values), name
    for module in model.modules():
        assert "forward" not in vars(module), type(module).__name__


# -- the flag (anywhere)
def test_resolve_compile_follows_the_device_and_refuses_unknown_values():
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert resolve_compile(True, cuda) == "inductor"
    assert resolve_compile(True, cpu) is None  # accepted on the CPU, compiles nothing
    assert resolve_compile(False, cuda) is None and resolve_compile(False, cpu) is None
    assert resolve_compile("always", cpu) == "inductor"
    assert resolve_compile("aot_eager", cpu) == "aot_eager"
    with pytest.raises(ValueError, match="compile must be True, False, 'always'"):
        resolve_compile("fast", cpu)


def test_a_missing_toolchain_warns_in_one_line_and_runs_eagerly(monkeypatch):
    model = _Model().eval()
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2)
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(lingbot_map_compile.shutil, "which", lambda name: None)
    with pytest.warns(RuntimeWarning) as record:
        assert start(handle, torch.device("cpu"), None, "always") is None
    (warning,) = record
    message = str(warning.message)
    assert "\n" not in message and "runs eagerly" in message and "C++ compiler" in message
    revert_fvkv(model)


# -- the stand-in (no LingBot-Map needed)
def _stand_in_stream(model, frames: int = 7, compiled: CompiledBlocks | None = None) -> list[torch.Tensor]:
    """The stand-in's loop: the scale phase (2 frames) eager, then one frame per call, compiled if given."""
    torch.manual_seed(3)
    patches = torch.randn(1, frames, PATCHES, C)
    model.clean_kv_cache()
    with torch.no_grad():
        outs = [model(patches[:, :2], num_frame_for_scale=2, num_frame_per_block=2)]
        if compiled is not None:
            compiled.active = True
        for t in range(2, frames):
            outs.append(model(patches[:, t : t + 1], num_frame_for_scale=2))
        if compiled is not None:
            compiled.active = False
    return outs


def test_compiled_global_blocks_equal_eager_ones_on_the_stand_in():
    model = _Model().eval()
    apply_fvkv_to_lingbot_map(model, mid_capacity=2, policy="kcenter", special_capacity=2)
    eager = _stand_in_stream(model)
    handle = model._fvkv_lingbot_handle
    compiled = CompiledBlocks(handle, None, backend="aot_eager")
    got = _stand_in_stream(model, compiled=compiled)
    compiled.close()
    assert compiled.fallback is None
    for a, b in zip(got, eager):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    revert_fvkv(model)


def test_weights_cast_once_while_compiled_and_the_users_parameters_come_back_bit_for_bit():
    model = _Model().eval()
    before = _snapshot(model)
    apply_fvkv_to_lingbot_map(model, mid_capacity=2)
    handle = model._fvkv_lingbot_handle
    compiled = CompiledBlocks(handle, torch.bfloat16, backend="aot_eager")
    block = model.aggregator.global_blocks[0]
    # the Linear layers autocast would cast hold bf16 copies; the layer norms keep fp32 (autocast runs them so)
    assert block.attn.qkv.weight.dtype == torch.bfloat16 and block.mlp.bias.dtype == torch.bfloat16
    assert block.norm1.weight.dtype == torch.float32
    assert torch.equal(block.attn.qkv.weight.float(), before["aggregator.global_blocks.0.attn.qkv.weight"][2].to(
        torch.bfloat16).float())  # fmt: skip
    compiled.close()
    revert_fvkv(model)
    _assert_given_back(model, before)


# -- LingBot-Map's own code (skipped without it)
@pytest.fixture(scope="module")
def lingbot():
    from tests.test_lingbot_map import _import_lingbot

    _import_lingbot()  # skips this part when LingBot-Map does not import, saying why
    from tests import test_lingbot_map

    return test_lingbot_map


def _stream(model, images, compile_, **kwargs) -> list[dict]:
    from fvkv.integrations.lingbot_map import stream

    keys = ("pose_enc", "depth", "depth_conf")
    with torch.no_grad():
        return [
            {k: r[k].clone() for k in keys}
            for r in stream(
                model, images, compile=compile_, progress=False, mid_capacity=2, special_capacity=3, **kwargs
            )
        ]


@pytest.mark.parametrize("keyframe_interval", [1, 2])
@pytest.mark.parametrize("rope3d", [False, True], ids=["rope2d", "rope3d"])
def test_compiled_stream_equals_the_eager_one_in_fp32(lingbot, rope3d, keyframe_interval):
    from torch._dynamo.utils import counters

    torch.manual_seed(2)
    images = torch.rand(8, 3, 28, 42)
    model = lingbot._model(window=3, rope3d=rope3d)
    before = _snapshot(model)
    eager = _stream(model, images, False, keyframe_interval=keyframe_interval)
    breaks = sum(counters["graph_break"].values())
    got = _stream(model, images, "aot_eager", keyframe_interval=keyframe_interval)
    assert sum(counters["graph_break"].values()) == breaks  # every segment traced whole
    for i, (a, b) in enumerate(zip(got, eager)):
        for k in a:
            torch.testing.assert_close(a[k], b[k], atol=1e-5, rtol=0, msg=lambda m, i=i, k=k: f"frame {i} {k}: {m}")
    _assert_given_back(model, before)  # stream() patched, compiled and reverted: the user's model again


def test_compile_true_on_the_cpu_compiles_nothing(lingbot, monkeypatch):
    made = []
    real = lingbot_map_compile.CompiledBlocks

    def spy(*args, **kwargs):
        made.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(lingbot_map_compile, "CompiledBlocks", spy)
    torch.manual_seed(2)
    model = lingbot._model(window=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # nothing to say either
        _stream(model, torch.rand(4, 3, 28, 42), True)
    assert made == []
    with pytest.raises(ValueError, match="compile must be"):
        _stream(model, torch.rand(4, 3, 28, 42), "fast")
    assert getattr(model, "_fvkv_lingbot_handle", None) is None  # refused before anything was patched


def test_compiled_blocks_inside_the_replayed_step_equal_the_eager_stream(lingbot):
    """The CPU sibling of the GPU test: compiled segments (aot_eager) recorded into emulated CUDA graphs, every
    program replayed, against the eager uncompiled stream (3-D RoPE: the live positions stay outside)."""
    from fvkv.integrations.lingbot_map import streaming as lingbot_map_stream
    from tests._graph_emulation import EmulatedGraphs
    from tests.test_lingbot_map_graph import FRAMES, KEYS, _graph_model

    torch.manual_seed(2)
    images = torch.rand(FRAMES, 3, 28, 42)
    model = _graph_model(rope3d=True)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2, policy="kcenter", special_capacity=3)

    def run(graphs=None, compiled=None):
        args = (model, handle, images, KEYS, torch.device("cpu"), graphs is not None, False, None, 1, None, 1)
        with torch.no_grad():
            return [
                {k: r[k].clone() for k in KEYS}
                for r in lingbot_map_stream._run(*args, graphs=graphs, compiled=compiled)
            ]

    eager = run()
    graphs, compiled = EmulatedGraphs(), CompiledBlocks(handle, None, backend="aot_eager")
    replayed = run(graphs, compiled)
    compiled.close()
    assert compiled.fallback is None and compiled.modules == len(model.aggregator.frame_blocks)
    assert {phase for phase, _ in graphs.step.replays} == {"warmup", "filling", "steady"}
    for i, (got, want) in enumerate(zip(replayed, eager)):
        for k in KEYS:
            torch.testing.assert_close(got[k], want[k], atol=1e-5, rtol=0, msg=lambda m, i=i, k=k: f"{i} {k}: {m}")
    revert_fvkv(model)
