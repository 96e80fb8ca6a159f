"""fvkv for LingBot-Map: patch an installed ``GCTStream``, stream frames through it with bounded memory.

Public names (imported as ``fvkv.integrations.lingbot_map``):

- :func:`apply_fvkv_to_lingbot_map`, :func:`revert_fvkv`, :func:`fvkv_lingbot_map` (context manager),
  :func:`patched_handle`, :class:`LingBotMapHandle`
  — see :mod:`fvkv.integrations.lingbot_map.patch`; :class:`LingBotOptions` — see
  :mod:`fvkv.integrations.lingbot_map.options`;
- :func:`stream` and :data:`DEFAULT_OUTPUTS` — see :mod:`fvkv.integrations.lingbot_map.streaming`;
- :func:`load_lingbot_map`: build a ``GCTStream`` from the installed ``lingbot_map`` package.

LingBot-Map's scale frames become fvkv's fixed tier, its FIFO window of patch tokens fvkv's frame selection
in a static pool, and its ever-growing special tokens a bounded ring. ``docs/lingbot-map.md`` describes the
host's cache protocol. LingBot-Map (Apache-2.0) is never part of fvkv; it is imported inside functions only.
"""

from __future__ import annotations

from pathlib import Path

import torch

from fvkv.integrations._checkpoint import load_weights, read_state_dict
from fvkv.integrations.lingbot_map.options import LingBotOptions
from fvkv.integrations.lingbot_map.patch import (
    LingBotMapHandle,
    apply_fvkv_to_lingbot_map,
    fvkv_lingbot_map,
    patched_handle,
    revert_fvkv,
)
from fvkv.integrations.lingbot_map.streaming import DEFAULT_OUTPUTS, stream


def load_lingbot_map(checkpoint: str | Path | None = None, device: str | torch.device = "cuda", **model_kwargs):
    """Build LingBot-Map's ``GCTStream`` from the installed ``lingbot_map`` package, optionally load weights.

    Parameters
    ----------
    checkpoint : path or None
        A ``torch.save``'d state dict (optionally under ``"model"``); None keeps random weights. Keys may differ
        from the model's (a warning), but a file that is no checkpoint, or shares no weight name with
        ``GCTStream``, raises ``ValueError``.
    device : str or torch.device
    **model_kwargs
        ``GCTStream`` constructor arguments (``use_sdpa``, ``enable_3d_rope``, ``kv_cache_sliding_window``, ...).

    Returns
    -------
    GCTStream, in eval mode on ``device``.
    """
    try:
        from lingbot_map.models.gct_stream import GCTStream
    except ImportError as err:
        raise ImportError(
            "LingBot-Map is not installed: pip-install github.com/Robbyant/lingbot-map (it needs huggingface_hub, "
            "einops, safetensors); fvkv does not ship it"
        ) from err
    model = GCTStream(**model_kwargs)
    if checkpoint is not None:
        # Not strict, as LingBot-Map's own demo loads its release (differences are a warning); another model's
        # weights, sharing no name, are refused. Its checkpoints may hold non-tensor objects: weights_only=False.
        load_weights(model, read_state_dict(checkpoint, weights_only=False), checkpoint, strict=False)
    return model.to(device).eval()


__all__ = [
    "LingBotMapHandle",
    "LingBotOptions",
    "apply_fvkv_to_lingbot_map",
    "fvkv_lingbot_map",
    "revert_fvkv",
    "patched_handle",
    "stream",
    "load_lingbot_map",
    "DEFAULT_OUTPUTS",
]
