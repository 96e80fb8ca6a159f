"""fvkv for StreamVGGT: patch an installed model, stream frames through it with bounded memory.

Public names (imported as ``fvkv.integrations.streamvggt``):

- :func:`apply_fvkv_to_streamvggt`, :func:`revert_fvkv`, :func:`fvkv_streamvggt` (context manager) and
  :class:`StreamVGGTHandle` — see :mod:`fvkv.integrations.streamvggt_patch`;
- :func:`stream` and :func:`load_streamvggt` — see :mod:`fvkv.integrations.streamvggt_stream`.

StreamVGGT itself (CC BY-NC-SA) is never part of fvkv; it is imported inside functions only.
"""

from fvkv.integrations.streamvggt_patch import (
    StreamVGGTHandle,
    apply_fvkv_to_streamvggt,
    fvkv_streamvggt,
    patched_handle,
    revert_fvkv,
)
from fvkv.integrations.streamvggt_stream import DEFAULT_OUTPUTS, load_streamvggt, stream

__all__ = ["StreamVGGTHandle", "apply_fvkv_to_streamvggt", "fvkv_streamvggt", "patched_handle", "revert_fvkv",
           "stream", "load_streamvggt", "DEFAULT_OUTPUTS"]
