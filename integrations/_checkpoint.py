"""Reading a host model's weights: a file that is not a checkpoint, or a checkpoint of another model, is an error.

Both adapters' loaders (``load_streamvggt``, ``load_lingbot_map``) read through :func:`read_state_dict` and
load through :func:`load_weights`, so a corrupt file or an unrelated state dict is refused with its path and
what is wrong, instead of a pickle traceback or a model left silently at random weights.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

#: How a ``torch.save`` file starts: a zip archive (the format since torch 1.6) or a pickle (the legacy format).
_TORCH_MAGIC = (b"PK\x03\x04", b"\x80")


def _not_a_checkpoint(path: Path, head: bytes) -> str | None:
    """Why ``path`` (its first bytes ``head``) is not a ``torch.save`` file, or None when it may be one."""
    if head.startswith(_TORCH_MAGIC):
        return None
    if len(head) >= 10 and head[8:10] == b'{"':  # an 8-byte header length, then JSON: safetensors
        return "a safetensors file; fvkv reads torch.save checkpoints (.pth, .pt)"
    if not head:
        return "an empty file"
    return f"not a torch.save file (those start with a zip or pickle header; this one starts with {head[:8]!r})"


def read_state_dict(checkpoint, *, weights_only: bool, mmap: bool = False) -> dict:
    """The state dict in ``checkpoint`` (a ``torch.save`` file; a ``{"model": state}`` wrapper is unwrapped).

    ``mmap=True`` maps the tensors instead of reading them (for a check of names and shapes; a legacy-format
    file, which cannot be mapped, is read).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file when it cannot be read
    as a torch checkpoint or holds no state dict.
    """
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    with path.open("rb") as f:
        head = f.read(16)
    why = _not_a_checkpoint(path, head)
    if why is not None:
        raise ValueError(f"checkpoint {path} cannot be read as a torch checkpoint: {why}")
    try:
        try:
            state = torch.load(path, map_location="cpu", weights_only=weights_only, mmap=mmap and head[:2] == b"PK")
        except RuntimeError:
            if not mmap:
                raise
            state = torch.load(path, map_location="cpu", weights_only=weights_only)
    except Exception as err:  # torch.load raises pickle, zip, EOF and runtime errors alike for a bad file
        text = re.sub(r"\x1b\[[0-9;]*m", "", str(err)).strip()  # torch colours parts of its message
        first = (text.splitlines() or [""])[0]
        first = f"{type(err).__name__}: {first}" if first else type(err).__name__
        raise ValueError(f"checkpoint {path} cannot be read as a torch checkpoint ({first[:200]})") from err
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise ValueError(f"checkpoint {path} holds no state dict (got {type(state).__name__})")
    return state


@contextmanager
def meta_weights() -> Iterator[None]:
    """Modules built inside the block get their parameters and buffers on the meta device: a model's names and
    shapes without its memory or its initialisation (StreamVGGT's full size: seconds instead of a minute on a
    CPU). ``torch.device("meta")`` cannot be used for that: the host models read values (``.item()``) while
    they are built."""
    module = torch.nn.Module
    register_parameter, register_buffer = module.register_parameter, module.register_buffer

    def parameter(self, name, param):
        register_parameter(self, name, param)
        if param is not None:
            self._parameters[name] = torch.nn.Parameter(param.to("meta"), requires_grad=param.requires_grad)

    def buffer(self, name, tensor, persistent=True):
        register_buffer(self, name, tensor, persistent)
        if tensor is not None:
            self._buffers[name] = tensor.to("meta")

    module.register_parameter, module.register_buffer = parameter, buffer
    try:
        yield
    finally:
        module.register_parameter, module.register_buffer = register_parameter, register_buffer


def check_state_dict(model: torch.nn.Module, state: dict, checkpoint, *, strict: bool) -> None:
    """Raise ``ValueError`` naming ``checkpoint`` when ``state`` is not a state dict of ``model``, in one short line.

    A state dict that shares no name with the model is another model's; with ``strict``, any missing or
    unexpected name, or a shape that differs, is counted and a few are named (never the whole list: a
    checkpoint holds thousands of names). ``model`` may be built under :func:`meta_weights`.
    """
    own = model.state_dict()
    what = type(model).__name__
    if own and not own.keys() & state.keys():
        raise ValueError(
            f"checkpoint {checkpoint} shares no weight name with {what} (e.g. it holds "
            f"{sorted(state)[:3]}, the model expects {sorted(own)[:3]}): the weights of another model?"
        )
    if not strict:
        return
    missing = sorted(own.keys() - state.keys())
    unexpected = sorted(state.keys() - own.keys())
    shapes = sorted(
        k
        for k in own.keys() & state.keys()
        if isinstance(state[k], torch.Tensor) and tuple(state[k].shape) != tuple(own[k].shape)
    )
    if not (missing or unexpected or shapes):
        return
    parts = []
    if missing:
        parts.append(f"{len(missing)} of the model's {len(own)} weights missing (e.g. {missing[:3]})")
    if unexpected:
        parts.append(f"{len(unexpected)} unknown to it (e.g. {unexpected[:3]})")
    if shapes:
        k = shapes[0]
        parts.append(
            f"{len(shapes)} of another shape (e.g. {k}: {list(state[k].shape)} in the checkpoint, "
            f"{list(own[k].shape)} in the model)"
        )
    raise ValueError(f"checkpoint {checkpoint} is not a {what} checkpoint: " + "; ".join(parts))


def load_weights(model: torch.nn.Module, state: dict, checkpoint, *, strict: bool) -> None:
    """Load ``state`` into ``model``.

    ``strict``: every key must match (``load_state_dict``'s own check). Otherwise keys may differ, as between a
    released checkpoint and the code that reads it, and the differences are a warning, but a state dict that
    shares no key with the model (another model's weights) raises ``ValueError`` naming ``checkpoint``. Either way
    the error is one short line (:func:`check_state_dict`), not ``load_state_dict``'s list of every name.
    """
    check_state_dict(model, state, checkpoint, strict=strict)  # a short message, before load_state_dict's list
    if strict:
        model.load_state_dict(state, strict=True)
        return
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        warnings.warn(
            f"checkpoint {checkpoint}: {len(missing)} weight(s) of {type(model).__name__} missing "
            f"(e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]})",
            stacklevel=3,
        )
