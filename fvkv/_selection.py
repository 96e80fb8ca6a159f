"""What frame selection reads and writes, as plain objects the kernels may take without importing a cache.

:class:`SelectionState` holds the small device tensors of a :class:`fvkv.FrameKVCache`'s selection (slot
tables, prototypes, distances, the write slot, the frame counter); :class:`SelectionRule` holds the
scalars that fix how a stream selects (capacity, the protected newest frames, the policy's kernel branch).
The cache owns one of each and hands them to the torch path or to the fused Triton ``end_frame``
(``fvkv.kernels.end_frame.end_frame``). This module imports nothing of fvkv but :mod:`fvkv._spec` and
:mod:`fvkv.reference` (torch only).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from fvkv._spec import PolicyCode, Tier, protected_newest
from fvkv.reference import distance_tie_eps

#: The state-dict key, dtype and shape (in L, B, P, D) of each state tensor, in state-dict order.
_FIELDS = (
    ("proto", torch.float32, ("L", "B", "P", "D")),
    ("dist", torch.float32, ("L", "B", "P", "P")),
    ("slot_frame", torch.int64, ("L", "B", "P")),
    ("slot_tier", torch.int8, ("L", "B", "P")),
    ("write_slot", torch.int64, ("L", "B")),
    ("step", torch.int64, ("B",)),
)


@dataclass(frozen=True)
class SelectionState:
    """The selection state of every layer and stream of a frame cache (one device, contiguous tensors).

    The tensors are updated in place by each selection step; the fields cannot be rebound, so views of
    them (the cache's write-slot rows, a captured CUDA graph) stay valid.

    Attributes
    ----------
    proto : Tensor[L, B, P, D], float32
        Prototype of the frame in each slot.
    dist : Tensor[L, B, P, P], float32
        Cosine distances between the slots' prototypes.
    slot_frame : LongTensor[L, B, P]
        Stream index of the frame in each slot, -1 when empty.
    slot_tier : Int8Tensor[L, B, P]
        :class:`fvkv._spec.Tier` code of each slot.
    write_slot : LongTensor[L, B]
        The slot the next frame of each layer and stream is written to.
    step : LongTensor[B]
        Stream index of each lane's next frame (per lane: a lane reset restarts its count at 0).

    Raises
    ------
    ValueError
        When a tensor's shape, dtype, device or layout does not fit the others (the kernels index them
        as contiguous arrays of these shapes).
    """

    proto: torch.Tensor
    dist: torch.Tensor
    slot_frame: torch.Tensor
    slot_tier: torch.Tensor
    write_slot: torch.Tensor
    step: torch.Tensor

    def __post_init__(self):
        if not all(isinstance(getattr(self, name), torch.Tensor) for name, _, _ in _FIELDS):
            raise TypeError("every SelectionState field must be a torch.Tensor")
        if self.proto.dim() != 4:
            raise ValueError(f"proto must have 4 dimensions [L, B, P, D], got shape {list(self.proto.shape)}")
        sizes = dict(zip("LBPD", self.proto.shape))
        device = self.proto.device
        for name, dtype, dims in _FIELDS:
            t = getattr(self, name)
            want = [sizes[d] for d in dims]
            if list(t.shape) != want or t.dtype != dtype:
                raise ValueError(f"{name} must be a {dtype} tensor of shape {want}, got {t.dtype} {list(t.shape)}")
            if t.device != device:
                raise ValueError(f"{name} must be on {device} (proto's device), got {t.device}")
            if not t.is_contiguous():
                raise ValueError(f"{name} must be contiguous")

    @classmethod
    def empty(
        cls, num_layers: int, batch_size: int, num_slots: int, head_dim: int, device: torch.device | str = "cpu"
    ) -> SelectionState:
        """The state of a cache that has seen no frame: every slot empty, the first frame going to slot 0."""
        L, B, P, D = num_layers, batch_size, num_slots, head_dim
        i64 = dict(dtype=torch.long, device=device)
        return cls(
            proto=torch.zeros(L, B, P, D, dtype=torch.float32, device=device),
            dist=torch.zeros(L, B, P, P, dtype=torch.float32, device=device),
            slot_frame=torch.full((L, B, P), -1, **i64),
            slot_tier=torch.full((L, B, P), int(Tier.EMPTY), dtype=torch.int8, device=device),
            write_slot=torch.zeros(L, B, **i64),
            step=torch.zeros(B, **i64),
        )

    @property
    def shape(self) -> tuple[int, int, int, int]:
        """``(L, B, P, D)``: layers, streams, slots, head dim."""
        return tuple(self.proto.shape)

    @property
    def device(self) -> torch.device:
        return self.proto.device

    def tensors(self) -> dict[str, torch.Tensor]:
        """The tensors by state-dict key (``proto``, ``dist``, ``slot_frame``, ``slot_tier``, ...), in that order."""
        return {name: getattr(self, name) for name, _, _ in _FIELDS}

    def clear(self) -> None:
        """Back to :meth:`empty`, in place."""
        self.proto.zero_()
        self.dist.zero_()
        self.slot_frame.fill_(-1)
        self.slot_tier.fill_(int(Tier.EMPTY))
        self.write_slot.zero_()
        self.step.zero_()

    def clear_lanes(self, lanes: torch.Tensor) -> None:
        """Back to :meth:`empty` for the lanes (streams) where ``lanes`` (BoolTensor[B]) is True, in place.

        Device work only (masked fills, no host sync): capturable in a CUDA graph.
        """
        self.proto.masked_fill_(lanes[None, :, None, None], 0.0)
        self.dist.masked_fill_(lanes[None, :, None, None], 0.0)
        self.slot_frame.masked_fill_(lanes[None, :, None], -1)
        self.slot_tier.masked_fill_(lanes[None, :, None], int(Tier.EMPTY))
        self.write_slot.masked_fill_(lanes[None, :], 0)
        self.step.masked_fill_(lanes, 0)

    def clone(self) -> SelectionState:
        """An independent copy (e.g. to run selection steps on without touching a cache's own state)."""
        return dataclasses.replace(self, **{name: t.clone() for name, t in self.tensors().items()})


@dataclass(frozen=True)
class SelectionRule:
    """The scalars of a stream's selection step (fixed for the stream; compile-time constants of the kernel).

    Attributes
    ----------
    mid_capacity : int
        M, mid-term candidates kept per layer and stream.
    reserve : int
        How many of the newest candidates no policy may evict: :func:`fvkv._spec.protected_newest` of
        ``recent`` (at least 1, the newest frame).
    keep_first : bool
        Whether frame 0 takes its own slot for the whole stream.
    policy_code : PolicyCode or None
        Branch of the fused Triton ``end_frame`` that runs the mid-term policy; None for a policy that has
        no kernel branch (it runs on the torch path only).
    has_anchors : bool
        Whether the anchor tier may promote frames (``num_anchors > 0``).
    seed : int
        Seed of the ``random`` policy.
    tie_eps : float
        Cosine distances within this of 0 are stored as exactly 0 (ties under the documented tie rule, not rounding
        noise): ``fvkv.reference.distance_tie_eps(head_dim)``.
    """

    mid_capacity: int
    reserve: int
    keep_first: bool
    policy_code: PolicyCode | None
    has_anchors: bool
    seed: int
    tie_eps: float = 0.0

    @classmethod
    def for_config(cls, cfg, policy_code: PolicyCode | None) -> SelectionRule:
        """The rule of a :class:`fvkv.FrameKVConfig` whose policy runs in kernel branch ``policy_code``."""
        return cls(
            mid_capacity=int(cfg.mid_capacity),
            reserve=protected_newest(cfg.recent),
            keep_first=bool(cfg.keep_first),
            policy_code=policy_code,
            has_anchors=cfg.num_anchors > 0,
            seed=int(cfg.seed),
            tie_eps=distance_tie_eps(cfg.head_dim),
        )
