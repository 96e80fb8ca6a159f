"""A live 3D view of a stream in the browser, and GLB export (the ``fvkv[view]`` extra: viser, trimesh).

- :class:`Viewer`: a viser page with the fused cloud, the cameras coloured by what the bounded memory holds
  (first frame, anchors, mid-term; evicted faded), the current image and depth, a confidence slider and a
  pause button. ``Viewer.submit_result(result, image, cache)`` never waits: updates travel through a
  bounded queue that drops the oldest when the page falls behind (counted in ``Viewer.stats()``).
- :func:`view_stream`: ``fvkv.integrations.streamvggt.stream`` with the view attached.
- :func:`export_glb`: the cloud and the camera frustums as one ``.glb``.
- :func:`add_view_arguments` and :class:`StreamView`: the ``--view`` / ``--export`` options of ``fvkv stream``.

Names are loaded on first use; viser and trimesh only when a viewer is opened or a GLB written.
"""

from __future__ import annotations

import importlib

_NAMES = {
    "Viewer": "viewer",
    "view_stream": "stream",
    "export_glb": "export",
    "frustum_segments": "export",
    "add_view_arguments": "cli",
    "StreamView": "cli",
    "FrameUpdate": "updates",
    "UpdateQueue": "updates",
    "make_update": "updates",
    "retained_frames": "updates",
    "ViewState": "state",
    "PointReservoir": "state",
    "TIER_COLORS": "state",
}

__all__ = list(_NAMES)


def __getattr__(name: str):
    if name not in _NAMES:
        raise AttributeError(f"module 'fvkv.view' has no attribute {name!r}")
    return getattr(importlib.import_module(f"fvkv.view.{_NAMES[name]}"), name)


def __dir__() -> list[str]:
    return sorted(__all__)
