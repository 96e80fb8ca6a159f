"""A failing source of ``stream_many`` ends its own lane only, and ``SourcesFailed`` names it and the frame at the end.

Runs on the CPU with the protocol-faithful test model (no StreamVGGT needed).
"""

from __future__ import annotations

import pytest
import torch

from fvkv.integrations.streamvggt import patched_handle, stream, stream_many
from fvkv.integrations.streamvggt.lanes import SourceError, SourcesFailed
from tests.fake_streamvggt import FakeStreamVGGT

H_IMG, W_IMG = 28, 42
OUTPUTS = ("pose_enc", "depth")
TOL = dict(rtol=1e-5, atol=1e-5)


def _model():
    torch.manual_seed(0)
    return FakeStreamVGGT().eval()


def _source(n, seed):
    return torch.rand(n, 3, H_IMG, W_IMG, generator=torch.Generator().manual_seed(1000 + seed))


def _unplugged(frames, after):
    """A camera that gives ``after`` frames, then raises (unplugged)."""
    for i, frame in enumerate(frames):
        if i == after:
            raise OSError("camera unplugged")
        yield frame


def _run(model, sources, lanes):
    got = {i: [] for i in range(len(sources))}
    with pytest.raises(SourcesFailed) as info:
        for index, frame, out in stream_many(
            model, sources, lanes=lanes, outputs=OUTPUTS, progress=False, mid_capacity=2
        ):
            assert frame == len(got[index])
            got[index].append(out)
    return got, info.value


def _assert_solo(model, frames, got):
    solo = list(stream(model, frames, outputs=OUTPUTS, progress=False, mid_capacity=2))
    assert len(solo) == len(got)
    for a, b in zip(solo, got):
        for key in OUTPUTS:
            torch.testing.assert_close(b[key], a[key], **TOL)


@pytest.mark.parametrize("lanes", [1, 2])
def test_a_source_that_raises_ends_only_its_lane(lanes):
    model = _model()
    a, b, c = _source(5, 0), _source(6, 1), _source(3, 2)
    got, failed = _run(model, [a, _unplugged(b, after=2), c], lanes)
    assert list(failed.errors) == [1]
    error = failed.errors[1]
    assert isinstance(error, SourceError) and (error.source, error.frame) == (1, 2)
    assert isinstance(error.__cause__, OSError)
    assert "frame 2 of sources[1]: camera unplugged" in str(failed)
    assert len(got[1]) == 2  # its frames before the failure were yielded
    _assert_solo(model, a, got[0])
    _assert_solo(model, c, got[2])  # the queued source took the freed lane and ran to its end
    assert patched_handle(model) is None


def test_a_frame_of_0_255_values_names_the_source_and_the_frame():
    model = _model()
    bad = _source(4, 1)
    bad[1] *= 255
    got, failed = _run(model, [_source(4, 0), bad], 2)
    assert list(failed.errors) == [1] and failed.errors[1].frame == 1
    assert "frame 1 of sources[1]" in str(failed) and "0-255" in str(failed)
    assert len(got[0]) == 4 and len(got[1]) == 1


def test_a_missing_folder_among_the_sources_fails_alone(tmp_path):
    model = _model()
    got, failed = _run(model, [_source(3, 0), tmp_path / "nowhere"], 2)
    assert list(failed.errors) == [1] and failed.errors[1].frame == 0
    assert "nowhere" in str(failed) and len(got[0]) == 3


@pytest.mark.parametrize(("option", "value"), [("stride", 0), ("max_frames", 0), ("stride", 1.5)])
def test_stride_and_max_frames_are_checked_at_the_call(option, value):
    model = _model()
    with pytest.raises((ValueError, TypeError), match=option):
        stream_many(model, [_source(2, 0)], lanes=2, **{option: value})  # no next(): the call itself raises
    assert patched_handle(model) is None
