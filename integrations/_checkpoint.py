"""Reading a host model's weights: a file that is not a checkpoint, or a checkpoint of another model, is an error.

Both adapters' loaders (``load_streamvggt``, ``load_lingbot_map``) read through :func:`read_state_dict` and
load through :func:`load_weights`, so a corrupt file or an unrelated state dict is refused with its path and
what is wrong, instead of a pickle traceback or a model left silently at random weights.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import torch


def read_state_dict(checkpoint, *, weights_only: bool) -> dict:
    """The state dict in ``checkpoint`` (a ``torch.save`` file; a ``{"model": state}`` wrapper is unwrapped).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file when it cannot be read
    as a torch checkpoint or holds no state dict.
    """
    path = Path(checkpoint)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=weights_only)
    except Exception as err:  # torch.load raises pickle, zip, EOF and runtime errors alike for a bad file
        text = re.sub(r"\x1b\[[0-9;]*m", "", str(err)).strip()  # torch colours parts of its message
        first = (text.splitlines() or [type(err).__name__])[0]
        raise ValueError(f"checkpoint {path} cannot be read as a torch checkpoint: {first}") from err
    if isinstance(state, dict) and isinstance(state.get("model"), dict):
        state = state["model"]
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise ValueError(f"checkpoint {path} holds no state dict (got {type(state).__name__})")
    return state


def load_weights(model: torch.nn.Module, state: dict, checkpoint, *, strict: bool) -> None:
    """Load ``state`` into ``model``.

    ``strict``: every key must match (``load_state_dict``'s own check). Otherwise keys may differ, as between a
    released checkpoint and the code that reads it, and the differences are a warning, but a state dict that
    shares no key with the model (another model's weights) raises ``ValueError`` naming ``checkpoint``.
    """
    if strict:
        model.load_state_dict(state, strict=True)
        return
    own = model.state_dict().keys()
    if own and not own & state.keys():
        raise ValueError(
            f"checkpoint {checkpoint} shares no weight name with {type(model).__name__} (e.g. it holds "
            f"{sorted(state)[:3]}, the model expects {sorted(own)[:3]}): the weights of another model?"
        )
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        warnings.warn(
            f"checkpoint {checkpoint}: {len(missing)} weight(s) of {type(model).__name__} missing "
            f"(e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]})",
            stacklevel=3,
        )
