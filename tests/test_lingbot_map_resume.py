"""Resuming a LingBot-Map stream: ``handle.state_dict()`` / ``load_state_dict()`` on the adapter's stand-in model.

The stand-in (``tests/test_lingbot_map_adapter.py``) has LingBot-Map's attribute layout and no LingBot-Map code, so
this runs everywhere; ``tests/test_lingbot_map.py`` runs the same check through ``stream(..., resume=)`` on
LingBot-Map's own classes, camera head and 3-D RoPE included. A stream cut after the scale phase, its state saved
through ``torch.save`` and loaded into a fresh model, equals the uninterrupted stream bit for bit (fp32, CPU), with
the pool evicting and the special-token ring wrapping before and after the cut.
"""

from __future__ import annotations

import io

import pytest
import torch

from fvkv.integrations.lingbot_map import apply_fvkv_to_lingbot_map, revert_fvkv
from tests.test_lingbot_map_adapter import _Model

OPTIONS = dict(mid_capacity=2, policy="kcenter", special_capacity=2)
SCALE, FRAMES = 2, 12


@pytest.fixture
def patches():
    torch.manual_seed(1)
    return torch.randn(1, FRAMES, 5, 32)


def _saved(state: dict) -> dict:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


def _frames(model, handle, patches, first: int, last: int, keyframe_interval: int = 1) -> list[torch.Tensor]:
    """LingBot-Map's streaming loop over frames ``first .. last - 1`` (the scale phase when ``first`` is 0)."""
    outs = []
    with torch.no_grad():
        if first == 0:
            outs.append(model(patches[:, :SCALE], SCALE, SCALE))
            first = SCALE
        for i in range(first, last):
            skip = (i - SCALE) % keyframe_interval != 0
            model._set_skip_append(skip)
            outs.append(model(patches[:, i : i + 1], SCALE, 1))
            model._set_skip_append(False)
    handle.end_frame()  # the loop closes a frame lazily, at the next one: close the last
    return outs


def _patched(**options):
    model = _Model(window=3).eval()
    return model, apply_fvkv_to_lingbot_map(model, **(options or OPTIONS))


@pytest.mark.parametrize("cut, keyframe_interval", [(3, 1), (8, 1), (7, 2)])
def test_a_resumed_lingbot_stream_equals_the_uninterrupted_one_bit_for_bit(patches, cut, keyframe_interval):
    model, handle = _patched()
    model.clean_kv_cache()
    whole = torch.cat(_frames(model, handle, patches, 0, FRAMES, keyframe_interval), dim=1)
    ring_wrapped = handle.tiers.ring_count > handle.tiers.R

    model_a, handle_a = _patched()
    model_a.clean_kv_cache()
    head = _frames(model_a, handle_a, patches, 0, cut, keyframe_interval)
    state = _saved(handle_a.state_dict())
    assert state["frames"] == cut and state["stored"] <= cut

    model_b, handle_b = _patched()
    model_b.clean_kv_cache()
    handle_b.load_state_dict(state)
    tail = _frames(model_b, handle_b, patches, cut, FRAMES, keyframe_interval)
    assert torch.equal(torch.cat(head + tail, dim=1), whole)
    assert handle_b.stored == handle.stored and handle_b.frames_run == FRAMES
    assert handle_b.tiers.ring_count == handle.tiers.ring_count and ring_wrapped
    for layer in range(handle.num_layers):
        assert torch.equal(handle_b.cache.frame_ids(layer), handle.cache.frame_ids(layer))
    assert torch.equal(handle_b.tiers.side_k, handle.tiers.side_k)


def _started(patches, frames=6):
    model, handle = _patched()
    model.clean_kv_cache()
    _frames(model, handle, patches, 0, frames)
    return model, handle


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda s: s.update(format="x"), "not a fvkv.lingbot_map.handle handle state"),
        (lambda s: s.update(model="0" * 16), "another model"),
        (lambda s: s["retention"].update(policy="fifo"), "other retention options"),
        (
            lambda s: s["options"].update(special_capacity=5),
            r"other LingBot-Map options \(differs in \['special_capacity'\]",
        ),
        (lambda s: s["tiers"]["side_k"].fill_(float("nan")), r"state\['tiers'\]\['side_k'\] holds NaN"),
        (lambda s: s["tiers"].update(fixed_count=9), r"state\['tiers'\]\['fixed_count'\]"),
        (lambda s: s["tiers"]["ring_next"].fill_(7), "ring positions"),
        (lambda s: s["cache"]["v_pool"].fill_(float("inf")), "NaN or inf"),
        (lambda s: s.update(frames=1), r"state\['frames'\] \(1\) counts fewer"),
        (lambda s: s["host"].update(frame_idx=3), "has no camera_head.frame_idx"),
    ],
)
def test_a_bad_lingbot_state_is_refused_and_leaves_the_handle_as_it_was(patches, edit, match):
    model, handle = _started(patches)
    before = _saved(handle.state_dict())
    cache, tiers = handle.cache, handle.tiers
    _, other = _started(patches, frames=8)
    bad = other.state_dict()
    edit(bad)
    with pytest.raises((ValueError, TypeError), match=match):
        handle.load_state_dict(bad)
    assert handle.cache is cache and handle.tiers is tiers
    after = handle.state_dict()
    assert (after["stored"], after["frames"]) == (before["stored"], before["frames"])
    assert torch.equal(after["tiers"]["side_k"], before["tiers"]["side_k"])
    assert all(
        torch.equal(v, after["cache"][k]) if isinstance(v, torch.Tensor) else v == after["cache"][k]
        for k, v in before["cache"].items()
    )
    revert_fvkv(model)


def test_lingbot_state_dict_is_refused_inside_an_open_frame_and_a_fresh_state_resets(patches):
    model, handle = _patched()
    fresh = handle.state_dict()
    assert fresh["cache"] is None and fresh["frames"] == 0
    model.clean_kv_cache()
    with torch.no_grad():
        model(patches[:, :SCALE], SCALE, SCALE)
        model(patches[:, SCALE : SCALE + 1], SCALE, 1)  # left open: the loop closes it at the next frame
    assert handle.frame_open
    with pytest.raises(RuntimeError, match="inside an open frame"):
        handle.state_dict()
    handle.end_frame()
    handle.load_state_dict(fresh)
    assert handle.stored == 0 and handle.frames_run == 0
