"""Helpers of the evaluation harness: its optional imports, and the array and choice checks naming the argument.

The optional-import machinery lives in :mod:`fvkv._optional` and the array checks in :mod:`fvkv._arrays` (the view
uses them too); they are re-exported here for the evaluation modules.
"""

from __future__ import annotations

from fvkv._arrays import array, points, to_numpy
from fvkv._optional import SYSTEM_PACKAGES, OptionalDependencyError, optional_import

__all__ = [
    "SYSTEM_PACKAGES",
    "OptionalDependencyError",
    "array",
    "choice",
    "optional_import",
    "points",
    "require_cv2",
    "require_open3d",
    "to_numpy",
]


def require_open3d():
    """Import and return ``open3d``, or raise :class:`OptionalDependencyError` naming the ``fvkv[eval]`` extra."""
    return optional_import("open3d", "eval")


def require_cv2():
    """Import and return ``cv2``, or raise :class:`OptionalDependencyError` naming the ``fvkv[eval]`` extra."""
    return optional_import("cv2", "eval", what="opencv (cv2)")


def choice(name: str, value, allowed) -> str:
    """Check that ``value`` is one of ``allowed``; return it."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}; got {value!r}")
    return value
