"""Host-side helpers shared by the kernel launchers: metadata checks, device guards, layout collapsing.

The launchers are trusted: :mod:`fvkv.ops` validates every argument of a public op once, and the launchers
check only what keeps a kernel inside its tensors (ranks and sizes that address memory, devices, layouts
and strides the kernel assumes, the size limits of what one program holds in registers).

Kernel convention: a block mask is combined with a scalar condition as ``tl.where(flag, mask, False)``,
never ``mask & flag``: the Triton 3.9 interpreter (CI's) rejects the broadcast result as a load/store mask.

Everything here reads tensor metadata only (shape, stride, dtype, device), never tensor data, so the
launchers stay free of host-device synchronisation and can run inside CUDA-graph capture.
"""

import contextlib

import torch

from fvkv import _validate
from fvkv._validate import FLOAT_DTYPES, INDEX_DTYPES, require, same_device  # noqa: F401 (re-exported)

#: Bytes one program of the copy kernels moves: 16 KiB is 8 in-flight 16-byte vectors per thread at
#: 4 warps, enough to cover DRAM latency without starving occupancy.
COPY_TILE_BYTES = 16384

_BITS = {1: torch.uint8, 2: torch.int16, 4: torch.int32, 8: torch.int64}


def check_tensor(name: str, value, *, ndim: int | None = None, dtypes=None) -> torch.Tensor:
    """Check type, rank and dtype of a launcher argument, naming it in the error (fvkv._validate.tensor)."""
    return _validate.tensor(name, value, ndim=ndim, dtypes=dtypes)


#: One device check for the ops and the launchers.
check_same_device = same_device


def eager_or_registered(op, launch, like: torch.Tensor):
    """The registered custom ``op``, or its body ``launch`` for a plain eager call on tensors like ``like``.

    Eager calls skip the dispatcher: calling a custom op costs host time that grows with its argument count
    (most of an eager ``end_frame``'s host time, with its 15 arguments), often more than its kernel takes on
    the GPU. ``torch.compile`` needs the op to trace the call, and meta or fake tensors (a tensor subclass)
    need it for its fake implementation.
    """
    plain = type(like) is torch.Tensor and like.device.type != "meta"
    return launch if plain and not torch.compiler.is_compiling() else op


def device_guard(t: torch.Tensor):
    """Make ``t``'s GPU current while launching (Triton launches on the current device)."""
    return torch.cuda.device(t.device) if t.is_cuda else contextlib.nullcontext()


def as_bits(t: torch.Tensor) -> torch.Tensor:
    """Reinterpret ``t`` as the integer dtype of the same width (a view: no copy).

    The copy kernels move bits, so every dtype (bool, fp8, complex halves...) is copied exactly and
    the interpreter never has to convert bfloat16.
    """
    if t.dtype in _BITS.values():
        return t
    bits = _BITS.get(t.element_size())
    require(bits is not None, f"cannot copy elements of dtype {t.dtype} ({t.element_size()} bytes)")
    return t.view(bits)


def collapse_block(shape, *strides):
    """Merge adjacent block dimensions that are contiguous with each other in *every* tensor.

    Parameters
    ----------
    shape : sequence of int
        Block shape shared by all tensors.
    *strides : sequence of int
        One stride list per tensor, same length as ``shape``.

    Returns
    -------
    list of (int, tuple of int)
        ``(size, per-tensor strides)`` from outermost to innermost, at least one entry; size-1
        dimensions are dropped because their stride never matters.
    """
    merged: list[tuple[int, tuple[int, ...]]] = []
    for i, size in enumerate(shape):
        if size == 1:
            continue
        dim_strides = tuple(s[i] for s in strides)
        if merged and all(outer == inner * size for outer, inner in zip(merged[-1][1], dim_strides)):
            merged[-1] = (merged[-1][0] * size, dim_strides)
        else:
            merged.append((size, dim_strides))
    return merged or [(1, tuple(1 for _ in strides))]


def block_geometry(name: str, shape, *strides, max_dims: int = 3):
    """Describe a block as ``[R0, R1, W]`` rows for the tiled copy helper (see ``paged._copy_tile``).

    Returns
    -------
    tuple
        ``(R0, R1, W, per-tensor (s0, s1, sw))``; ``R0 * R1`` rows of ``W`` elements.
    """
    dims = collapse_block(shape, *strides)
    require(
        len(dims) <= max_dims,
        f"{name}: a block of shape {list(shape)} with these strides needs {len(dims)} strided "
        f"dimensions, the copy kernels handle {max_dims}; pass a contiguous tensor",
    )
    dims = [(1, tuple(0 for _ in strides))] * (max_dims - len(dims)) + dims
    (r0, st0), (r1, st1), (w, stw) = dims
    per_tensor = tuple((st0[t], st1[t], stw[t]) for t in range(len(strides)))
    return r0, r1, w, per_tensor


def copy_tiles(rows: int, width: int, itemsize: int):
    """Tile ``[BLOCK_R, BLOCK_W]`` of about COPY_TILE_BYTES and the tile counts for ``rows x width``.

    Returns
    -------
    tuple of int
        ``(BLOCK_R, BLOCK_W, tiles per block, tiles along W)``.
    """
    elems = max(1, COPY_TILE_BYTES // itemsize)
    block_w = min(next_pow2(width), elems)
    block_r = min(next_pow2(rows), max(1, elems // block_w))
    tiles_w = -(-width // block_w)
    tiles = -(-rows // block_r) * tiles_w
    return block_r, block_w, tiles, tiles_w


def next_pow2(n: int) -> int:
    """Smallest power of two >= ``n`` (>= 1)."""
    return 1 << max(0, int(n) - 1).bit_length()
