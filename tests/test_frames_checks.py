"""What a frames source must be (integrations/frames.py): bad frames and read options are refused, by name."""

from __future__ import annotations

import pytest
import torch

from fvkv.integrations.frames import count_frames, iter_frames
from fvkv.integrations.streamvggt import patched_handle, stream
from tests.fake_streamvggt import FakeStreamVGGT


def _frames(n=3):
    return torch.rand(n, 3, 28, 42, generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize(
    ("frames", "error", "match"),
    [
        ((_frames() * 255).to(torch.uint8), TypeError, r"frames\[0\] must be RGB .* got torch.uint8 \(divide"),
        (_frames().int(), TypeError, r"frames\[0\] must be RGB .* got torch.int32"),
        (_frames() * 255, ValueError, r"frames\[0\] .* got values in \[0\.0\d+, 254\.9.*\(0-255 values\?"),
        (_frames() - 5, ValueError, r"frames\[0\] must be RGB in \[0, 1\]"),
        ([_frames()[0], _frames()[1].fill_(float("nan"))], ValueError, r"frames\[1\] must be RGB in \[0, 1\]"),
        (torch.rand(0, 3, 28, 42), ValueError, r"frames holds no frame: a tensor of shape \[0, 3, 28, 42\]"),
        ([], ValueError, "frames holds no frame: a list"),
        (None, TypeError, "frames must be a .* got a NoneType"),
        (torch.rand(3, 28, 42), TypeError, "frames must be a"),
        ([torch.rand(3, 28, 42), torch.rand(4, 28, 42)], ValueError, r"frames\[1\] must have shape \[3, H, W\]"),
    ],
)
def test_bad_frames_are_refused_by_name(frames, error, match):
    with pytest.raises(error, match=match):
        list(iter_frames(frames))


def test_a_resize_overshoot_and_float64_frames_are_read_as_before():
    # A bicubic resize by the caller overshoots [0, 1] a little: not another convention, so not refused.
    big = torch.rand(1, 3, 480, 640, generator=torch.Generator().manual_seed(0))
    resized = torch.nn.functional.interpolate(big, size=(392, 518), mode="bicubic")[0]
    assert resized.min() < 0 and resized.max() > 1
    assert torch.equal(next(iter_frames([resized])), resized)
    [frame] = list(iter_frames(_frames(1).double()))
    assert frame.dtype == torch.float32 and torch.equal(frame, _frames(1)[0].double().float())


def test_a_used_up_iterator_holds_no_frame_and_many_sources_may_be_empty():
    source = iter(list(_frames(2)))
    assert len(list(iter_frames(source))) == 2
    with pytest.raises(ValueError, match="frames holds no frame"):
        list(iter_frames(source))
    assert list(iter_frames([], empty_ok=True)) == []


@pytest.mark.parametrize(
    ("options", "error", "match"),
    [
        ({"stride": 0}, ValueError, "stride must be >= 1, got 0"),
        ({"stride": True}, TypeError, "stride must be an int >= 1, got True"),
        ({"stride": 1.5}, TypeError, "stride must be an int"),
        ({"max_frames": 0}, ValueError, "max_frames must be >= 1, got 0"),
        ({"max_frames": -1}, ValueError, "max_frames must be >= 1"),
        ({"max_frames": "2"}, TypeError, "max_frames must be an int"),
        ({"max_frames": 2.0}, TypeError, "max_frames must be an int"),
    ],
)
def test_read_options_are_checked_before_any_read(options, error, match):
    with pytest.raises(error, match=match):
        next(iter_frames(_frames(), **options))
    with pytest.raises(error, match=match):
        count_frames(_frames(), **options)


def test_stream_refuses_bad_frames_and_leaves_the_model_unpatched():
    torch.manual_seed(0)
    model = FakeStreamVGGT().eval()
    with pytest.raises(TypeError, match=r"frames\[0\] .* torch.uint8"):
        list(stream(model, (_frames() * 255).to(torch.uint8), outputs=("pose_enc",), progress=False))
    assert patched_handle(model) is None
    with pytest.raises(ValueError, match="max_frames must be >= 1"):
        list(stream(model, _frames(), max_frames=0, outputs=("pose_enc",), progress=False))
    assert patched_handle(model) is None


def test_outputs_must_be_a_collection_of_names():
    torch.manual_seed(0)
    model = FakeStreamVGGT().eval()
    for bad in ("depth", None):
        with pytest.raises(TypeError, match="outputs must be a tuple of names"):
            next(stream(model, _frames(), outputs=bad, progress=False))
    with pytest.raises(ValueError, match="device='nope' is not a device"):
        next(stream(model, _frames(), device="nope", outputs=("pose_enc",), progress=False))
    assert patched_handle(model) is None


def test_numpy_integers_are_read_options_too():
    import numpy as np

    assert len(list(iter_frames(_frames(5), stride=np.int64(2), max_frames=np.int32(2)))) == 2
