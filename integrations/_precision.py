"""The autocast dtype a stream runs under: what ``stream(..., dtype=)`` means, for every host model."""

from __future__ import annotations

import contextlib

import torch

#: What ``dtype`` may name: autocast in bfloat16 or half precision, or ``torch.float32`` for none.
STREAM_DTYPES = (torch.bfloat16, torch.float16, torch.float32)


def check_dtype(dtype) -> None:
    """Raise ``ValueError`` naming ``dtype`` unless it is None or one of :data:`STREAM_DTYPES`."""
    if dtype is not None and dtype not in STREAM_DTYPES:
        raise ValueError(f"dtype must be None or one of {STREAM_DTYPES}, got {dtype!r}")


def autocast_dtype(dtype: torch.dtype | None, device: torch.device) -> torch.dtype | None:
    """Autocast dtype for ``stream(..., dtype=dtype)`` on ``device``, or None for no autocast.

    ``None`` is bf16 on CUDA and no autocast elsewhere (what the host models do); ``torch.float32`` turns
    autocast off on any device.
    """
    check_dtype(dtype)
    if dtype is None:
        return torch.bfloat16 if device.type == "cuda" else None
    return None if dtype == torch.float32 else dtype


def check_heads_dtype(heads_dtype) -> None:
    """Raise ``ValueError`` naming ``heads_dtype`` unless it is None (fp32 heads), bf16 or fp16."""
    if heads_dtype is not None and heads_dtype not in (torch.bfloat16, torch.float16):
        raise ValueError(f"heads_dtype must be None (fp32), torch.bfloat16 or torch.float16, got {heads_dtype!r}")


@contextlib.contextmanager
def strict_fp32():
    """fp32 matrix products and convolutions in full fp32 inside the block (TF32 off for both; torch's default
    runs cuDNN convolutions in TF32): the reference precision of fvkv's numerics checks."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved
