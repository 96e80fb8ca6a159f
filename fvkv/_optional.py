"""Optional dependencies that say why they fail: not installed, or installed and unable to load.

Shared by every part of fvkv with an extra (``fvkv[eval]``'s open3d and opencv, ``fvkv[view]``'s viser and trimesh).
"""

from __future__ import annotations

import re
import sys

# The system packages (Debian/Ubuntu names) that provide the shared libraries open3d and opencv load; a
# minimal Linux image often lacks them, and the import then fails with "<lib>: cannot open shared object file".
SYSTEM_PACKAGES = {
    "libusb-1.0.so.0": "libusb-1.0-0",
    "libGL.so.1": "libgl1",
    "libEGL.so.1": "libegl1",
    "libX11.so.6": "libx11-6",
    "libudev.so.1": "libudev1",
    "libidn2.so.0": "libidn2-0",
    "libgomp.so.1": "libgomp1",
    "libglib-2.0.so.0": "libglib2.0-0",
    "libxcb.so.1": "libxcb1",
}
_LIBRARY = re.compile(r"(lib[\w.+-]*?\.so(?:\.\d+)*)")


class OptionalDependencyError(ImportError, RuntimeError):
    """An optional dependency is not installed or fails to load.

    Both an ``ImportError`` (so ``except ImportError`` fallbacks keep working) and a ``RuntimeError``. The
    message names the module, the extra that installs it, the loader's own message and, when a system
    library is missing, the Debian/Ubuntu package that provides it.
    """


def optional_import(name: str, extra: str = "eval", *, what: str | None = None):
    """Import and return module ``name``, or raise :class:`OptionalDependencyError` saying why not.

    A module can be installed and still fail to load: open3d's binary needs system libraries
    (``libusb-1.0.so.0``, ...), and a missing one raises ``OSError`` or ``ImportError`` from inside the
    package. Both cases, and "not installed", become one clear error, e.g. ``open3d (the fvkv[eval]
    extra) failed to load: libusb-1.0.so.0: cannot open shared object file: No such file or directory;
    on Debian/Ubuntu: apt-get install libusb-1.0-0``.

    Parameters
    ----------
    name : module to import (``"open3d"``, ``"cv2"``)
    extra : the fvkv extra that installs it
    what : how to call the module in the message (default ``name``)
    """
    label = f"{what or name} (the fvkv[{extra}] extra)"
    try:
        # The import statement's own hook (not importlib.import_module), so that whatever a test or an
        # embedding application installs as builtins.__import__ is honoured.
        __import__(name)
        return sys.modules[name]
    except ModuleNotFoundError as err:
        if err.name is not None and err.name != name and not name.startswith(f"{err.name}."):
            # The module is there but one of its own imports is not: a broken installation.
            raise OptionalDependencyError(
                f"{label} failed to load: {err}; reinstall it: pip install --force-reinstall 'fvkv[{extra}]'", name=name
            ) from err
        raise OptionalDependencyError(f"{label} is not installed: pip install 'fvkv[{extra}]'", name=name) from err
    except (ImportError, OSError) as err:
        message = str(err) or type(err).__name__
        raise OptionalDependencyError(f"{label} failed to load: {message}{_system_hint(message)}", name=name) from err


def _system_hint(message: str) -> str:
    """``; on Debian/Ubuntu: apt-get install PKG`` for the missing shared libraries named in ``message``."""
    libraries = list(dict.fromkeys(_LIBRARY.findall(message)))
    if "cannot open shared object file" not in message or not libraries:
        return ""
    known = [SYSTEM_PACKAGES[lib] for lib in libraries if lib in SYSTEM_PACKAGES]
    if known:
        return f"; on Debian/Ubuntu: apt-get install {' '.join(known)}"
    return f"; install the system package that provides {', '.join(libraries)}"
