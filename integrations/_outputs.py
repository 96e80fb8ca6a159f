"""The per-frame predictions the adapters' ``stream()`` functions can yield, and the check of what is asked."""

from __future__ import annotations

from collections.abc import Iterable

#: Every prediction a ``stream()`` can yield (LingBot-Map's ``world_points`` needs its point head).
OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def check_outputs(outputs) -> None:
    """Raise ``ValueError`` naming the entries of ``outputs`` that are not among :data:`OUTPUTS` (``TypeError``
    unless it is a collection of names: a lone string would be read letter by letter)."""
    if isinstance(outputs, str) or not isinstance(outputs, Iterable):
        raise TypeError(f"outputs must be a tuple of names from {OUTPUTS}, got {outputs!r}")
    unknown = sorted(set(outputs) - set(OUTPUTS))
    if unknown:
        raise ValueError(f"outputs {unknown} are not among {OUTPUTS}")
