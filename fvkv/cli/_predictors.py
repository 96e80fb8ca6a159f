"""Predictors the ``fvkv eval`` command builds: StreamVGGT through fvkv's bounded cache, or a user's callable.

:mod:`fvkv.eval` takes any predictor and imports no model adapter; this is where the command line builds
the real one. ``fvkv.integrations.streamvggt`` (and through it ``streamvggt``) is imported inside
:func:`streamvggt_predictor`.
"""

from __future__ import annotations

import importlib


def streamvggt_predictor(
    checkpoint,
    *,
    device=None,
    outputs=("depth", "depth_conf", "world_points", "pose_enc"),
    retention=None,
    stream_options: dict | None = None,
):
    """A predictor ``frames -> iterator of per-frame dicts`` backed by StreamVGGT.

    The model is loaded once with ``load_streamvggt(checkpoint, device)``; every call streams one
    sequence with ``stream(model, frames, outputs=outputs, progress=False, retention=..., **stream_options)``
    (which patches the model for that sequence and reverts it afterwards) and hands each frame's outputs
    back as float32 CPU tensors, so that a long sequence does not accumulate predictions in GPU memory.
    ``stream`` moves each frame to the model's device itself.

    Parameters
    ----------
    checkpoint : path of the StreamVGGT weights
    device : str or torch.device, optional
        Default: ``cuda:$LOCAL_RANK`` when CUDA is available, else ``cpu`` (``--device auto``).
    outputs : tuple of str
        Prediction keys to request.
    retention : fvkv.RetentionOptions, optional
        Budget and policy (default ``RetentionOptions()``). ``RetentionOptions.unbounded()`` runs each
        sequence with ``mid_capacity`` = its length (``.for_length(len(frames))``), so no frame is ever
        evicted, which the adapter guarantees equals the unpatched model.
    stream_options : dict, optional
        Other ``stream`` keywords, e.g. ``cuda_graph=True``.
    """
    import torch

    from fvkv.cli.options import resolve_device
    from fvkv.integrations.streamvggt import load_streamvggt, stream
    from fvkv.options import resolve_retention

    device = resolve_device("auto") if device is None else torch.device(device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    model = load_streamvggt(checkpoint, device)
    retention = resolve_retention(retention)
    extra = dict(stream_options or {})
    keys = tuple(outputs)

    def predictor(frames):
        per_sequence = retention.for_length(max(1, len(frames)))
        for out in stream(model, frames, outputs=keys, progress=False, retention=per_sequence, **extra):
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
