"""Configuration of a :class:`fvkv.FrameKVCache` and the per-frame statistics that feed its anchor tier.

A :class:`FrameKVConfig` is the model's shapes plus the user's :class:`fvkv.options.RetentionOptions`
(``cfg.retention``); its flat keyword arguments are the public contract, a thin layer that builds the
retention object, so each retention knob is declared, defaulted and validated in one place.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from fvkv import _validate as check
from fvkv.options import RetentionOptions, resolve_retention, retention_fields
from fvkv.policies import FRAME_POLICIES, POLICIES  # noqa: F401 (re-exported: the names the CLIs offer)

_SHAPE_FIELDS = ("num_layers", "num_heads", "head_dim", "tokens_per_frame", "batch_size")


@dataclass(frozen=True, init=False)
class FrameKVConfig:
    """Shapes of a bounded frame-level KV cache, plus the user's retention (budget and policy).

    The pool holds ``P = keep_first + num_anchors + mid_capacity + 1`` frame slots per layer and
    stream (the ``+ 1`` is the slot the incoming frame is written to), allocated once.

    The retention knobs are declared once, on :class:`fvkv.RetentionOptions` (their defaults, bounds and
    meaning are documented there). The flat keyword constructor is a thin layer over it:
    ``FrameKVConfig(num_layers=..., mid_capacity=16, policy="fifo")`` equals
    ``FrameKVConfig(num_layers=..., retention=RetentionOptions(mid_capacity=16, policy="fifo"))``, and every
    retention field reads as an attribute (``cfg.mid_capacity`` is ``cfg.retention.mid_capacity``).

    Parameters
    ----------
    num_layers, num_heads, head_dim, tokens_per_frame : int
        Shape of one frame segment per layer: ``[batch_size, num_heads, tokens_per_frame, head_dim]``.
    batch_size : int
        Independent streams processed together; each makes its own selections.
    dtype : torch.dtype
        Storage and input dtype of keys and values (inputs must already have it).
    retention : RetentionOptions, optional
        Budget and policy (default ``RetentionOptions()``); must be bounded (resolve an unbounded one with
        :meth:`RetentionOptions.for_length` first).
    **retention_fields
        Fields of :class:`RetentionOptions` (``mid_capacity``, ``num_anchors``, ``keep_first``, ``recent``,
        ``policy``, ``anchor_gap``, ``tau_conf``, ``tau_novel``, ``anchor_window``, ``seed``, ``backend``,
        ``check_finite``, ``token_per_head``, ``nonfinite_stats``), applied on top of ``retention``.

    Raises
    ------
    TypeError
        For an unknown keyword, naming it, or a ``retention`` that is not a :class:`RetentionOptions`.
    ValueError
        For a shape, dtype or retention field out of range, naming it (nothing is built).
    """

    num_layers: int
    num_heads: int
    head_dim: int
    tokens_per_frame: int
    batch_size: int = 1
    dtype: torch.dtype = torch.bfloat16
    retention: RetentionOptions = RetentionOptions()

    def __init__(
        self,
        num_layers: int,
        num_heads: int,
        head_dim: int,
        tokens_per_frame: int,
        *,
        batch_size: int = 1,
        dtype: torch.dtype = torch.bfloat16,
        retention: RetentionOptions | None = None,
        **retention_fields,
    ) -> None:
        shapes = tuple(zip(_SHAPE_FIELDS, (num_layers, num_heads, head_dim, tokens_per_frame, batch_size)))
        for name, value in shapes:
            check.positive_int(name, value)
        if dtype not in check.FLOAT_DTYPES:
            raise ValueError(f"dtype must be one of {check.FLOAT_DTYPES}, got {dtype}")
        unknown = sorted(set(retention_fields) - set(_RETENTION_FIELDS))
        if unknown:
            raise TypeError(
                f"FrameKVConfig got unknown options {unknown}; shapes: {list(_SHAPE_FIELDS)} and dtype, "
                f"retention fields: {list(_RETENTION_FIELDS)}"
            )
        retention = resolve_retention(retention, **retention_fields)
        if retention.is_unbounded:
            raise ValueError(
                "retention must be bounded: a cache needs a capacity (call retention.for_length(frames) first)"
            )
        for name, value in (*shapes, ("dtype", dtype), ("retention", retention)):
            object.__setattr__(self, name, value)

    @classmethod
    def from_retention(cls, retention: RetentionOptions, **shapes) -> FrameKVConfig:
        """The model's shapes (``num_layers``, ..., ``batch_size``, ``dtype``) with a user's retention options.

        ``retention`` must be resolved (not unbounded); the shapes are the constructor's keywords, and
        retention fields among them are refused (they belong in ``retention``).
        """
        if not isinstance(retention, RetentionOptions):
            raise TypeError(f"retention must be a RetentionOptions, got {type(retention).__name__}")
        misplaced = sorted(set(shapes) & set(_RETENTION_FIELDS))
        if misplaced:
            raise TypeError(f"from_retention takes shapes only; {misplaced} belong in retention")
        return cls(**shapes, retention=retention)

    @property
    def num_slots(self) -> int:
        """P, frame slots per layer and stream."""
        return int(self.keep_first) + self.num_anchors + self.mid_capacity + 1

    @property
    def budget_frames(self) -> int:
        """Frames retained after ``end_frame`` at most: first + anchors + mid-term bank."""
        return self.num_slots - 1

    def replace(self, **changes) -> FrameKVConfig:
        """A copy with some fields changed, shapes or retention fields alike (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain-Python fields, flat (shapes, the dtype as its name, every retention field), e.g. for a state dict."""
        out = {name: getattr(self, name) for name in _SHAPE_FIELDS}
        out["dtype"] = str(self.dtype).replace("torch.", "")
        out.update(self.retention.cache_fields())
        return out

    def __setstate__(self, state: dict) -> None:
        # A config pickled before the retention moved into its own object holds every field flat.
        if "retention" not in state:
            state = dict(state)
            flat = {name: state.pop(name) for name in _RETENTION_FIELDS if name in state}
            state["retention"] = RetentionOptions(**flat)
        for name, value in state.items():
            object.__setattr__(self, name, value)


_RETENTION_FIELDS = retention_fields()


def _read_retention(name: str) -> property:
    def read(self: FrameKVConfig):
        return getattr(self.retention, name)

    return property(read, doc=f"``retention.{name}`` (see :class:`fvkv.RetentionOptions`).")


for _name in _RETENTION_FIELDS:
    setattr(FrameKVConfig, _name, _read_retention(_name))
del _name


@dataclass
class FrameStats:
    """What the anchor tier needs to know about the frame just processed (batch of B streams).

    Attributes
    ----------
    confidence : Tensor[B, ...]
        Prediction confidence of the frame (e.g. StreamVGGT's ``depth_conf`` [B, H, W]); its mean
        over everything but the batch dimension is q_i.
    image : Tensor[B, 3, H, W] or Tensor[B, 1, H, W]
        The frame, RGB (or grayscale) in [0, 1]; s_i is the variance of its grayscale Laplacian.
    pose_enc : Tensor[B, >= 7]
        Pose encoding; its first 7 numbers (translation, quaternion) form the pose signature.
    """

    confidence: torch.Tensor
    image: torch.Tensor
    pose_enc: torch.Tensor
