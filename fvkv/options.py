"""What a user chooses about retention, as one frozen, validated object: :class:`RetentionOptions`.

The model fixes the shapes of a cache (layers, heads, head dim, tokens per frame); the user fixes how much
it keeps and how it chooses (capacity, anchors, recent reserve, policy and its thresholds, seed, backend,
finite check). :class:`fvkv.FrameKVConfig` is the two together; the adapters, the runners and every CLI take
a ``RetentionOptions``. "Unbounded" is an explicit choice (:meth:`RetentionOptions.unbounded`), resolved to
a concrete capacity once the stream length is known (:meth:`RetentionOptions.for_length`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from fvkv import _validate as check
from fvkv.backend import BACKENDS
from fvkv.policies import TOKEN, storage_kind

CHECK_FINITE = ("auto", "always", "never")
NONFINITE_STATS = ("raise", "skip")


@dataclass(frozen=True)
class RetentionOptions:
    """Budget and policy of a bounded memory, independent of the model's shapes.

    Attributes
    ----------
    mid_capacity : int
        M, frames kept by the mid-term bank of each layer (>= 1).
    num_anchors : int
        B_A, historical anchors per stream (shared by all layers); 0 disables the anchor tier.
    keep_first : bool
        Keep frame 0 for the whole stream in its own slot (never a candidate).
    recent : int
        K newest mid-term candidates that are always kept (they seed k-center); 0 <= K <= M.
    policy : str
        One of :data:`fvkv.policies.POLICIES`: ``"kcenter"`` (default), ``"fifo"``, ``"random"``,
        ``"temporal"`` (frame level) or ``"token_diversity"`` (token level, InfiniteVGGT's rule).
    anchor_gap : int
        G, minimum frame distance between two promoted anchors.
    tau_conf : float
        Reliability threshold on ``phi = q * s`` (each min-max normalised over the window).
    tau_novel : float
        Novelty threshold on the pose-signature cosine distance to every current anchor.
    anchor_window : int
        W, frames in the sliding window over which confidence and sharpness are min-max normalised.
    seed : int
        Seed of the ``random`` policy, in ``[0, 2**32)`` (counter-based: a resumed stream draws the same).
    backend : str
        ``"auto"``, ``"triton"`` or ``"torch"`` (see :mod:`fvkv.backend`).
    check_finite : str
        ``"auto"``, ``"always"`` or ``"never"`` (see :class:`fvkv.FrameKVConfig`).
    nonfinite_stats : str
        ``"raise"`` or ``"skip"``: what NaN/inf in a frame's ``FrameStats`` does (see :class:`fvkv.FrameKVConfig`).
    token_per_head : bool
        ``token_diversity`` only: select tokens per head instead of one selection shared by heads.
    is_unbounded : bool
        Set by :meth:`unbounded`: keep every frame (M = the stream's length, known only per stream).
    """

    mid_capacity: int = 16
    num_anchors: int = 0
    keep_first: bool = True
    recent: int = 0
    policy: str = "kcenter"
    anchor_gap: int = 20
    tau_conf: float = 0.25
    tau_novel: float = 0.05
    anchor_window: int = 32
    seed: int = 0
    backend: str = "auto"
    check_finite: str = "auto"
    token_per_head: bool = False
    nonfinite_stats: str = "raise"
    is_unbounded: bool = False

    def __post_init__(self) -> None:
        for name in ("mid_capacity", "anchor_gap", "anchor_window"):
            check.positive_int(name, getattr(self, name))
        check.positive_int("num_anchors", self.num_anchors, minimum=0)
        check.positive_int("recent", self.recent, minimum=0)
        check.positive_int("seed", self.seed, minimum=0)
        if self.seed >= 2**32:
            raise ValueError(f"seed must be < 2**32 (the random policy hashes 32 bits), got {self.seed}")
        if self.recent > self.mid_capacity:
            raise ValueError(f"recent must be <= mid_capacity ({self.mid_capacity}), got {self.recent}")
        for name in ("keep_first", "token_per_head", "is_unbounded"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be a bool, got {type(getattr(self, name)).__name__}")
        storage = storage_kind(self.policy)  # ValueError naming the registered policies for any other name
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.check_finite not in CHECK_FINITE:
            raise ValueError(f"check_finite must be one of {CHECK_FINITE}, got {self.check_finite!r}")
        if self.nonfinite_stats not in NONFINITE_STATS:
            raise ValueError(f"nonfinite_stats must be one of {NONFINITE_STATS}, got {self.nonfinite_stats!r}")
        for name in ("tau_conf", "tau_novel"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if storage == TOKEN and (self.num_anchors or self.recent):
            raise ValueError(
                f"num_anchors and recent must be 0 with policy={self.policy!r} (token-level storage has no frame tiers)"
            )

    @classmethod
    def unbounded(cls, **changes) -> RetentionOptions:
        """Keep every frame of each stream: the capacity becomes the stream's length (:meth:`for_length`)."""
        return cls(is_unbounded=True, **changes)

    @classmethod
    def for_memory(cls, nbytes, model_or_shapes, *, say=print, **options) -> RetentionOptions:
        """The largest ``mid_capacity`` (other fields as given) whose weights, activations, K/V pool and camera
        cache fit ``nbytes`` (``8 * 2**30``, ``"8GiB"``, ``"500MB"``); ``say`` is told what it chose.

        ``model_or_shapes`` is a :class:`fvkv.memory.ModelShapes` or a StreamVGGT (then pass ``image_hw``);
        ``options`` are :func:`fvkv.memory.plan_memory`'s (``image_hw``, ``dtype``, ``batch_size``,
        ``retention``, fields such as ``num_anchors``). Raises ``ValueError`` naming ``nbytes`` when the budget
        cannot fit the model at all.
        """
        from fvkv.memory import retention_for_memory

        return retention_for_memory(nbytes, model_or_shapes, say=say, **options)

    def for_length(self, frames: int) -> RetentionOptions:
        """The options for a stream of ``frames`` frames: unbounded resolves to ``mid_capacity = frames``."""
        check.positive_int("frames", frames)
        if not self.is_unbounded:
            return self
        return dataclasses.replace(self, mid_capacity=frames, is_unbounded=False)

    def replace(self, **changes) -> RetentionOptions:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain-Python fields."""
        return dataclasses.asdict(self)

    def cache_fields(self) -> dict:
        """The fields :class:`fvkv.FrameKVConfig` takes (everything but ``is_unbounded``).

        Raises
        ------
        ValueError
            When the options are unbounded and not yet resolved by :meth:`for_length`.
        """
        if self.is_unbounded:
            raise ValueError("unbounded retention needs the stream length first: call options.for_length(frames)")
        fields = self.to_dict()
        del fields["is_unbounded"]
        return fields


def retention_fields() -> tuple[str, ...]:
    """Names of the fields of :class:`RetentionOptions` a cache configuration takes."""
    return tuple(f.name for f in dataclasses.fields(RetentionOptions) if f.name != "is_unbounded")


def resolve_retention(retention: RetentionOptions | None = None, **overrides) -> RetentionOptions:
    """``retention`` (default: ``RetentionOptions()``) with keyword ``overrides`` applied and validated.

    Parameters
    ----------
    retention : RetentionOptions, optional
    **overrides
        Field names of :class:`RetentionOptions`; an unknown name raises ``TypeError`` naming it.
    """
    if retention is None:
        retention = RetentionOptions()
    elif not isinstance(retention, RetentionOptions):
        raise TypeError(f"retention must be a RetentionOptions, got {type(retention).__name__}")
    known = {f.name for f in dataclasses.fields(RetentionOptions)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise TypeError(f"unknown retention options {unknown}; known: {sorted(known)}")
    return dataclasses.replace(retention, **overrides) if overrides else retention
