"""Mid-term bank policies: which candidate frame leaves the bank when it holds M + 1, and their registry.

Each policy is a small dataclass with one method, ``evict(candidates) -> slot``, batched over
G = layers x streams groups and free of host synchronisation, registered under its ``name`` with the
``kernel_code`` of its branch in the fused Triton ``end_frame`` (:class:`fvkv._spec.PolicyCode`). The
candidates of a group are the frames of its mid-term bank plus the frame just written; the newest frame
and the ``recent`` newest candidates are never evicted by any policy. ``docs/adding-a-policy.md`` says how to add one.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch

from fvkv import reference
from fvkv._spec import HASH_GOLDEN, HASH_MASK32, HASH_MUL, PolicyCode
from fvkv.reference import masked_argbest

_REGISTRY: dict[str, type] = {}


def register(cls):
    """Class decorator: make a :class:`MidPolicy` subclass available as ``policy=cls.name``."""
    if not cls.name or cls.name in _REGISTRY:
        raise ValueError(f"policy name {cls.name!r} is empty or registered twice")
    _REGISTRY[cls.name] = cls
    return cls


@dataclass
class Candidates:
    """Mid-term candidates of G groups (one group = one layer of one stream), in slot space.

    Attributes
    ----------
    dist : Tensor[G, P, P], float32
        Cosine distances between the prototypes of the slots.
    valid : BoolTensor[G, P]
        Slots holding a mid-term candidate (the new frame included).
    frame : LongTensor[G, P]
        Stream index of the frame in each slot (-1 when empty).
    new_slot : LongTensor[G]
        Slot of the frame just written.
    protected : BoolTensor[G, P]
        The newest frame and the ``recent`` newest candidates.
    layer, stream : LongTensor[G]
        Layer and stream (lane) of each group (the random policy hashes the layer, never the lane).
    step : LongTensor[G]
        Stream index of the frame just written, per group (each lane has its own frame counter).
    capacity : int
        M, candidates kept.
    """

    dist: torch.Tensor
    valid: torch.Tensor
    frame: torch.Tensor
    new_slot: torch.Tensor
    protected: torch.Tensor
    layer: torch.Tensor
    stream: torch.Tensor
    step: torch.Tensor
    capacity: int

    @property
    def evictable(self) -> torch.Tensor:
        return self.valid & ~self.protected


class MidPolicy(ABC):
    """Chooses the slot to evict from each group that holds more than ``capacity`` candidates."""

    #: The name users pass as ``policy=``.
    name: str = ""
    #: Branch of the fused Triton ``end_frame`` that runs the same rule; None (the default): the policy has
    #: none, so it runs on the torch path only (``backend="auto"`` picks torch, ``"triton"`` raises).
    kernel_code: PolicyCode | None = None

    @classmethod
    def from_options(cls, seed: int) -> MidPolicy:
        """The policy for a cache with this seed (only seeded policies use it)."""
        return cls()

    @abstractmethod
    def evict(self, c: Candidates) -> torch.Tensor:
        """Slot to evict per group, LongTensor[G] (meaningful where ``valid`` counts M + 1)."""


@register
@dataclass
class KCenterPolicy(MidPolicy):
    """Greedy farthest-first k-center in cosine distance, started from the newest frame.

    The ``recent`` newest candidates seed the centre set; the candidate k-center does not select
    is evicted (ties go to the older frame, i.e. the older frame is *kept*).
    """

    name = "kcenter"
    kernel_code = PolicyCode.KCENTER

    def evict(self, c: Candidates) -> torch.Tensor:
        forced = c.protected & (torch.arange(c.valid.shape[1], device=c.valid.device) != c.new_slot[:, None])
        # The Triton backend never comes here: its fused end_frame runs the same rule in registers.
        chosen = reference.greedy_kcenter(c.dist, c.capacity, c.new_slot, c.valid, c.frame, forced)
        kept = torch.zeros_like(c.valid)
        kept.scatter_(1, chosen.clamp_min(0), chosen >= 0)
        return masked_argbest(c.frame.double(), c.valid & ~kept, c.frame)


@register
@dataclass
class FifoPolicy(MidPolicy):
    """Recent-only window: evict the oldest candidate."""

    name = "fifo"
    kernel_code = PolicyCode.FIFO

    def evict(self, c: Candidates) -> torch.Tensor:
        return masked_argbest(c.frame.double(), c.evictable, c.frame, largest=False)


def hash32(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer mix (int64 tensors holding values in [0, 2^32)); exact on every device."""
    x = (((x >> 16) ^ x) * HASH_MUL) & HASH_MASK32
    x = (((x >> 16) ^ x) * HASH_MUL) & HASH_MASK32
    return (x >> 16) ^ x


def random_scores(seed: int, step: torch.Tensor, layer: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """Counter-based pseudo-random score of each candidate (a resumed stream draws the same).

    Keyed by the lane's own stream only (the seed, the lane's frame counter, which ``reset(lanes=...)`` restarts,
    the layer and the candidate frame), never by the lane (batch row) itself: a source draws the same in any lane
    of a batch as in a solo run, as separate processes with the same seed would.

    Parameters
    ----------
    seed : int
    step : LongTensor[G] (or a scalar)
        Frame being processed, per group (its lane's own frame index).
    layer : LongTensor[G]
    frame : LongTensor[G, P]
        Candidate frame indices.

    Returns
    -------
    LongTensor[G, P] in [0, 2^32)
    """
    h = hash32((step * HASH_GOLDEN + seed) & HASH_MASK32)
    h = hash32(h ^ (layer & HASH_MASK32))
    return hash32(h[:, None] ^ (frame & HASH_MASK32))


@register
@dataclass
class RandomPolicy(MidPolicy):
    """Evict a uniformly drawn candidate (seeded, counter-based: the same draw after a resume and in any lane)."""

    seed: int = 0
    name = "random"
    kernel_code = PolicyCode.RANDOM

    @classmethod
    def from_options(cls, seed: int) -> RandomPolicy:
        return cls(seed=seed)

    def evict(self, c: Candidates) -> torch.Tensor:
        score = random_scores(self.seed, c.step, c.layer, c.frame)
        return masked_argbest(score.double(), c.evictable, c.frame)


@register
@dataclass
class TemporalPolicy(MidPolicy):
    """Evict the candidate whose removal leaves the most even temporal spacing.

    With the candidates sorted by frame index, candidate i spans ``f[i+1] - f[i-1]`` (the oldest
    counts from frame 0); the one with the smallest span goes (ties: the older one).
    """

    name = "temporal"
    kernel_code = PolicyCode.TEMPORAL

    def evict(self, c: Candidates) -> torch.Tensor:
        big = torch.iinfo(torch.long).max
        frames = torch.where(c.valid, c.frame, big)
        ordered, order = frames.sort(dim=1)
        left = torch.cat([torch.zeros_like(ordered[:, :1]), ordered[:, :-1]], dim=1)
        right = torch.cat([ordered[:, 1:], torch.full_like(ordered[:, :1], big)], dim=1)
        span = torch.where(right == big, big, right - left)
        span_by_slot = torch.empty_like(span).scatter_(1, order, span)
        return masked_argbest(span_by_slot.double(), c.evictable, c.frame, largest=False)


def make_policy(name: str, seed: int = 0) -> MidPolicy:
    """The frame-level policy registered as ``name`` (one of :data:`FRAME_POLICIES`)."""
    if name not in _REGISTRY:
        raise ValueError(f"policy must be one of {FRAME_POLICIES}, got {name!r}")
    return _REGISTRY[name].from_options(seed)


def policy_class(name: str) -> type[MidPolicy]:
    """The registered class of the frame-level policy ``name``."""
    if name not in _REGISTRY:
        raise ValueError(f"policy must be one of {FRAME_POLICIES}, got {name!r}")
    return _REGISTRY[name]


#: Frame-level policies (FrameKVCache), in registration order.
FRAME_POLICIES = tuple(_REGISTRY)
#: Token-level policies (fvkv.token_cache.TokenKVCache): InfiniteVGGT's key-diversity rule.
TOKEN_POLICIES = ("token_diversity",)
#: Every name ``policy=`` accepts.
POLICIES = (*FRAME_POLICIES, *TOKEN_POLICIES)
