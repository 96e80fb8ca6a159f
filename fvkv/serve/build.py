"""``build_server(model, lanes=...)``: a patched StreamVGGT's lane step behind a :class:`~fvkv.serve.server.Server`."""

from __future__ import annotations

import numpy as np

from fvkv.serve.server import ServeOptions, Server
from fvkv.serve.sessions import LaneSessions

#: What each result carries by default: the pose, the depth map and its confidence.
SERVE_OUTPUTS = ("pose_enc", "depth", "depth_conf")


def lane_runtime(model, *, lanes: int, outputs=SERVE_OUTPUTS, device=None, cuda_graph=False, retention=None,
                 compile=True, dtype=None, **cache_options):  # fmt: skip
    """``(step, memory, memory_bytes)`` for :class:`LaneSessions`: the model patched (if it is not yet) and one
    :class:`~fvkv.integrations.streamvggt.lanes.LaneStep` of ``lanes`` lanes.

    ``memory()`` gives per lane the frames the last global layer retains (what the camera head follows too), as
    its ``[B, slots]`` slot frames on the device (:class:`LaneSessions` reads them back with the step's results);
    ``memory_bytes()`` the K/V pool and, on CUDA, the allocated GPU memory.
    """
    from fvkv.integrations.streamvggt.lanes import LaneStep
    from fvkv.integrations.streamvggt.patch import apply_fvkv_to_streamvggt, patched_handle

    handle = patched_handle(model)
    if handle is None:
        if retention is None and not cache_options:
            cache_options = {"mid_capacity": 16}  # a server's streams have no known length: bound the memory
        handle = apply_fvkv_to_streamvggt(model, retention=retention, **cache_options)
    step = LaneStep(
        model, handle, lanes=lanes, outputs=outputs, device=device, cuda_graph=cuda_graph, compile=compile, dtype=dtype
    )

    def memory():
        return handle.cache.slot_frames(handle.num_layers - 1)  # a live view, copied in stream order

    def memory_bytes() -> dict:
        import resource

        import torch

        out = {"cache_bytes": None if handle.cache is None else handle.cache.nbytes()}
        out["process_max_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        if step.device.type == "cuda":
            out["cuda_allocated_bytes"] = torch.cuda.memory_allocated(step.device)
        return out

    return step, memory, memory_bytes


def frame_preparer(model_size: str | None = None):
    """``prepare(float32 [3, H, W]) -> float32 [3, H', W']``: fvkv's frame checks and resize (to a multiple of 14),
    and for the tiny random-weights model its 70-pixel width (:func:`fvkv.diagnostics.stand_ins.fit_frame`)."""

    def prepare(image: np.ndarray) -> np.ndarray:
        import torch

        from fvkv.integrations.frames import prepare_tensor

        frame = prepare_tensor(torch.from_numpy(image))
        if model_size == "tiny":
            from fvkv.diagnostics.stand_ins import fit_frame

            frame = fit_frame(frame, "tiny")
        return frame.numpy()

    return prepare


def build_server(model, *, lanes: int, options: ServeOptions | None = None, outputs=SERVE_OUTPUTS, prepare=None,
                 device=None, cuda_graph=False, retention=None, compile=True, dtype=None,
                 **cache_options) -> Server:  # fmt: skip
    """A :class:`Server` whose sessions run as the ``lanes`` lanes of ``model`` (a StreamVGGT), not started yet.

    Parameters
    ----------
    model : StreamVGGT
        Patched here unless it already is (default retention: ``mid_capacity=16``).
    lanes : int
        Sessions served at once (the batch of the step).
    options : ServeOptions, optional
        Address, token and limits (default: loopback, port 8765).
    outputs : tuple of str
        What each result carries (``pose_enc``, ``depth``, ``depth_conf``, ``world_points``, ...).
    prepare : callable, optional
        What a decoded frame goes through (default :func:`frame_preparer`).
    device, cuda_graph, retention, compile, dtype, **cache_options
        As in :func:`fvkv.integrations.streamvggt.stream_many`.
    """
    options = options or ServeOptions()
    step, memory, memory_bytes = lane_runtime(
        model, lanes=lanes, outputs=outputs, device=device, cuda_graph=cuda_graph, retention=retention,
        compile=compile, dtype=dtype, **cache_options,
    )  # fmt: skip
    sessions = LaneSessions(
        step, memory, lanes=lanes, outputs=outputs, max_waiting=options.max_waiting,
        queue_frames=options.queue_frames, max_fps=options.max_fps,
    )  # fmt: skip
    return Server(sessions, options, prepare or frame_preparer(), memory_bytes)
