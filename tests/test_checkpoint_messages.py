"""A checkpoint that is no torch checkpoint, or another model's, is refused in one short line naming what is wrong."""

from __future__ import annotations

import pytest
import torch

from fvkv.integrations._checkpoint import check_state_dict, load_weights, meta_weights, read_state_dict


def _model() -> torch.nn.Module:
    return torch.nn.Sequential(*(torch.nn.Linear(8, 8) for _ in range(400)))


def test_a_strict_load_of_a_near_miss_names_counts_not_every_key():
    model = _model()
    state = {f"x{k}": v for k, v in model.state_dict().items()}  # another model: no name in common
    state["0.weight"] = torch.zeros(8, 8)
    with pytest.raises(ValueError) as info:
        load_weights(model, state, "other.pth", strict=True)
    text = str(info.value)
    assert len(text) < 600 and "\n" not in text, len(text)
    assert "is not a Sequential checkpoint" in text and "799 of the model's 800 weights missing" in text
    assert "800 unknown to it" in text


def test_a_shape_that_differs_is_named_with_both_shapes():
    model = _model()
    state = dict(model.state_dict())
    state["3.weight"] = torch.zeros(4, 8)
    with pytest.raises(ValueError, match=r"1 of another shape \(e.g. 3.weight: \[4, 8\] in the checkpoint, \[8, 8\]"):
        check_state_dict(model, state, "c.pth", strict=True)


def test_a_text_file_says_it_is_no_torch_file(tmp_path):
    text = tmp_path / "notes.pth"
    text.write_text("hello world\n")
    with pytest.raises(ValueError, match=r"not a torch.save file .*starts with b'hello wo'") as info:
        read_state_dict(text, weights_only=True)
    assert ": 101" not in str(info.value)
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="an empty file"):
        read_state_dict(empty, weights_only=True)
    safetensors = tmp_path / "model.safetensors"
    safetensors.write_bytes((20).to_bytes(8, "little") + b'{"a": {}}' + b" " * 11)
    with pytest.raises(ValueError, match="a safetensors file"):
        read_state_dict(safetensors, weights_only=True)


def test_mmap_reads_names_and_shapes_of_a_zip_and_a_legacy_file(tmp_path):
    state = {"w": torch.arange(6.0).reshape(2, 3)}
    torch.save(state, tmp_path / "zip.pth")
    torch.save(state, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    for name in ("zip.pth", "legacy.pth"):
        got = read_state_dict(tmp_path / name, weights_only=True, mmap=True)
        assert torch.equal(got["w"], state["w"])


def test_meta_weights_build_names_and_shapes_without_memory():
    with meta_weights():
        model = torch.nn.Sequential(torch.nn.Linear(1000, 1000), torch.nn.BatchNorm1d(1000))
    state = model.state_dict()
    assert {v.device.type for v in state.values()} == {"meta"}
    assert tuple(state["0.weight"].shape) == (1000, 1000) and "1.running_mean" in state
    assert torch.nn.Linear(2, 2).weight.device.type == "cpu"  # the patch ends with the block
