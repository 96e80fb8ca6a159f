"""Retention policies and their registry: which storage each policy needs, and which frame leaves the bank.

The registry maps every name ``policy=`` accepts to its class, and the class says the policy's storage kind
(:data:`FRAME` or :data:`TOKEN`), which is all :func:`fvkv.make_cache` needs to build the right cache; nothing
else in fvkv tests a policy's name for its kind.

A frame-level policy (:class:`MidPolicy`) is a small dataclass with one method, ``evict(candidates) -> slot``,
batched over G = layers x streams groups and free of host synchronisation, registered under its ``name`` with
the ``kernel_code`` of its branch in the fused Triton ``end_frame`` (:class:`fvkv._spec.PolicyCode`). The
candidates of a group are the frames of its mid-term bank plus the frame just written; the newest frame
and the ``recent`` newest candidates are never evicted by any policy. A token-level policy
(:class:`TokenPolicy`) names a rule that :class:`fvkv.token_cache.TokenKVCache` runs. ``docs/adding-a-policy.md``
says how to add one.

:data:`POLICIES`, :data:`FRAME_POLICIES` and :data:`TOKEN_POLICIES` are read from the registry when accessed
(``fvkv.policies.POLICIES``), so a policy registered later is offered too; :func:`policy_names` is the same as
a function.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch

from fvkv import reference
from fvkv._spec import HASH_GOLDEN, HASH_MASK32, HASH_MUL, PolicyCode
from fvkv.reference import masked_argbest

#: Storage kinds: whole frames per slot (:class:`fvkv.FrameKVCache`) or single tokens
#: (:class:`fvkv.token_cache.TokenKVCache`).
FRAME = "frame"
TOKEN = "token"
STORAGE_KINDS = (FRAME, TOKEN)

_REGISTRY: dict[str, type] = {}


def register(cls):
    """Class decorator: make a :class:`MidPolicy` or :class:`TokenPolicy` subclass available as ``policy=cls.name``.

    Raises ``TypeError`` when ``cls`` is neither kind and ``ValueError`` when its name is empty or taken (the
    registry is left as it was).
    """
    if not isinstance(cls, type) or not issubclass(cls, (MidPolicy, TokenPolicy)):
        raise TypeError(f"register needs a MidPolicy or TokenPolicy subclass, got {cls!r}")
    name = cls.name
    if not isinstance(name, str) or not name or name in _REGISTRY:
        raise ValueError(f"policy name {name!r} is empty or registered twice")
    _REGISTRY[name] = cls
    return cls


def unregister(name: str) -> type:
    """Remove the policy registered as ``name`` and return its class (for tests and plug-ins that add one)."""
    if name not in _REGISTRY:
        raise ValueError(f"policy must be one of {policy_names()}, got {name!r}")
    return _REGISTRY.pop(name)


def policy_names(storage: str | None = None) -> tuple[str, ...]:
    """Registered policy names in registration order: all of them, or those of one storage kind.

    Parameters
    ----------
    storage : {"frame", "token"}, optional

    Returns
    -------
    tuple of str
    """
    if storage is not None and storage not in STORAGE_KINDS:
        raise ValueError(f"storage must be one of {STORAGE_KINDS}, got {storage!r}")
    return tuple(name for name, cls in _REGISTRY.items() if storage is None or cls.storage == storage)


def check_policy_names(policies) -> list[str]:
    """Check ``policies``, a command's list of policies to compare: registered names, at least one, each once.

    Returns them as a list; raises ``TypeError`` for a lone string (it would be read letter by letter) and
    ``ValueError`` naming the argument ``policies`` otherwise.
    """
    if isinstance(policies, str):
        raise TypeError(f"policies must be a list of policy names, got the string {policies!r}")
    policies = list(policies)
    if not policies:
        raise ValueError("policies must name at least one policy")
    unknown = [p for p in policies if p not in _REGISTRY]
    if unknown:
        raise ValueError(f"policies {unknown} are not among {policy_names()}")
    if len(set(policies)) != len(policies):
        raise ValueError(f"policies lists a policy twice: {policies}")
    return policies


def storage_kind(policy: str) -> str:
    """The storage kind (:data:`FRAME` or :data:`TOKEN`) the policy registered as ``policy`` needs.

    Raises ``ValueError`` naming the registered policies when ``policy`` is not one of them.
    """
    if not isinstance(policy, str) or policy not in _REGISTRY:
        raise ValueError(f"policy must be one of {policy_names()}, got {policy!r}")
    return _REGISTRY[policy].storage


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
    #: Frame-level policies keep whole frames: :class:`fvkv.FrameKVCache`.
    storage = FRAME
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


class TokenPolicy:
    """A token-level rule: retention by single tokens, run by :class:`fvkv.token_cache.TokenKVCache`."""

    #: The name users pass as ``policy=``.
    name: str = ""
    #: Token-level policies keep single tokens: :class:`fvkv.token_cache.TokenKVCache`.
    storage = TOKEN
    #: Token-level storage runs on the torch path only.
    kernel_code = None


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


@register
class TokenDiversityPolicy(TokenPolicy):
    """InfiniteVGGT's key-diversity rule: keep the ``M * N`` candidate tokens least similar to their mean key."""

    name = "token_diversity"


def make_policy(name: str, seed: int = 0) -> MidPolicy:
    """The frame-level policy registered as ``name`` (one of :data:`FRAME_POLICIES`)."""
    return policy_class(name).from_options(seed)


def policy_class(name: str) -> type[MidPolicy]:
    """The registered class of the frame-level policy ``name`` (``ValueError`` for any other name)."""
    if storage_kind(name) != FRAME:
        raise ValueError(f"policy must be one of the frame-level policies {policy_names(FRAME)}, got {name!r}")
    return _REGISTRY[name]


#: Read from the registry at each access (module ``__getattr__``): ``FRAME_POLICIES`` (FrameKVCache),
#: ``TOKEN_POLICIES`` (TokenKVCache) and ``POLICIES`` (every name ``policy=`` accepts), in registration order.
_DERIVED = {"FRAME_POLICIES": FRAME, "TOKEN_POLICIES": TOKEN, "POLICIES": None}


def __getattr__(name: str):
    if name in _DERIVED:
        return policy_names(_DERIVED[name])
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
