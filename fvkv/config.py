"""Configuration of a :class:`fvkv.FrameKVCache` and the per-frame statistics that feed its anchor tier.

A :class:`FrameKVConfig` is the model's shapes plus the user's :class:`fvkv.options.RetentionOptions`; its
flat keyword arguments are the public contract, and the retention fields are validated by the options
class (one validation for both).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from fvkv import _validate as check
from fvkv.options import RetentionOptions, retention_fields
from fvkv.policies import FRAME_POLICIES, POLICIES  # noqa: F401 (re-exported: the names the CLIs offer)

_SHAPE_FIELDS = ("num_layers", "num_heads", "head_dim", "tokens_per_frame", "batch_size")


@dataclass(frozen=True)
class FrameKVConfig:
    """Shapes, budget and policy of a bounded frame-level KV cache.

    The pool holds ``P = keep_first + num_anchors + mid_capacity + 1`` frame slots per layer and
    stream (the ``+ 1`` is the slot the incoming frame is written to), allocated once.

    Attributes
    ----------
    num_layers, num_heads, head_dim, tokens_per_frame : int
        Shape of one frame segment per layer: ``[batch_size, num_heads, tokens_per_frame, head_dim]``.
    mid_capacity : int
        M, frames kept by the mid-term bank of each layer.
    num_anchors : int
        B_A, historical anchors per stream (shared by all layers); 0 disables the anchor tier.
    keep_first : bool
        Keep frame 0 for the whole stream in its own slot (never a candidate).
    recent : int
        K newest mid-term candidates that are always kept (they seed k-center); 0 <= K <= M.
    policy : str
        ``"kcenter"`` (default), ``"fifo"``, ``"random"``, ``"temporal"`` for the mid-term bank, or
        ``"token_diversity"`` (token-level retention, InfiniteVGGT's rule, for comparisons).
    anchor_gap : int
        G, minimum frame distance between two promoted anchors.
    tau_conf : float
        Reliability threshold on ``phi = q * s`` (each min-max normalised over the window).
    tau_novel : float
        Novelty threshold on the pose-signature cosine distance to every current anchor.
    anchor_window : int
        W, frames in the sliding window over which confidence and sharpness are min-max normalised.
    batch_size : int
        Independent streams processed together; each makes its own selections.
    dtype : torch.dtype
        Storage and input dtype of keys and values (inputs must already have it).
    seed : int
        Seed of the ``random`` policy (counter-based, so a resumed stream draws the same).
    backend : str
        ``"auto"``, ``"triton"`` or ``"torch"`` (see :mod:`fvkv.backend`).
    check_finite : str
        ``"auto"`` checks new keys and values, and ``FrameStats`` (see ``nonfinite_stats``), for NaN/inf while
        the check costs no steady-state host sync (on the CPU, or on CUDA until the pool is full); ``"always"``
        checks every frame (a host sync); ``"never"`` skips the check. Nothing is checked while a CUDA graph
        is being captured (a graph cannot read a flag back), so graph replays are unchecked.
    token_per_head : bool
        ``token_diversity`` only: select tokens per head instead of one selection shared by heads.
    nonfinite_stats : str
        What NaN/inf in a frame's :class:`FrameStats` does. ``"raise"`` (default): ``end_frame`` raises a
        ``ValueError`` naming the field, before anything changes, wherever ``check_finite`` checks keys (the
        check reads a flag back, so under ``"auto"`` a CUDA cache checks only until the pool is full).
        ``"skip"``: no host check. Wherever the host does not look (``"skip"``, ``check_finite="never"``, a
        full CUDA pool under ``"auto"``, a CUDA graph), the anchor tier drops on the device, per stream, the
        statistics of a stream that holds NaN/inf (or whose confidence mean or sharpness overflow fp32): that
        stream's frame is treated as one without statistics (not eligible, windows unchanged), so one bad
        value never poisons the tier's windows or the first frame's pose. With ``num_anchors=0`` statistics
        are not read at all, so the steady state reads nothing back either way.
    """

    num_layers: int
    num_heads: int
    head_dim: int
    tokens_per_frame: int
    mid_capacity: int = 16
    num_anchors: int = 0
    keep_first: bool = True
    recent: int = 0
    policy: str = "kcenter"
    anchor_gap: int = 20
    tau_conf: float = 0.25
    tau_novel: float = 0.05
    anchor_window: int = 32
    batch_size: int = 1
    dtype: torch.dtype = torch.bfloat16
    seed: int = 0
    backend: str = "auto"
    check_finite: str = "auto"
    token_per_head: bool = False
    nonfinite_stats: str = "raise"

    def __post_init__(self) -> None:
        for name in _SHAPE_FIELDS:
            check.positive_int(name, getattr(self, name))
        if self.dtype not in check.FLOAT_DTYPES:
            raise ValueError(f"dtype must be one of {check.FLOAT_DTYPES}, got {self.dtype}")
        RetentionOptions(**{name: getattr(self, name) for name in retention_fields()})  # validates them all

    @classmethod
    def from_retention(
        cls,
        retention: RetentionOptions,
        *,
        num_layers: int,
        num_heads: int,
        head_dim: int,
        tokens_per_frame: int,
        batch_size: int = 1,
        dtype: torch.dtype = torch.bfloat16,
    ) -> FrameKVConfig:
        """The model's shapes with a user's retention options (resolved: not unbounded)."""
        if not isinstance(retention, RetentionOptions):
            raise TypeError(f"retention must be a RetentionOptions, got {type(retention).__name__}")
        return cls(
            num_layers=num_layers,
            num_heads=num_heads,
            head_dim=head_dim,
            tokens_per_frame=tokens_per_frame,
            batch_size=batch_size,
            dtype=dtype,
            **retention.cache_fields(),
        )

    @property
    def retention(self) -> RetentionOptions:
        """The retention part of this configuration (a new, validated object)."""
        return RetentionOptions(**{name: getattr(self, name) for name in retention_fields()})

    @property
    def num_slots(self) -> int:
        """P, frame slots per layer and stream."""
        return int(self.keep_first) + self.num_anchors + self.mid_capacity + 1

    @property
    def budget_frames(self) -> int:
        """Frames retained after ``end_frame`` at most: first + anchors + mid-term bank."""
        return self.num_slots - 1

    def replace(self, **changes) -> FrameKVConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain-Python fields (the dtype as its name), e.g. for a state dict."""
        out = dataclasses.asdict(self)
        out["dtype"] = str(self.dtype).replace("torch.", "")
        return out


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
