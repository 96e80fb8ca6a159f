"""Output files that are whole or absent: every file fvkv writes goes through :func:`atomic_path`.

A writer writes to a temporary name in the destination's own folder (``.NAME.PID.N.tmpSUFFIX``, hidden, with
the final suffix so that tools choosing a format by it, matplotlib or open3d, still do) and the file is renamed
to its final name only once it was written without an error (``os.replace``: atomic on one file system). A
failed or interrupted write removes its temporary file, so a reader never sees half a file under the final
name. The destination's folder is made when the first file goes into it (no empty folders before that).

Process crashes (a kill) may leave a hidden temporary file, never a partial file under the final name. The
files are not fsynced: whole-or-absent holds against a failing or interrupted process, not a power loss.
"""

from __future__ import annotations

import itertools
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_COUNTER = itertools.count()


@contextmanager
def atomic_path(path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed to ``path`` when the block ends without an error.

    Parameters
    ----------
    path : str or Path
        The final name. Its folder is created if missing.

    Yields
    ------
    Path
        Where to write (same folder, same suffix). Removed if the block raises (or is interrupted).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{next(_COUNTER)}.tmp{path.suffix}")
    try:
        yield tmp
        if not tmp.exists():
            raise OSError(f"nothing was written to {path}")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def open_atomic(path, mode: str = "w", **kwargs):
    """``open(path, mode)`` through :func:`atomic_path`: the file appears under ``path`` once it is closed whole.

    ``mode`` is ``"w"`` or ``"wb"`` (optionally with ``"t"``); ``kwargs`` go to ``open`` (``newline``, ...).
    """
    if mode not in ("w", "wb", "wt"):
        raise ValueError(f"mode must be 'w', 'wt' or 'wb', got {mode!r}")
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as f:
        yield f


def write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` whole or not at all; return ``Path(path)``."""
    with open_atomic(path, "w", encoding="utf-8") as f:
        f.write(text)
    return Path(path)


def write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` whole or not at all; return ``Path(path)``."""
    with open_atomic(path, "wb") as f:
        f.write(data)
    return Path(path)


def write_json(path, obj, **dumps_options) -> Path:
    """``json.dumps(obj, **dumps_options)`` to ``path``, whole or not at all (the text is made before the file)."""
    return write_text(path, json.dumps(obj, **dumps_options))


def save_npy(path, array) -> Path:
    """``numpy.save`` to ``path`` (which should end in ``.npy``), whole or not at all."""
    import numpy as np

    with open_atomic(path, "wb") as f:
        np.save(f, array)
    return Path(path)


def save_figure(fig, path, **savefig_options) -> Path:
    """``fig.savefig`` to ``path`` (the format from its suffix), whole or not at all."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, **savefig_options)
    return path
