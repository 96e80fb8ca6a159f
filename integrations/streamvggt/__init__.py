"""fvkv for StreamVGGT: patch an installed model, stream frames through it with bounded memory.

Public names (imported as ``fvkv.integrations.streamvggt``):

- :func:`apply_fvkv_to_streamvggt`, :func:`revert_fvkv`, :func:`fvkv_streamvggt` (context manager),
  :func:`patched_handle` and :class:`StreamVGGTHandle` (``handle.retention``, ``handle.cache``,
  ``handle.register_attention_hook``) — see :mod:`fvkv.integrations.streamvggt.patch`;
- :func:`new_frame_qkv`: one frame's post-norm, post-RoPE q, k, v, as the patched attention computes them;
- :func:`stream` and :func:`load_streamvggt` — see :mod:`fvkv.integrations.streamvggt.streaming`;
- :func:`stream_many`: many streams at once, one batched frame step over lanes that sources join and
  leave — see :mod:`fvkv.integrations.streamvggt.lanes`.

Options are a :class:`fvkv.RetentionOptions` plus keyword overrides of its fields. ``docs/streamvggt.md``
describes the host model's cache protocol the adapter patches. StreamVGGT itself (CC BY-NC-SA) is never
part of fvkv; it is imported inside functions only.
"""

from fvkv.integrations.streamvggt.lanes import stream_many
from fvkv.integrations.streamvggt.patch import (
    StreamVGGTHandle,
    apply_fvkv_to_streamvggt,
    fvkv_streamvggt,
    new_frame_qkv,
    patched_handle,
    revert_fvkv,
)
from fvkv.integrations.streamvggt.streaming import DEFAULT_OUTPUTS, load_streamvggt, stream

__all__ = [
    "StreamVGGTHandle",
    "apply_fvkv_to_streamvggt",
    "fvkv_streamvggt",
    "new_frame_qkv",
    "patched_handle",
    "revert_fvkv",
    "stream",
    "stream_many",
    "load_streamvggt",
    "DEFAULT_OUTPUTS",
]
