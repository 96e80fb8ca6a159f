"""``view_stream``: StreamVGGT's ``stream()`` with the live view attached (the results pass through unchanged)."""

from __future__ import annotations

from collections.abc import Iterator

#: Predictions the view draws from; ``view_stream`` asks ``stream()`` for them besides the caller's.
VIEW_OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def view_stream(
    model,
    frames,
    *,
    viewer=None,
    outputs=None,
    stride: int = 1,
    max_frames: int | None = None,
    **stream_options,
) -> Iterator[dict]:
    """Stream ``frames`` through ``model`` (``fvkv.integrations.streamvggt.stream``) and show each result live.

    Parameters
    ----------
    model : StreamVGGT
        Patched by ``stream()`` if it is not yet; the frames the memory holds are read from the patch's cache.
    frames
        As for ``stream()``: Tensor[T, 3, H, W], images, a folder, a video, a camera index or a stream URL.
    viewer : Viewer, optional
        Where to show the stream; default a new :class:`fvkv.view.Viewer` on ``http://127.0.0.1:8080``,
        closed when the generator ends (pass your own to keep the page up afterwards).
    outputs : tuple of str, optional
        What the yielded results hold (default ``stream()``'s); the view's own are requested besides.
    stride, max_frames, **stream_options
        Passed to ``stream()`` (``retention``, ``device``, ``progress``, cache overrides, ...).

    Yields
    ------
    dict
        ``stream()``'s results, restricted to ``outputs``.
    """
    import fvkv.integrations.streamvggt as adapter
    from fvkv.integrations.frames import count_frames, iter_frames
    from fvkv.view.viewer import Viewer

    wanted = tuple(adapter.DEFAULT_OUTPUTS if outputs is None else outputs)
    asked = tuple(dict.fromkeys((*wanted, *VIEW_OUTPUTS)))
    current = {}

    def keep_image():  # holds only the frame in flight, for the point colours
        for frame in iter_frames(frames, stride=stride, max_frames=max_frames):
            current["image"] = frame
            yield frame

    own = viewer is None
    viewer = Viewer() if own else viewer
    # The frames are read here (for their colours), so stream() sees a plain iterator: the length it may
    # need for unbounded retention is passed as max_frames.
    length = count_frames(frames, stride=stride, max_frames=max_frames)
    try:
        for result in adapter.stream(model, keep_image(), outputs=asked, max_frames=length, **stream_options):
            viewer.submit_result(result, current.get("image"), adapter.patched_handle(model))
            yield {k: v for k, v in result.items() if k in ("frame", "cache_bytes") or k in wanted}
    finally:
        if own:
            viewer.close()
