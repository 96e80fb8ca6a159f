"""What a user chooses about retention, as one frozen, validated object: :class:`RetentionOptions`.

The model fixes the shapes of a cache (layers, heads, head dim, tokens per frame); the user fixes how much
it keeps and how it chooses (capacity, anchors, recent reserve, policy and its thresholds, seed, backend,
finite check). :class:`fvkv.FrameKVConfig` is the two together; the adapters, the runners and every CLI take
a ``RetentionOptions``. "Unbounded" is an explicit choice (:meth:`RetentionOptions.unbounded`), resolved to
a concrete capacity once the stream length is known (:meth:`RetentionOptions.for_length`).

Each field is declared once, with its bounds, command-line flag, metavar and one-line help as field metadata
(:func:`retention_knobs`): the validation here and every command line's flags are built from it. A flag has
one meaning everywhere: ``--mid-capacity M`` is the mid-term bank of each layer, ``--anchors B`` adds B anchor
slots to the pool (it never takes them out of M).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from fvkv import _validate as check
from fvkv._knobs import Knob, knob, knobs_of
from fvkv.backend import BACKENDS
from fvkv.policies import POLICIES, TOKEN, storage_kind

CHECK_FINITE = ("auto", "always", "never")
NONFINITE_STATS = ("raise", "skip")


@dataclass(frozen=True)
class RetentionOptions:
    """Budget and policy of a bounded memory, independent of the model's shapes.

    Attributes
    ----------
    mid_capacity : int
        M, frames kept by the mid-term bank of each layer (>= 1). Under ``token_diversity`` the bank holds
        ``M * tokens_per_frame`` tokens instead: the same number of keys, chosen token by token. Always a
        number: "keep every frame" is :meth:`unbounded`, never ``None``.
    num_anchors : int
        B_A, historical anchors per stream (shared by all layers), in slots of their own added to the pool
        (``P = keep_first + B_A + M + 1``); 0 disables the anchor tier.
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

    mid_capacity: int = knob(
        16, "M, frames in each layer's mid-term bank", flag="--mid-capacity", metavar="M", minimum=1
    )
    num_anchors: int = knob(
        0,
        "B_A, anchor slots per stream, added to the pool (0: no anchor tier)",
        flag="--anchors",
        metavar="B",
        minimum=0,
    )
    keep_first: bool = knob(True, "keep frame 0 for the whole stream in its own slot")
    recent: int = knob(
        0, "K newest frames always kept (they seed k-center; K <= M)", flag="--recent", metavar="K", minimum=0
    )
    policy: str = knob("kcenter", "mid-term policy", flag="--policy", choices=POLICIES)
    anchor_gap: int = knob(
        20, "G, minimum frames between two promoted anchors", flag="--anchor-gap", metavar="G", minimum=1
    )
    tau_conf: float = knob(
        0.25, "anchor reliability threshold on confidence x sharpness", flag="--tau-conf", metavar="X"
    )
    tau_novel: float = knob(
        0.05, "anchor novelty threshold on the pose-signature distance", flag="--tau-novel", metavar="X"
    )
    anchor_window: int = knob(
        32,
        "W, frames over which confidence and sharpness are min-max normalised",
        flag="--anchor-window",
        metavar="W",
        minimum=1,
    )
    seed: int = knob(0, "seed of the random policy", flag="--seed", metavar="N", minimum=0)
    backend: str = knob("auto", "op backend of the caches", flag="--backend", choices=BACKENDS)
    check_finite: str = knob(
        "auto", "when new keys, values and statistics are checked for NaN/inf", choices=CHECK_FINITE
    )
    token_per_head: bool = knob(False, "token_diversity only: select tokens per head")
    nonfinite_stats: str = knob("raise", "what NaN/inf in a frame's statistics does", choices=NONFINITE_STATS)
    is_unbounded: bool = knob(
        False, "keep every frame: each stream runs with M = its length (not with --mid-capacity)", flag="--unbounded"
    )

    def __post_init__(self) -> None:
        # Each field's own bounds come from its knob; what relates two fields is checked after.
        # The policy is checked against the registry as it is now (a policy registered after import counts).
        storage = storage_kind(self.policy)  # ValueError naming the registered policies for any other name
        for spec in _KNOBS:
            value = getattr(self, spec.name)
            if spec.name == "policy":
                continue
            if spec.minimum is not None:
                check.positive_int(spec.name, value, minimum=spec.minimum)
            elif spec.choices is not None:
                if value not in spec.choices:
                    raise ValueError(f"{spec.name} must be one of {spec.choices}, got {value!r}")
            elif isinstance(_DEFAULTS[spec.name], bool):
                if not isinstance(value, bool):
                    raise TypeError(f"{spec.name} must be a bool, got {type(value).__name__}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{spec.name} must be a finite number, got {value!r}")
        if self.seed >= 2**32:
            raise ValueError(f"seed must be < 2**32 (the random policy hashes 32 bits), got {self.seed}")
        if self.recent > self.mid_capacity:
            raise ValueError(f"recent must be <= mid_capacity ({self.mid_capacity}), got {self.recent}")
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


_KNOBS = knobs_of(RetentionOptions)
_DEFAULTS = {f.name: f.default for f in dataclasses.fields(RetentionOptions)}


def retention_knobs() -> tuple[Knob, ...]:
    """The :class:`~fvkv._knobs.Knob` of every :class:`RetentionOptions` field: help, flag, metavar, bounds.

    The one declaration of each retention knob: the options validate against it, and every command line
    (:func:`fvkv.cli.options.add_retention_arguments`, the benchmarks) builds its flags from it.
    """
    return _KNOBS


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
