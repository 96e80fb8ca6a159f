"""Small argument checks shared by the ops and the cache; each names the argument it rejects."""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import torch

FLOAT_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
INDEX_DTYPES = (torch.int64, torch.int32)


def require(condition: bool, message: str) -> None:
    """Raise ``ValueError(message)`` unless ``condition``."""
    if not condition:
        raise ValueError(message)


def tensor(
    name: str,
    value,
    *,
    ndim: int | None = None,
    dtypes: Sequence[torch.dtype] | None = None,
    device: torch.device | None = None,
) -> torch.Tensor:
    """Check that ``value`` is a tensor of the given rank, dtype and device; return it."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    if ndim is not None and value.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {tuple(value.shape)}")
    if dtypes is not None and value.dtype not in dtypes:
        allowed = ", ".join(str(d).replace("torch.", "") for d in dtypes)
        raise ValueError(f"{name} must have dtype in ({allowed}), got {value.dtype}")
    if device is not None and value.device != torch.device(device):
        raise ValueError(f"{name} must be on {device}, got {value.device}")
    return value


def shape(name: str, value: torch.Tensor, expected: Sequence[int | None]) -> None:
    """Check ``value.shape`` against ``expected`` (``None`` matches any size)."""
    ok = value.dim() == len(expected) and all(e is None or s == e for s, e in zip(value.shape, expected))
    if not ok:
        want = "[" + ", ".join("*" if e is None else str(e) for e in expected) + "]"
        raise ValueError(f"{name} must have shape {want}, got {list(value.shape)}")


def same_device(**named: torch.Tensor) -> None:
    """Check that all given tensors are on one device."""
    devices = {name: t.device for name, t in named.items() if t is not None}
    if len(set(devices.values())) > 1:
        listed = ", ".join(f"{n} on {d}" for n, d in devices.items())
        raise ValueError(f"tensors must be on one device: {listed}")


def integer(
    name: str,
    value,
    *,
    minimum: int | None = None,
    below: int | None = None,
    allow_none: bool = False,
    minimum_is: str | None = None,
) -> int | None:
    """Check that ``value`` is an integer in range; return it as a Python ``int`` (None where ``allow_none``).

    The one integer check of fvkv: any ``numbers.Integral`` (numpy integers included) but never a ``bool``.

    Parameters
    ----------
    name : str
        The argument, as the messages name it.
    minimum : int, optional
        Smallest value allowed.
    below : int, optional
        Values must be smaller: the half-open range ``[minimum, below)``, ``minimum`` 0 when not given.
    allow_none : bool
        Accept None (returned as is).
    minimum_is : str, optional
        What ``minimum`` stands for, for the messages (``"groups.max() + 1"``).

    Raises
    ------
    TypeError
        ``value`` is not an integer (a bool, a float, a string, ...).
    ValueError
        ``value`` is out of range.
    """
    if value is None and allow_none:
        return None
    low = 0 if minimum is None and below is not None else minimum
    if below is not None:
        wanted = f"in [{low}, {below})"
    elif low is not None:
        wanted = f">= {minimum_is} = {low}" if minimum_is else f">= {low}"
    else:
        wanted = ""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        what = " ".join(filter(None, ("an int", wanted, "or None" if allow_none else "")))
        raise TypeError(f"{name} must be {what}, got {value!r} ({type(value).__name__})")
    value = int(value)
    if (low is not None and value < low) or (below is not None and value >= below):
        raise ValueError(f"{name} must be {wanted}, got {value}")
    return value


def positive_int(name: str, value, *, minimum: int = 1) -> int:
    """Check that ``value`` is an integer >= ``minimum`` (not a bool); return it as an ``int`` (see :func:`integer`)."""
    return integer(name, value, minimum=minimum)


def device(name: str, value) -> torch.device:
    """Check that ``value`` names a device tensors can be made on here; return it as a ``torch.device``.

    An unknown device string, or a CUDA device on a machine without CUDA (or without that GPU), is a
    ``ValueError`` naming the argument, not torch's ``RuntimeError`` or ``AssertionError`` from deep inside.
    """
    if isinstance(value, bool) or not isinstance(value, (str, torch.device, int)):
        raise TypeError(
            f"{name} must be a torch.device or a device string such as 'cpu' or 'cuda', got {type(value).__name__}"
        )
    try:
        dev = torch.device(value)
    except (RuntimeError, ValueError, TypeError) as err:
        raise ValueError(f"{name}={value!r} is not a device ({err})") from None
    if dev.type == "cpu":
        return dev
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch is a CPU build" if torch.version.cuda is None else "torch finds no GPU"
            raise ValueError(f"{name}={value!r}: CUDA is not available ({why}); use device='cpu'")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"{name}={value!r}: CUDA is not available for GPU {dev.index} "
                f"(this machine has {torch.cuda.device_count()})"
            )
        return dev
    try:  # another backend (mps, xpu, ...): usable if a tensor can be made there
        torch.empty(0, device=dev)
    except Exception as err:  # noqa: BLE001 - each backend fails in its own way; the message says how
        raise ValueError(
            f"{name}={value!r} cannot hold tensors here ({type(err).__name__}: "
            f"{str(err).splitlines()[0] if str(err) else ''})"
        ) from None
    return dev


def device_for(model, value, name: str = "device") -> torch.device:
    """``value`` checked as by :func:`device`, or where ``model``'s parameters live when it is None."""
    return device(name, value) if value is not None else next(model.parameters()).device


def finite(name: str, value: torch.Tensor) -> None:
    """Raise ``ValueError`` naming the argument if ``value`` holds NaN or inf (reads a flag back: a host sync)."""
    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
        raise ValueError(f"{name} contains NaN or inf")
