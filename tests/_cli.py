"""Helpers for tests of the ``fvkv`` command line."""

from __future__ import annotations

import re


def assert_user_error(capsys, argv: list[str], match: str) -> str:
    """Run ``fvkv argv`` in-process: it must end with status 2 and one stderr line matching ``match``."""
    from fvkv.cli import main

    capsys.readouterr()
    status = main(argv)
    err = capsys.readouterr().err
    assert status == 2, (status, err)
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines and re.search(match, lines[-1]), err
    return lines[-1]
