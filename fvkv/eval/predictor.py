"""The real predictor: StreamVGGT streamed through fvkv's bounded cache (or unpatched).

Built only when a checkpoint is given; ``fvkv.integrations.streamvggt`` (and through it ``streamvggt``)
is imported inside :func:`streamvggt_predictor`.
"""

from __future__ import annotations

import importlib


def streamvggt_predictor(checkpoint, *, device=None, outputs=("depth", "depth_conf", "world_points", "pose_enc"),
                         cache_options: dict | None = None, stream_options: dict | None = None):
    """A predictor ``frames -> iterator of per-frame dicts`` backed by StreamVGGT.

    The model is loaded once with ``load_streamvggt(checkpoint, device)``; every call streams one
    sequence with ``stream(model, frames, outputs=outputs, progress=False, **stream_options,
    **cache_options)`` (which patches the model for that sequence and reverts it afterwards) and hands
    each frame's outputs back as float32 CPU tensors, so that a long sequence does not accumulate
    predictions in GPU memory. ``stream`` moves each frame to the model's device itself.

    Parameters
    ----------
    checkpoint : path of the StreamVGGT weights
    device : str or torch.device, optional
        Default: ``cuda:$LOCAL_RANK`` when CUDA is available, else ``cpu``.
    outputs : tuple of str
        Prediction keys to request.
    cache_options : dict, optional
        :class:`fvkv.FrameKVConfig` options for ``stream`` (``mid_capacity``, ``num_anchors``, ...).
        ``mid_capacity=None`` means unbounded: each sequence runs with ``mid_capacity`` = its length, so
        no frame is ever evicted, which the adapter guarantees equals the unpatched model.
    stream_options : dict, optional
        Other ``stream`` keywords, e.g. ``cuda_graph=True``.
    """
    import os

    import torch

    from fvkv.integrations.streamvggt import load_streamvggt, stream

    if device is None:
        local = int(os.environ.get("LOCAL_RANK", "0"))
        device = f"cuda:{local}" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    model = load_streamvggt(checkpoint, device)
    options = dict(cache_options or {})
    extra = dict(stream_options or {})
    keys = tuple(outputs)

    def predictor(frames):
        per_sequence = dict(options)
        if "mid_capacity" in per_sequence and per_sequence["mid_capacity"] is None:
            per_sequence["mid_capacity"] = max(1, len(frames))
        for out in stream(model, frames, outputs=keys, progress=False, **extra, **per_sequence):
            yield {key: out[key].detach().float().cpu() for key in keys if key in out}

    return predictor


def load_callable(spec: str):
    """Import ``"package.module:name"`` and return that attribute (for ``--predictor``)."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ValueError(f"--predictor must look like 'package.module:name', got {spec!r}")
    module = importlib.import_module(module_name)
    try:
        target = module
        for part in attr.split("."):
            target = getattr(target, part)
    except AttributeError as err:
        raise ValueError(f"--predictor: {module_name} has no attribute {attr!r}") from err
    if not callable(target):
        raise ValueError(f"--predictor: {spec} is not callable")
    return target
