"""A memory budget in bytes, turned into the largest retention that fits: :func:`plan_memory`.

A stream's device memory is four parts, each counted per :class:`MemoryPlan`:

- ``weights``: the model's parameters and buffers as they are, plus the aggregator's linear and convolution
  weights cast once per stream to the autocast dtype (a copy the StreamVGGT frame step keeps while it runs).
- ``activations``: an estimate of one frame step's working set (see :func:`activation_bytes`); it does not
  depend on the capacity, because fvkv's attention paths (flash or memory-efficient SDPA, the pool kernel)
  never hold the ``N x P*N`` scores.
- ``pool``: the global layers' K/V pool, ``2 L B H P N D`` elements of the compute dtype, exactly as
  :class:`fvkv.FrameKVCache` (and the token-level cache, which keeps as many tokens) allocates it.
- ``camera``: the camera head's cache (:class:`fvkv.integrations.streamvggt.camera_cache.CameraFollowerCache`),
  ``2 blocks B H_c P I D_c`` elements, exactly as it allocates them.

Pool and camera grow by one frame slot per unit of ``mid_capacity`` (M); the slot count is
``P = keep_first + num_anchors + M + 1``, the anchors being the retention's own. So the largest M is one
division. Nothing here imports a host model: the shapes are read off a model instance by
:func:`streamvggt_shapes` (or given as :class:`ModelShapes`).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation

import torch

from fvkv import _validate as check
from fvkv.options import RetentionOptions, resolve_retention

#: Bytes per unit suffix of :func:`parse_bytes` (case-insensitive): decimal (kB, MB, ...) and binary (KiB, MiB, ...).
BYTE_UNITS = {
    "b": 1,
    "kb": 10**3,
    "mb": 10**6,
    "gb": 10**9,
    "tb": 10**12,
    "kib": 2**10,
    "mib": 2**20,
    "gib": 2**30,
    "tib": 2**40,
}
_SIZE = re.compile(r"^\s*([0-9]+(?:\.[0-9]*)?|\.[0-9]+)\s*([A-Za-z]*)\s*$")
#: Refinement iterations of StreamVGGT's camera head (its forward calls the head with the default, 4).
CAMERA_ITERATIONS = 4
#: Feature channels of StreamVGGT's DPT heads, used when a head does not show its own.
DPT_FEATURES = 256
#: Bytes of one activation element in the estimate: the residual stream and the heads run in fp32.
ACTIVATION_ITEMSIZE = 4


def parse_bytes(value, name: str = "nbytes") -> int:
    """A size in bytes: an int, or text such as ``"8GiB"``, ``"500MB"``, ``"1.5 GiB"``, ``"4096"``.

    Units are those of :data:`BYTE_UNITS` (``GB`` = 10**9, ``GiB`` = 2**30); no unit means bytes.

    Raises
    ------
    ValueError
        Naming ``name``, for a malformed text, an unknown unit, a fraction of a byte, or a size < 1.
    TypeError
        For anything but an int or a str (a bool or a float included: say the unit).
    """
    if isinstance(value, bool) or not isinstance(value, (int, str)):
        raise TypeError(f"{name} must be an int or a text such as '8GiB', got {type(value).__name__}")
    if isinstance(value, int):
        size = value
    else:
        match = _SIZE.match(value)
        unit = match.group(2).lower() if match else ""
        if match is None or unit not in BYTE_UNITS and unit != "":
            raise ValueError(
                f"{name} must be a size such as '8GiB', '500MB' or '4096' (units: "
                f"{', '.join(u.upper() if u == 'b' else u[0].upper() + u[1:-1] + 'B' for u in BYTE_UNITS)}), "
                f"got {value!r}"
            )
        try:
            exact = Decimal(match.group(1)) * BYTE_UNITS[unit or "b"]
        except InvalidOperation:  # pragma: no cover - the pattern admits only decimal numbers
            raise ValueError(f"{name} must be a number of bytes, got {value!r}") from None
        if exact != exact.to_integral_value():
            raise ValueError(f"{name} must be a whole number of bytes, got {value!r} = {exact} bytes")
        size = int(exact)
    if size < 1:
        raise ValueError(f"{name} must be at least 1 byte, got {value!r}")
    return size


def format_bytes(n: int) -> str:
    """``n`` bytes in binary units, three significant digits (``"8.00 GiB"``, ``"512 B"``)."""
    for unit, size in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if abs(n) >= size:
            return f"{n / size:.3g} {unit}" if n / size < 1000 else f"{n / size:.0f} {unit}"
    return f"{n} B"


@dataclass(frozen=True)
class ModelShapes:
    """What fixes a stream's memory besides the retention: the model's shapes at one frame size.

    Attributes
    ----------
    num_layers, num_heads, head_dim : int
        Global attention layers of the aggregator (the frame cache's L), their heads and head dim.
    tokens_per_frame : int
        N, tokens a frame adds to each global layer (special tokens plus patches).
    embed_dim : int
        C, the aggregator's width.
    image_hw : (int, int)
        The frame size the model sees (height, width).
    dtype : torch.dtype
        Compute dtype: what the caches store (bf16 under StreamVGGT's CUDA autocast, fp32 on the CPU).
    camera_blocks, camera_heads, camera_head_dim, camera_iterations : int
        The camera head's trunk blocks, their heads and head dim, and its refinement iterations; 0 blocks for
        a model without a cached camera head.
    dense_heads : int
        DPT heads run per frame (StreamVGGT: depth and points).
    head_features : int
        Feature channels of those heads.
    weight_bytes : int
        The model's weights in bytes (see :func:`weight_bytes`); 0 to leave them out of the budget.
    """

    num_layers: int
    num_heads: int
    head_dim: int
    tokens_per_frame: int
    embed_dim: int
    image_hw: tuple[int, int]
    dtype: torch.dtype = torch.bfloat16
    camera_blocks: int = 0
    camera_heads: int = 0
    camera_head_dim: int = 0
    camera_iterations: int = 0
    dense_heads: int = 2
    head_features: int = DPT_FEATURES
    weight_bytes: int = 0

    def __post_init__(self) -> None:
        for name in ("num_layers", "num_heads", "head_dim", "tokens_per_frame", "embed_dim"):
            check.positive_int(name, getattr(self, name))
        for name in ("camera_blocks", "camera_heads", "camera_head_dim", "camera_iterations", "dense_heads"):
            check.positive_int(name, getattr(self, name), minimum=0)
        check.positive_int("head_features", self.head_features)
        check.positive_int("weight_bytes", self.weight_bytes, minimum=0)
        if not (isinstance(self.image_hw, tuple) and len(self.image_hw) == 2):
            raise ValueError(f"image_hw must be a (height, width) tuple, got {self.image_hw!r}")
        for value in self.image_hw:
            check.positive_int("image_hw", value)
        if self.dtype not in check.FLOAT_DTYPES:
            raise ValueError(f"dtype must be one of {check.FLOAT_DTYPES}, got {self.dtype}")
        if self.camera_blocks and not (self.camera_heads and self.camera_head_dim and self.camera_iterations):
            raise ValueError("camera_heads, camera_head_dim and camera_iterations must be >= 1 with camera_blocks")

    @property
    def itemsize(self) -> int:
        """Bytes of one cached element."""
        return torch.empty((), dtype=self.dtype).element_size()

    def pool_slot_bytes(self, batch_size: int = 1) -> int:
        """Bytes one frame slot adds to the global layers' K and V pools (``2 L B H N D`` elements)."""
        L, H, N, D = self.num_layers, self.num_heads, self.tokens_per_frame, self.head_dim
        return 2 * L * batch_size * H * N * D * self.itemsize

    def camera_slot_bytes(self, batch_size: int = 1) -> int:
        """Bytes one frame slot adds to the camera head's K and V pools (``2 blocks B H_c I D_c`` elements)."""
        blocks, H, I, D = self.camera_blocks, self.camera_heads, self.camera_iterations, self.camera_head_dim
        return 2 * blocks * batch_size * H * I * D * self.itemsize


def activation_bytes(shapes: ModelShapes, batch_size: int = 1) -> int:
    """An estimate of one frame step's activations, in bytes (fp32 elements, :data:`ACTIVATION_ITEMSIZE`).

    The sum of, per stream:

    - the aggregator's intermediates the heads read: every layer's frame and global output, ``L N 2C``;
    - one block's transient: q, k, v, the MLP's hidden layer and the attention output, ``N (3C + 4C + C)``;
    - one DPT head's full-resolution maps: three of ``head_features / 2`` channels at ``H x W`` (the upsampled
      features, the convolution's input and output; the heads run one after the other);
    - the frame's outputs: depth, its confidence, the points, theirs and the image, ``9 H W``.

    An estimate from shapes, not a measurement: the caching allocator's fragmentation and the kernels'
    workspaces come on top (measure with ``torch.cuda.max_memory_allocated``).
    """
    check.positive_int("batch_size", batch_size)
    N, C, L = shapes.tokens_per_frame, shapes.embed_dim, shapes.num_layers
    H, W = shapes.image_hw
    intermediates = L * N * 2 * C
    block = N * (3 * C + 4 * C + C)
    dense = 3 * (shapes.head_features // 2) * H * W if shapes.dense_heads else 0
    outputs = 9 * H * W
    return (intermediates + block + dense + outputs) * ACTIVATION_ITEMSIZE * batch_size


def weight_bytes(model: torch.nn.Module, dtype: torch.dtype | None = None) -> int:
    """Bytes of ``model``'s parameters and buffers, plus the aggregator's linear and convolution weights once
    more in ``dtype`` (the frame step's autocast copy) when ``dtype`` is given and differs from theirs.

    Counts elements, so it works on a model built on the meta device.
    """
    total = sum(t.numel() * t.element_size() for t in (*model.parameters(), *model.buffers()))
    aggregator = getattr(model, "aggregator", None)
    if dtype is not None and aggregator is not None:
        itemsize = torch.empty((), dtype=dtype).element_size()
        for module in aggregator.modules():
            if isinstance(module, (torch.nn.Linear, torch.nn.Conv2d)) and module.weight.dtype != dtype:
                total += module.weight.numel() * itemsize
    return total


def streamvggt_shapes(model, image_hw, *, dtype: torch.dtype = torch.bfloat16, weights: bool = True) -> ModelShapes:
    """The :class:`ModelShapes` of a StreamVGGT-layout model (``aggregator``, ``camera_head``, DPT heads).

    Parameters
    ----------
    model : StreamVGGT (or a model of its layout; the meta device will do)
    image_hw : (int, int)
        The frame size the model sees (``fvkv.integrations.frames``: 518 wide, the height a multiple of 14).
    dtype : torch.dtype
        Compute dtype of the stream (bf16 under its CUDA autocast, fp32 on the CPU).
    weights : bool
        Count the model's weights (:func:`weight_bytes`, with the autocast copy when ``dtype`` is not fp32).

    Raises
    ------
    ValueError
        When the model is not of that layout, or ``image_hw`` is not a multiple of its patch size.
    """
    aggregator = getattr(model, "aggregator", None)
    blocks = getattr(aggregator, "global_blocks", None)
    if aggregator is None or not blocks:
        raise ValueError("model must have StreamVGGT's layout (aggregator.global_blocks), got none")
    attn = blocks[0].attn
    patch = int(getattr(aggregator, "patch_size", 14))
    try:
        height, width = (int(v) for v in image_hw)
    except (TypeError, ValueError):
        raise ValueError(f"image_hw must be (height, width), got {image_hw!r}") from None
    if height < 1 or width < 1 or height % patch or width % patch:
        raise ValueError(f"image_hw must be positive multiples of the patch size {patch}, got {image_hw!r}")
    camera = dict(camera_blocks=0)
    trunk = getattr(getattr(model, "camera_head", None), "trunk", None)
    if trunk:
        camera = dict(
            camera_blocks=len(trunk),
            camera_heads=trunk[0].attn.num_heads,
            camera_head_dim=trunk[0].attn.head_dim,
            camera_iterations=CAMERA_ITERATIONS,
        )
    heads = [getattr(model, name, None) for name in ("depth_head", "point_head")]
    heads = [h for h in heads if h is not None]
    conv = getattr(getattr(heads[0], "scratch", None), "output_conv1", None) if heads else None
    return ModelShapes(
        num_layers=len(blocks),
        num_heads=attn.num_heads,
        head_dim=attn.head_dim,
        tokens_per_frame=int(aggregator.patch_start_idx) + (height // patch) * (width // patch),
        embed_dim=attn.qkv.in_features,
        image_hw=(height, width),
        dtype=dtype,
        dense_heads=len(heads),
        head_features=getattr(conv, "in_channels", DPT_FEATURES),
        weight_bytes=weight_bytes(model, None if dtype == torch.float32 else dtype) if weights else 0,
        **camera,
    )


@dataclass(frozen=True)
class MemoryPlan:
    """What :func:`plan_memory` chose and what each part costs (bytes, all lanes together).

    Attributes
    ----------
    retention : RetentionOptions
        The retention with the chosen ``mid_capacity`` (the smallest one when ``fits`` is False).
    budget : int
    weights, activations, pool, camera : int
    batch_size : int
    largest : int
        The largest capacity the budget fits (may exceed the chosen one, which ``max_capacity`` bounds, or be
        below 1 when nothing fits).
    fits : bool
        Whether the parts fit the budget; False when even the smallest capacity does not.
    """

    retention: RetentionOptions
    budget: int
    weights: int
    activations: int
    pool: int
    camera: int
    batch_size: int = 1
    largest: int = 0

    @property
    def total(self) -> int:
        return self.weights + self.activations + self.pool + self.camera

    @property
    def fits(self) -> bool:
        return self.total <= self.budget

    def parts(self) -> dict:
        """The parts and the budget as plain ints (for a log)."""
        return {
            "budget": self.budget,
            "weights": self.weights,
            "activations": self.activations,
            "pool": self.pool,
            "camera": self.camera,
            "total": self.total,
        }

    def describe(self) -> str:
        """One line: what was picked and the bytes of each part."""
        r = self.retention
        anchors = f"{r.num_anchors} anchor(s)" + (", first frame kept" if r.keep_first else "")
        lanes = f" for {self.batch_size} lanes" if self.batch_size > 1 else ""
        parts = (
            f"weights {format_bytes(self.weights)} + activations ~{format_bytes(self.activations)} + "
            f"K/V pool {format_bytes(self.pool)} + camera cache {format_bytes(self.camera)} = "
            f"{format_bytes(self.total)} of {format_bytes(self.budget)}"
        )
        if not self.fits:
            return (
                f"a memory budget of {format_bytes(self.budget)}{lanes} cannot fit the model at all: even M="
                f"{r.mid_capacity} with {anchors} needs {parts}"
            )
        bound = f" (the stream's length; the budget fits M={self.largest})" if self.largest > r.mid_capacity else ""
        return f"memory {format_bytes(self.budget)}{lanes}: picked M={r.mid_capacity}{bound} with {anchors}: {parts}"


def plan_memory(
    nbytes,
    model_or_shapes,
    *,
    image_hw=None,
    dtype: torch.dtype = torch.bfloat16,
    batch_size: int = 1,
    retention: RetentionOptions | None = None,
    max_capacity: int | None = None,
    **changes,
) -> MemoryPlan:
    """The largest ``mid_capacity`` whose weights, activations, K/V pool and camera cache fit ``nbytes``.

    Parameters
    ----------
    nbytes : int or str
        The budget (:func:`parse_bytes`: ``8 * 2**30``, ``"8GiB"``, ``"500MB"``).
    model_or_shapes : ModelShapes or StreamVGGT
        A model is read by :func:`streamvggt_shapes` (needs ``image_hw``; ``dtype`` is its compute dtype).
    image_hw : (int, int), optional
        The frame size the model sees; only with a model.
    dtype : torch.dtype
        Only with a model: the stream's compute dtype.
    batch_size : int
        Lanes (streams run together): every part but the weights scales with it.
    retention : RetentionOptions, optional
        Everything but the capacity (anchors, keep_first, recent, policy, ...); default ``RetentionOptions()``.
    max_capacity : int, optional
        The stream's length where it is known: a bank larger than the stream keeps nothing more, so the
        capacity stops there (the budget's own largest is :attr:`MemoryPlan.largest`).
    **changes
        Fields of :class:`RetentionOptions` on top of ``retention`` (``num_anchors=4``); not ``mid_capacity``.

    Returns
    -------
    MemoryPlan
        ``fits`` is False when even the smallest capacity (``max(1, recent)``) does not fit; its retention then
        has that capacity.
    """
    budget = parse_bytes(nbytes)
    check.positive_int("batch_size", batch_size)
    if "mid_capacity" in changes or "is_unbounded" in changes:
        raise ValueError("mid_capacity is what the budget picks: do not pass it (nor is_unbounded) with a budget")
    base = resolve_retention(retention, **changes)
    if base.is_unbounded:
        raise ValueError("retention must be bounded: a memory budget picks mid_capacity, unbounded keeps every frame")
    if isinstance(model_or_shapes, ModelShapes):
        if image_hw is not None:
            raise ValueError("image_hw is part of the ModelShapes: pass it with a model only")
        shapes = model_or_shapes
    else:
        if image_hw is None:
            raise ValueError("image_hw is needed with a model: the tokens per frame follow from the frame size")
        shapes = streamvggt_shapes(model_or_shapes, image_hw, dtype=dtype)
    per_slot = shapes.pool_slot_bytes(batch_size) + shapes.camera_slot_bytes(batch_size)
    fixed = shapes.weight_bytes + activation_bytes(shapes, batch_size)
    other_slots = int(base.keep_first) + base.num_anchors + 1  # first, anchors, and the frame being written
    if max_capacity is not None:
        check.positive_int("max_capacity", max_capacity)
    smallest = max(1, base.recent)
    largest = (budget - fixed) // per_slot - other_slots
    capacity = max(min(largest, max_capacity or largest), smallest)
    slots = other_slots + capacity
    return MemoryPlan(
        retention=dataclasses.replace(base, mid_capacity=int(capacity)),
        budget=budget,
        weights=shapes.weight_bytes,
        activations=activation_bytes(shapes, batch_size),
        pool=slots * shapes.pool_slot_bytes(batch_size),
        camera=slots * shapes.camera_slot_bytes(batch_size),
        batch_size=batch_size,
        largest=int(largest),
    )


def retention_for_memory(nbytes, model_or_shapes, *, say=print, **options) -> RetentionOptions:
    """:func:`plan_memory`'s retention; ``say`` (default ``print``; None for silence) is told what it chose.

    Raises
    ------
    ValueError
        Naming ``nbytes`` when the budget cannot fit the model even with the smallest capacity.
    """
    plan = plan_memory(nbytes, model_or_shapes, **options)
    if not plan.fits:
        raise ValueError(f"nbytes: {plan.describe()}")
    if say is not None:
        say(plan.describe())
    return plan.retention
