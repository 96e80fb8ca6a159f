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


def write_test_checkpoint(path):
    """A checkpoint of the protocol test model (``tests.fake_streamvggt``): what ``fvkv stream`` checks before it
    builds the model (names and shapes) accepts it when the test stands that model in for StreamVGGT."""
    import torch

    from tests.fake_streamvggt import FakeStreamVGGT

    torch.save(FakeStreamVGGT().state_dict(), path)
    return path
