"""Backend choice for the ops and the cache: Triton kernels or the pure-torch reference.

``"auto"`` picks Triton for CUDA tensors when triton imports, else torch; the ``FVKV_BACKEND``
environment variable (``torch`` | ``triton``) overrides the argument. An explicitly requested backend
that cannot run raises; an automatic choice falls back silently. ``TRITON_INTERPRET=1`` lets the
Triton kernels run on CPU tensors (this is how CI tests them).
"""

from __future__ import annotations

import importlib.util
import os

import torch

BACKENDS = ("auto", "triton", "torch")


# A module global rather than functools.lru_cache: torch.compile (torch 2.11) traces through lru_cache and
# refuses importlib's find_spec, while a global that an eager call has set reads as a constant under it.
_triton_found: bool | None = None


def triton_available() -> bool:
    """Whether ``triton`` can be imported (checked once per process, without importing it)."""
    global _triton_found
    if _triton_found is None:
        _triton_found = importlib.util.find_spec("triton") is not None
    return _triton_found


def triton_interpreting() -> bool:
    """Whether the Triton interpreter is on (``TRITON_INTERPRET=1``): kernels then run on CPU tensors."""
    return os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")


def resolve_backend(requested: str, device: torch.device | str, unsupported: str | None = None) -> str:
    """The backend that will run for tensors on ``device``.

    Parameters
    ----------
    requested : str
        ``"auto"``, ``"triton"`` or ``"torch"``; ``FVKV_BACKEND`` overrides it when set.
    device : torch.device or str
        Where the tensors live.
    unsupported : str, optional
        Why the Triton kernels cannot take these inputs (None: they can). ``"auto"`` then picks torch;
        an explicit ``"triton"`` raises ``ValueError`` with this reason.

    Returns
    -------
    str
        ``"triton"`` or ``"torch"``.
    """
    env = os.environ.get("FVKV_BACKEND", "").strip().lower()
    if env:
        if env not in BACKENDS:
            raise ValueError(f"FVKV_BACKEND must be one of {BACKENDS}, got {env!r}")
        requested = env
    if requested not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {requested!r}")
    if requested == "torch":
        return "torch"
    device = torch.device(device)
    if requested == "triton":
        if not triton_available():
            raise RuntimeError("backend='triton' was requested but triton is not installed")
        if not (device.type == "cuda" or triton_interpreting()):
            raise RuntimeError(
                f"backend='triton' was requested for tensors on {device}; Triton needs CUDA tensors "
                "(or TRITON_INTERPRET=1 to run its interpreter on the CPU)"
            )
        if unsupported is not None:
            raise ValueError(f"backend='triton' cannot take these inputs: {unsupported}")
        return "triton"
    return "triton" if (device.type == "cuda" and unsupported is None and triton_available()) else "torch"
