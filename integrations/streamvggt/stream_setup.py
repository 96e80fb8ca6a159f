"""What ``stream()`` and ``stream_many()`` do before their first frame and after their last.

The options are resolved once per call (:func:`run_options`), the model is patched for the run and reverted after
it when the run patched it (:func:`patched_for_run`), and the frame step's device, autocast dtype and heads are
chosen (:func:`frame_setup`). Both runners call these; neither calls the other.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

from fvkv._validate import device_for
from fvkv.integrations._adapter import resolve_adapter_retention
from fvkv.integrations._precision import autocast_dtype
from fvkv.integrations.streamvggt.patch import StreamVGGTHandle, apply_resolved, patched_handle, revert_fvkv
from fvkv.options import RetentionOptions
from fvkv.policies import FRAME, storage_kind

DEFAULT_OUTPUTS = ("depth", "depth_conf", "world_points", "pose_enc")


def check_frame_level(policy: str, caller: str) -> None:
    """Raise ``ValueError`` naming ``policy`` when it keeps tokens: ``caller`` runs the camera head, whose cache
    follows the global layers' frame slots."""
    if storage_kind(policy) != FRAME:
        raise ValueError(
            f"{caller} needs a frame-level policy: policy={policy!r} bounds the aggregator only and the "
            "camera head's cache follows frame slots (compare it through TokenKVCache, fvkv diagnose or fvkv drift)"
        )


def run_options(retention: RetentionOptions | None, overrides: dict, caller: str) -> RetentionOptions | None:
    """The options a run was given, resolved (None when neither ``retention`` nor ``overrides`` is).

    Raises what :func:`~fvkv.integrations._adapter.resolve_adapter_retention` raises, and ``ValueError`` for a
    token-level policy (see :func:`check_frame_level`). The result may be unbounded.
    """
    if retention is None and not overrides:
        return None
    options = resolve_adapter_retention(retention, overrides)
    check_frame_level(options.policy, caller)
    return options


@contextlib.contextmanager
def patched_for_run(
    model, options: RetentionOptions | None, length: Callable[[], int], caller: str
) -> Iterator[StreamVGGTHandle]:
    """The handle a run streams with; on exit, the model is reverted when it was patched here.

    An unpatched model is patched with ``options`` (``RetentionOptions()`` when None); a patched one keeps its
    patch when ``options`` is None and is re-patched with them otherwise (equal ones return its handle, other
    ones raise). ``options`` come from :func:`run_options`. ``length()`` gives the number of frames an
    unbounded retention is resolved to; it is called only then, and may raise ``ValueError`` when that number is
    unknown. A model patched with a token-level policy raises (see :func:`check_frame_level`).
    """
    handle = patched_handle(model)
    patched_here = handle is None
    if options is None and handle is not None:
        check_frame_level(handle.retention.policy, caller)  # a model the caller patched so
    else:
        options = RetentionOptions() if options is None else options
        if options.is_unbounded:
            options = options.for_length(max(length(), 1))
        handle = apply_resolved(model, options)
    try:
        yield handle
    finally:
        if patched_here:
            revert_fvkv(model)  # the run patched the model, so it leaves it as it found it


def frame_setup(model, handle, outputs, device, cuda_graph: bool, dtype) -> tuple:
    """``(device, amp_dtype, heads)`` of a frame step for ``outputs``.

    See :class:`~fvkv.integrations.streamvggt.step.FrameStep`; ``cuda_graph`` off CUDA raises ``ValueError``.
    """
    device = device_for(model, device)
    if cuda_graph and device.type != "cuda":
        raise ValueError("cuda_graph=True needs the model on a CUDA device")
    amp_dtype = autocast_dtype(dtype, device)
    heads = set()
    if {"depth", "depth_conf"} & set(outputs) or handle.retention.num_anchors:
        heads.add("depth")  # the anchor tier needs depth confidence
    if {"world_points", "world_points_conf"} & set(outputs):
        heads.add("points")
    return device, amp_dtype, heads
