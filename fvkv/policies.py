"""Mid-term bank policies: which candidate frame leaves the bank when it holds M + 1.

Each policy is a small dataclass with one method, ``evict(candidates) -> slot``, batched over
G = layers x streams groups and free of host synchronisation. The candidates of a group are the
frames of its mid-term bank plus the frame just written; the newest frame and the ``recent`` newest
candidates are never evicted by any policy.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch

from fvkv import ops
from fvkv.reference import masked_argbest

_MASK32 = 0xFFFFFFFF
_HASH_MUL = 0x45D9F3B
_GOLDEN = 0x9E3779B1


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
        Layer and stream of each group (the random policy hashes them).
    step : LongTensor[]
        Stream index of the frame just written.
    capacity : int
        M, candidates kept.
    backend : str
        Backend for the ops the policy calls.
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
    backend: str = "torch"

    @property
    def evictable(self) -> torch.Tensor:
        return self.valid & ~self.protected


class MidPolicy(ABC):
    """Chooses the slot to evict from each group that holds more than ``capacity`` candidates."""

    name: str = ""

    @abstractmethod
    def evict(self, c: Candidates) -> torch.Tensor:
        """Slot to evict per group, LongTensor[G] (meaningful where ``valid`` counts M + 1)."""


@dataclass
class KCenterPolicy(MidPolicy):
    """Greedy farthest-first k-center in cosine distance, started from the newest frame.

    The ``recent`` newest candidates seed the centre set; the candidate k-center does not select
    is evicted (ties go to the older frame, i.e. the older frame is *kept*).
    """

    name = "kcenter"

    def evict(self, c: Candidates) -> torch.Tensor:
        forced = c.protected & (torch.arange(c.valid.shape[1], device=c.valid.device) != c.new_slot[:, None])
        chosen = ops.greedy_kcenter(c.dist, c.capacity, c.new_slot, c.valid, c.frame, forced,
                                    backend=c.backend)
        kept = torch.zeros_like(c.valid)
        kept.scatter_(1, chosen.clamp_min(0), chosen >= 0)
        return masked_argbest(c.frame.float(), c.valid & ~kept, c.frame)


@dataclass
class FifoPolicy(MidPolicy):
    """Recent-only window: evict the oldest candidate."""

    name = "fifo"

    def evict(self, c: Candidates) -> torch.Tensor:
        return masked_argbest(c.frame.float(), c.evictable, c.frame, largest=False)


def hash32(x: torch.Tensor) -> torch.Tensor:
    """A 32-bit integer mix (int64 tensors holding values in [0, 2^32)); exact on every device."""
    x = (((x >> 16) ^ x) * _HASH_MUL) & _MASK32
    x = (((x >> 16) ^ x) * _HASH_MUL) & _MASK32
    return (x >> 16) ^ x


def random_scores(seed: int, step: torch.Tensor, layer: torch.Tensor, stream: torch.Tensor,
                  frame: torch.Tensor) -> torch.Tensor:
    """Counter-based pseudo-random score of each candidate (a resumed stream draws the same).

    Parameters
    ----------
    seed : int
    step : LongTensor[]
        Frame being processed.
    layer, stream : LongTensor[G]
    frame : LongTensor[G, P]
        Candidate frame indices.

    Returns
    -------
    LongTensor[G, P] in [0, 2^32)
    """
    h = hash32((step * _GOLDEN + seed) & _MASK32)
    h = hash32(h ^ (layer & _MASK32))
    h = hash32(h ^ (stream & _MASK32))
    return hash32(h[:, None] ^ (frame & _MASK32))


@dataclass
class RandomPolicy(MidPolicy):
    """Evict a uniformly drawn candidate (seeded, counter-based: the same draw after a resume)."""

    seed: int = 0
    name = "random"

    def evict(self, c: Candidates) -> torch.Tensor:
        score = random_scores(self.seed, c.step, c.layer, c.stream, c.frame)
        return masked_argbest(score.double(), c.evictable, c.frame)


@dataclass
class TemporalPolicy(MidPolicy):
    """Evict the candidate whose removal leaves the most even temporal spacing.

    With the candidates sorted by frame index, candidate i spans ``f[i+1] - f[i-1]`` (the oldest
    counts from frame 0); the one with the smallest span goes (ties: the older one).
    """

    name = "temporal"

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
    """The policy called ``name`` (``kcenter``, ``fifo``, ``random`` or ``temporal``)."""
    policies = {"kcenter": KCenterPolicy, "fifo": FifoPolicy, "temporal": TemporalPolicy}
    if name == "random":
        return RandomPolicy(seed=seed)
    if name not in policies:
        raise ValueError(f"policy must be one of {sorted([*policies, 'random'])}, got {name!r}")
    return policies[name]()
