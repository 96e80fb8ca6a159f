"""Cosine distance ``1 - <a_i, b_j>`` of prototypes in Triton, in true fp32 (no tf32).

One program computes a ``[BLOCK_I, BLOCK_J]`` tile of one group as an elementwise product summed over
the head dim, in ``BLOCK_K`` chunks added in order. Every output element is reduced in the same order,
so ``cosine_distance(a)`` is exactly symmetric and duplicate prototypes give exactly equal distances:
the ties that :func:`fvkv.kernels.kcenter.greedy_kcenter` breaks by key stay ties.
"""

# typing.Optional, not `X | None`: torch.library infers op schemas from typing.Optional (as torch itself
# does, see torch/_library/infer_schema.py), and the GPU machine runs an older torch.
from typing import Optional

import torch
import triton
import triton.language as tl

from fvkv.kernels._launch import (
    check_same_device,
    check_tensor,
    device_guard,
    eager_or_registered,
    next_pow2,
    require,
)

#: Elements of the [BLOCK_I, BLOCK_J, BLOCK_K] product: 64 fp32 registers per thread at 4 warps.
_PRODUCT_ELEMS = 8192


@triton.jit
def _cosine_distance_kernel(
    a,
    b,
    out,
    C,
    C2,
    s_ag,
    s_ac,
    s_ad,
    s_bg,
    s_bc,
    s_bd,
    D: tl.constexpr,
    BLOCK_I: tl.constexpr,
    BLOCK_J: tl.constexpr,
    BLOCK_K: tl.constexpr,
):
    # D is a constexpr: the loop bound must be one for the triton 3.6 interpreter under numpy >= 2.4,
    # and the head dim is fixed per model.
    g = tl.program_id(0).to(tl.int64)
    i = tl.program_id(1) * BLOCK_I + tl.arange(0, BLOCK_I)
    j = tl.program_id(2) * BLOCK_J + tl.arange(0, BLOCK_J)
    a_rows = a + g * s_ag + i.to(tl.int64)[:, None] * s_ac
    b_rows = b + g * s_bg + j.to(tl.int64)[:, None] * s_bc
    acc = tl.zeros([BLOCK_I, BLOCK_J], dtype=tl.float32)
    for k0 in range(0, D, BLOCK_K):
        k = k0 + tl.arange(0, BLOCK_K)
        a_t = tl.load(a_rows + k[None, :] * s_ad, mask=(i < C)[:, None] & (k < D)[None, :], other=0.0)
        b_t = tl.load(b_rows + k[None, :] * s_bd, mask=(j < C2)[:, None] & (k < D)[None, :], other=0.0)
        # Elementwise fp32 products and a sum, not tl.dot: exact fp32 (no tf32) on every GPU, no bf16
        # dot in the interpreter, and the same reduction order for every (i, j).
        prod = a_t.to(tl.float32)[:, None, :] * b_t.to(tl.float32)[None, :, :]
        acc += tl.sum(prod, axis=2)
    dst = out + g * C * C2 + i.to(tl.int64)[:, None] * C2 + j[None, :]
    tl.store(dst, 1.0 - acc, mask=(i < C)[:, None] & (j < C2)[None, :])


def _cosine_distance_launch(a: torch.Tensor, b: Optional[torch.Tensor]) -> torch.Tensor:  # noqa: UP045
    b = a if b is None else b
    G, C, D = a.shape
    C2 = b.shape[1]
    out = torch.empty((G, C, C2), dtype=torch.float32, device=a.device)
    if out.numel() == 0:
        return out
    block_j = min(16, next_pow2(C2))
    block_i = min(64, next_pow2(C))
    block_k = min(next_pow2(D), max(1, _PRODUCT_ELEMS // (block_i * block_j)), 64)
    grid = (G, triton.cdiv(C, block_i), triton.cdiv(C2, block_j))
    with device_guard(a):
        _cosine_distance_kernel[grid](
            a,
            b,
            out,
            C,
            C2,
            *a.stride(),
            *b.stride(),
            D=D,
            BLOCK_I=block_i,
            BLOCK_J=block_j,
            BLOCK_K=block_k,
        )
    return out


_cosine_distance_op = torch.library.custom_op("fvkv::cosine_distance", _cosine_distance_launch, mutates_args=())


@_cosine_distance_op.register_fake
def _(a, b):
    c2 = a.shape[1] if b is None else b.shape[1]
    return a.new_empty((a.shape[0], a.shape[1], c2), dtype=torch.float32)


def cosine_distance(a: torch.Tensor, b: Optional[torch.Tensor] = None) -> torch.Tensor:  # noqa: UP045
    """The Triton launcher of :func:`fvkv.ops.cosine_distance` (documented and validated there). One launch.

    ``a [G, C, D]``, ``b [G, C2, D]`` (default ``a``) -> ``[G, C, C2]`` float32. Checks only what keeps the
    kernel in bounds (ranks, ``b``'s G and D, one device), from metadata: no host synchronisation.
    """
    check_tensor("a", a, ndim=3)
    if b is not None:
        check_tensor("b", b, ndim=3)
        check_same_device(a=a, b=b)
        require(
            b.shape[0] == a.shape[0] and b.shape[2] == a.shape[2],
            f"b must have shape [{a.shape[0]}, *, {a.shape[2]}], got {list(b.shape)}",
        )
    return eager_or_registered(_cosine_distance_op, _cosine_distance_launch, a)(a, b)
