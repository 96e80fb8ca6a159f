"""Optional dependencies in tests: skip with the loader's own message when a module is absent or fails to load.

``pytest.importorskip`` skips only when the module is not installed (under pytest 9, only on
``ModuleNotFoundError``): an installed open3d whose binary cannot load ``libusb-1.0.so.0`` raises ``OSError``
or ``ImportError`` at collection and ends the session with errors and no test run. :func:`require` goes
through :func:`fvkv._optional.optional_import` instead and turns any failure into a skip whose reason is the
message a user would see (what failed, the extra, the missing system library and its package).
"""

from __future__ import annotations

import pytest

from fvkv._optional import OptionalDependencyError, optional_import


def require(name: str, extra: str = "eval", *, what: str | None = None):
    """Return module ``name``, or skip (the module, or the calling test) with the reason it cannot be imported."""
    try:
        return optional_import(name, extra, what=what)
    except OptionalDependencyError as err:
        pytest.skip(str(err), allow_module_level=True)
