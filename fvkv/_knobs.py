"""A knob declared once: a dataclass field that carries its bounds, command-line flag, metavar and help.

:func:`knob` makes the field (its default plus a :class:`Knob` in the field's metadata); :func:`knobs_of`
reads them back. The options class validates its bounds from them and every command line (``fvkv`` commands,
benchmarks) builds its flags from them, so a knob's spelling, bounds and meaning are written in one place.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

_KEY = "fvkv.knob"


@dataclass(frozen=True)
class Knob:
    """What a field means to a user, beside its default.

    Attributes
    ----------
    name : str
        The field's name (filled in by :func:`knobs_of`).
    help : str
        One line for ``--help``.
    flag : str or None
        The one command-line spelling (``"--mid-capacity"``); None: no command offers it.
    metavar : str or None
        The value's name in ``--help`` (``"M"``).
    minimum : int or None
        Smallest value of an integer knob (checked by the options class and by the flag's parser).
    choices : tuple of str or None
        The values a text knob accepts.
    """

    name: str
    help: str
    flag: str | None = None
    metavar: str | None = None
    minimum: int | None = None
    choices: tuple[str, ...] | None = None

    @property
    def key(self) -> str:
        """The flag without its dashes, as commands name it (``"--mid-capacity"`` -> ``"mid_capacity"``)."""
        if self.flag is None:
            raise ValueError(f"{self.name} has no command-line flag")
        return self.flag.lstrip("-").replace("-", "_")


def knob(default, help: str, *, flag=None, metavar=None, minimum=None, choices=None):
    """A dataclass field with ``default`` whose metadata holds a :class:`Knob` (see its attributes)."""
    meta = Knob(name="", help=help, flag=flag, metavar=metavar, minimum=minimum, choices=choices)
    return dataclasses.field(default=default, metadata={_KEY: meta})


def knobs_of(cls) -> tuple[Knob, ...]:
    """The :class:`Knob` of every field of the dataclass ``cls`` declared with :func:`knob`, in field order."""
    return tuple(
        dataclasses.replace(f.metadata[_KEY], name=f.name) for f in dataclasses.fields(cls) if _KEY in f.metadata
    )
