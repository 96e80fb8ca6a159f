"""Reading a host model's weights (integrations/_checkpoint.py): bad files and other models' weights are refused."""

from __future__ import annotations

import pytest
import torch

from fvkv.integrations._checkpoint import load_weights, read_state_dict


def _model() -> torch.nn.Module:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))


def test_a_file_that_is_no_checkpoint_is_named(tmp_path):
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"garbage checkpoint")
    for weights_only in (True, False):
        with pytest.raises(ValueError, match=r"checkpoint .*bad\.pth cannot be read as a torch checkpoint"):
            read_state_dict(bad, weights_only=weights_only)
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        read_state_dict(tmp_path / "none.pth", weights_only=True)
    listed = tmp_path / "list.pth"
    torch.save([1, 2], listed)
    with pytest.raises(ValueError, match="holds no state dict"):
        read_state_dict(listed, weights_only=True)


def test_a_wrapped_state_dict_is_unwrapped(tmp_path):
    state = _model().state_dict()
    path = tmp_path / "wrapped.pth"
    torch.save({"model": state, "epoch": 3}, path)
    got = read_state_dict(path, weights_only=True)
    assert got.keys() == state.keys() and all(torch.equal(got[k], state[k]) for k in state)


def test_another_models_weights_are_refused_and_the_model_keeps_its_own():
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(ValueError, match="shares no weight name with Sequential"):
        load_weights(model, {"foo": torch.zeros(1)}, "other.pth", strict=False)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in before.items())
    with pytest.raises(ValueError, match="shares no weight name with Sequential"):  # strict too: the short line
        load_weights(model, {"foo": torch.zeros(1)}, "other.pth", strict=True)


def test_keys_that_differ_in_part_are_loaded_with_a_warning():
    model, source = _model(), _model()
    with torch.no_grad():
        source[0].weight.fill_(0.5)
    partial = {"0.weight": source[0].weight.clone(), "extra": torch.zeros(1)}
    with pytest.warns(UserWarning, match=r"3 weight\(s\) of Sequential missing .* 1 unexpected"):
        load_weights(model, partial, "partial.pth", strict=False)
    assert torch.equal(model[0].weight, partial["0.weight"])
