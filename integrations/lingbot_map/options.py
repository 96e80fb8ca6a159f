"""What fvkv keeps besides its frame pool when it bounds LingBot-Map, and how the adapter's arguments split.

:class:`LingBotOptions` holds LingBot-Map's own terms (scale frames, special tokens of evicted frames, the
camera head's cache); :func:`split_options` separates them from :class:`fvkv.RetentionOptions` fields and gives
LingBot-Map's budget when no retention is passed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from fvkv import _validate as check
from fvkv.integrations._adapter import resolve_adapter_retention
from fvkv.options import RetentionOptions

SPECIAL_TOKENS = ("all", "camera", "none")
CAMERA = ("bounded", "host")


@dataclass(frozen=True)
class LingBotOptions:
    """What fvkv keeps besides the frame pool, in LingBot-Map's terms (None: follow the model's settings).

    Attributes
    ----------
    scale_frames : int or None
        F, the first frames of a stream kept for good (LingBot-Map's scale frames; default: the model's
        ``kv_cache_scale_frames``).
    special_tokens : str or None
        Special tokens kept of every frame the pool evicts: ``"all"`` (camera, registers, scale token),
        ``"camera"`` (camera token only) or ``"none"``; default from the model's ``kv_cache_cross_frame_special``
        and ``kv_cache_camera_only``.
    special_capacity : int
        R, evicted frames whose special tokens are kept; the oldest is overwritten once R is reached, so up to
        R evictions the memory equals LingBot-Map's ever-growing one.
    camera : str
        ``"bounded"``: the camera head remembers the scale frames and the frames the last global layer retains
        (:mod:`fvkv.integrations.lingbot_map.camera`); ``"host"``: its own cache, which grows with the stream.
    """

    scale_frames: int | None = None
    special_tokens: str | None = None
    special_capacity: int = 256
    camera: str = "bounded"

    def __post_init__(self) -> None:
        if self.scale_frames is not None:
            check.positive_int("scale_frames", self.scale_frames, minimum=0)
        if self.special_tokens is not None and self.special_tokens not in SPECIAL_TOKENS:
            raise ValueError(f"special_tokens must be one of {SPECIAL_TOKENS}, got {self.special_tokens!r}")
        check.positive_int("special_capacity", self.special_capacity, minimum=0)
        if self.camera not in CAMERA:
            raise ValueError(f"camera must be one of {CAMERA}, got {self.camera!r}")

    def resolved(self, model) -> LingBotOptions:
        """These options with every None replaced by the model's own setting."""
        attn = model.aggregator.global_blocks[0].attn
        scale = self.scale_frames
        if scale is None:
            scale = int(getattr(attn, "kv_cache_scale_frames", getattr(model.aggregator, "kv_cache_scale_frames", 0)))
        special = self.special_tokens
        if special is None:
            if not getattr(attn, "kv_cache_cross_frame_special", True):
                special = "none"
            else:
                special = "camera" if getattr(attn, "kv_cache_camera_only", False) else "all"
        return dataclasses.replace(self, scale_frames=scale, special_tokens=special)


LINGBOT_FIELDS = tuple(f.name for f in dataclasses.fields(LingBotOptions))


def split_options(
    model, retention: RetentionOptions | None, overrides: dict
) -> tuple[RetentionOptions, LingBotOptions]:
    """``(retention, lingbot options)`` from ``apply_fvkv_to_lingbot_map``'s arguments.

    With no ``retention`` the default budget is LingBot-Map's own: a window of ``kv_cache_sliding_window``
    frames including the current one (``mid_capacity = window - 1``), no separate first-frame slot (the scale
    frames are the fixed tier), k-center selection. The result may be unbounded.
    """
    overrides = dict(overrides)
    lingbot = LingBotOptions(**{k: overrides.pop(k) for k in LINGBOT_FIELDS if k in overrides})
    if retention is None:
        window = int(getattr(model.aggregator, "kv_cache_sliding_window", 17))
        retention = RetentionOptions(mid_capacity=max(window - 1, 1), keep_first=False)
    return resolve_adapter_retention(retention, overrides), lingbot.resolved(model)
