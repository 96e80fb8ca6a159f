"""The ``--out`` folder of a command, checked before anything runs: writable, and not holding an earlier run.

:func:`check_writable` refuses an ``--out`` that names a file, lies under a file, or cannot be written (tried
with a temporary file in the nearest folder that exists, which also holds for root, whom permission bits do not
stop). :func:`check_fresh` refuses an ``--out`` that holds files, unless ``--overwrite``; :func:`clear` then
removes what an earlier run wrote there, and refuses to remove anything else (a folder of the user's). Nothing
here creates the folder: the writers do, at their first file (:mod:`fvkv._files`).
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path


def _refuse(command: str, message: str):
    raise SystemExit(f"fvkv {command}: {message}")


def check_writable(out: Path, *, command: str, flag: str = "--out") -> None:
    """Raise ``SystemExit`` (one line naming ``flag``) unless files can be written into folder ``out``."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        _refuse(command, f"{flag} {out} is a file, not a folder")
    existing = out
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        _refuse(command, f"{flag} {out}: {existing} is a file, so no folder can be made under it")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as err:
        reason = err.strerror or type(err).__name__
        _refuse(command, f"{flag} {out}: cannot write in {existing} ({reason.lower()})")


def _is_temporary(path: Path) -> bool:
    """A temporary file of :func:`fvkv._files.atomic_path` (a run that was killed may leave one)."""
    return path.name.startswith(".") and ".tmp" in path.name


def check_fresh(out: Path, *, overwrite: bool, command: str, is_output: Callable[[Path], bool]) -> None:
    """Refuse an ``--out`` that holds files unless ``overwrite``; with it, refuse one holding what ``is_output``
    does not recognise as this command's output (it would be deleted)."""
    out = Path(out)
    if not out.is_dir():
        return
    entries = sorted(out.iterdir())
    if not entries:
        return
    if not overwrite:
        shown = ", ".join(p.name + ("/" if p.is_dir() else "") for p in entries[:4])
        more = f" and {len(entries) - 4} more" if len(entries) > 4 else ""
        _refuse(
            command,
            f"--out {out} holds an earlier run ({shown}{more}): pass --overwrite to replace it, or another --out",
        )
    foreign = [p for p in entries if not (_is_temporary(p) or is_output(p))]
    if foreign:
        _refuse(
            command,
            f"--overwrite would delete {foreign[0]}, which fvkv {command} does not write; "
            f"--out must be a folder of an earlier run (or empty)",
        )


def clear(out: Path) -> None:
    """Remove everything in ``out`` (after :func:`check_fresh` with ``overwrite``); keep the folder."""
    out = Path(out)
    if not out.is_dir():
        return
    for entry in out.iterdir():
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()
