"""The adapter-handle base both host-model adapters share: patch records, revert, the context manager (CPU, stand-ins).

Each case runs on the StreamVGGT stand-in (``tests/fake_streamvggt.py``) and on the LingBot-Map one
(``tests/test_lingbot_map_adapter.py``), through each adapter's public functions.
"""

from __future__ import annotations

import pytest
import torch

import fvkv.integrations.lingbot_map as lingbot
import fvkv.integrations.streamvggt as streamvggt
from fvkv.integrations._adapter import AdapterHandle
from tests.fake_streamvggt import FakeStreamVGGT
from tests.test_lingbot_map_adapter import _Model as LingBotStandIn


def _streamvggt():
    torch.manual_seed(0)
    return FakeStreamVGGT().eval()


def _lingbot():
    return LingBotStandIn().eval()


# (adapter module, its context manager, a stand-in model's constructor)
ADAPTERS = {
    "streamvggt": (streamvggt, streamvggt.fvkv_streamvggt, streamvggt.apply_fvkv_to_streamvggt, _streamvggt),
    "lingbot_map": (lingbot, lingbot.fvkv_lingbot_map, lingbot.apply_fvkv_to_lingbot_map, _lingbot),
}


def _instance_attributes(model) -> dict:
    return {id(m): dict(vars(m)) for m in model.modules()}


def _assert_as_before(model, before: dict) -> None:
    for m in model.modules():
        assert set(vars(m)) == set(before[id(m)])
        for name, value in before[id(m)].items():
            assert vars(m)[name] is value, name


@pytest.mark.parametrize("name", sorted(ADAPTERS))
def test_the_handle_is_an_adapter_handle_and_revert_takes_every_patch_back(name):
    adapter, _, apply, make = ADAPTERS[name]
    model = make()
    before = _instance_attributes(model)
    handle = apply(model, mid_capacity=2)
    assert isinstance(handle, AdapterHandle)
    assert adapter.patched_handle(model) is handle and type(handle).of(model) is handle
    assert getattr(model, type(handle).MARK) is handle
    adapter.revert_fvkv(model)
    assert adapter.patched_handle(model) is None
    _assert_as_before(model, before)
    adapter.revert_fvkv(model)  # a no-op when unpatched
    _assert_as_before(model, before)


@pytest.mark.parametrize("name", sorted(ADAPTERS))
def test_the_context_manager_patches_for_the_block_only(name):
    adapter, patched, _, make = ADAPTERS[name]
    model = make()
    before = _instance_attributes(model)
    with patched(model, mid_capacity=2) as handle:
        assert adapter.patched_handle(model) is handle
        assert handle.retention.mid_capacity == 2
    assert adapter.patched_handle(model) is None
    _assert_as_before(model, before)
    with pytest.raises(KeyError), patched(model, mid_capacity=2):
        raise KeyError("inside the block")
    assert adapter.patched_handle(model) is None
    _assert_as_before(model, before)


@pytest.mark.parametrize("name", sorted(ADAPTERS))
def test_the_context_manager_leaves_a_model_patched_before_patched(name):
    adapter, patched, apply, make = ADAPTERS[name]
    model = make()
    handle = apply(model, mid_capacity=2)
    with patched(model, mid_capacity=2) as inner:
        assert inner is handle
    assert adapter.patched_handle(model) is handle  # the block reverts only what it patched
    with pytest.raises(ValueError, match="already patched"), patched(model, mid_capacity=3):
        pass
    assert adapter.patched_handle(model) is handle and handle.retention.mid_capacity == 2
    adapter.revert_fvkv(model)


@pytest.mark.parametrize("name", sorted(ADAPTERS))
def test_patching_again_with_other_options_names_both_and_changes_nothing(name):
    adapter, _, apply, make = ADAPTERS[name]
    model = make()
    handle = apply(model, mid_capacity=2)
    attributes = _instance_attributes(model)
    with pytest.raises(ValueError, match=r"already patched with .*mid_capacity=2.*patching it with .*mid_capacity=3"):
        apply(model, mid_capacity=3)
    assert adapter.patched_handle(model) is handle
    _assert_as_before(model, attributes)
    adapter.revert_fvkv(model)


def test_unpatch_method_undoes_one_patch_and_revert_the_rest():
    model = _streamvggt()
    head = model.camera_head
    marker = object()
    head.custom = marker
    handle = streamvggt.apply_fvkv_to_streamvggt(model, mid_capacity=2)
    handle.patch_method(head, "custom", lambda self: "patched")
    handle.patch_method(head, "other", lambda self: "other")
    assert head.custom() == "patched" and head.other() == "other"
    handle.unpatch_method(head, "custom")
    assert head.custom is marker and head.other() == "other"
    handle.unpatch_method(head, "custom")  # a no-op once undone
    streamvggt.revert_fvkv(model)
    assert head.custom is marker and "other" not in vars(head)
