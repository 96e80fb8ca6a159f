"""What stream() and stream_many() do around their frames: options resolved once per call, the patch for the run."""

from __future__ import annotations

import pytest
import torch

import fvkv.integrations._adapter as adapter_base
from fvkv import RetentionOptions
from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, patched_handle, revert_fvkv, stream, stream_many
from tests.fake_streamvggt import FakeStreamVGGT

H_IMG, W_IMG = 28, 42


def _model():
    torch.manual_seed(0)
    return FakeStreamVGGT().eval()


def _frames(n, seed=1):
    return torch.rand(n, 3, H_IMG, W_IMG, generator=torch.Generator().manual_seed(seed))


@pytest.fixture
def resolutions(monkeypatch):
    """The options each resolution of adapter options was asked for, in call order."""
    calls = []
    real = adapter_base.resolve_retention

    def counted(retention, **overrides):
        calls.append((retention, overrides))
        return real(retention, **overrides)

    monkeypatch.setattr(adapter_base, "resolve_retention", counted)
    return calls


def test_stream_resolves_its_options_once(resolutions):
    model = _model()
    out = list(stream(model, _frames(3), progress=False, outputs=("pose_enc",), mid_capacity=2))
    assert len(out) == 3
    assert resolutions == [(None, {"mid_capacity": 2})]
    assert patched_handle(model) is None  # patched for the run, reverted after it


def test_stream_many_resolves_its_options_once_at_the_call(resolutions):
    model = _model()
    runs = stream_many(model, [_frames(2), _frames(3, seed=2)], lanes=2, progress=False, outputs=("pose_enc",),
                       mid_capacity=2)  # fmt: skip
    assert len(resolutions) == 1  # at the call, before the first step
    assert len(list(runs)) == 5
    assert resolutions == [(None, {"mid_capacity": 2})]
    assert patched_handle(model) is None


def test_an_unbounded_stream_resolves_once_then_takes_the_length(resolutions):
    model = _model()
    seen = []
    for _ in stream(model, _frames(4), progress=False, outputs=("pose_enc",), retention=RetentionOptions.unbounded()):
        seen.append(patched_handle(model).retention.mid_capacity)
    assert len(resolutions) == 1
    assert seen == [4] * 4 and patched_handle(model) is None


def test_a_run_on_a_model_patched_before_keeps_its_patch_and_resolves_nothing(resolutions):
    model = _model()
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2)
    resolutions.clear()
    list(stream(model, _frames(2), progress=False, outputs=("pose_enc",)))
    list(stream_many(model, [_frames(2)], lanes=1, progress=False, outputs=("pose_enc",)))
    assert resolutions == [] and patched_handle(model) is handle
    revert_fvkv(model)


def test_stream_many_refuses_bad_options_at_the_call_and_patches_nothing():
    model = _model()
    with pytest.raises(ValueError, match="num_heads"):
        stream_many(model, [_frames(2)], lanes=1, num_heads=4)
    with pytest.raises(ValueError, match="stream_many needs a frame-level policy"):
        stream_many(model, [_frames(2)], lanes=1, mid_capacity=2, policy="token_diversity")
    assert patched_handle(model) is None
