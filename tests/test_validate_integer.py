"""One integer check for the package: numpy integers pass everywhere, bools and floats fail everywhere."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

from fvkv import _validate as check
from fvkv.diagnostics.metrics import local_mask
from fvkv.eval.sequence import select_frames

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        (dict(value=True, minimum=1), TypeError, r"n must be an int >= 1, got True \(bool\)"),
        (dict(value=2.0, minimum=1), TypeError, r"n must be an int >= 1, got 2.0 \(float\)"),
        (dict(value="3"), TypeError, r"n must be an int, got '3' \(str\)"),
        (dict(value=0, minimum=1), ValueError, r"n must be >= 1, got 0"),
        (dict(value=3, below=3), ValueError, r"n must be in \[0, 3\), got 3"),
        (dict(value=-1, below=3), ValueError, r"n must be in \[0, 3\), got -1"),
        (dict(value=None, minimum=1), TypeError, r"n must be an int >= 1, got None"),
        (dict(value=1.5, minimum=1, allow_none=True), TypeError, r"n must be an int >= 1 or None"),
        (dict(value=2, minimum=3, minimum_is="groups.max() + 1"), ValueError, r"n must be >= groups.max\(\) \+ 1 = 3"),
    ],
)
def test_integer_refuses_naming_the_argument(kwargs, error, message):
    with pytest.raises(error, match=message):
        check.integer("n", **kwargs)


def test_integer_accepts_numpy_integers_and_returns_python_ints():
    for value in (np.int64(4), np.int32(4), np.uint8(4), 4):
        got = check.integer("n", value, minimum=1, below=5)
        assert got == 4 and type(got) is int
    assert check.integer("n", None, allow_none=True) is None
    assert check.positive_int("n", np.int64(2)) == 2


def test_the_sites_that_took_only_int_take_numpy_integers_now():
    # Each refused np.int64 before (isinstance(x, int)); a count read from a numpy array is a numpy integer.
    assert select_frames(10, start=np.int64(1), stride=np.int64(3), max_frames=np.int64(2)) == [1, 4]
    mask = local_mask(torch.tensor([0, 1, 2, 3]), np.int64(3), np.int64(2))
    assert mask.tolist() == [False, False, True, True]
    with pytest.raises(TypeError, match="window must be an int >= 1, got True"):
        local_mask(torch.tensor([0, 1]), 1, True)


def test_no_hand_written_integer_check_is_left():
    """Every integer check goes through fvkv._validate.integer (the bool exclusion written once)."""
    pattern = re.compile(r"isinstance\([^()]*\bbool\)\s*or\s*not\s*isinstance\([^()]*\b(int|numbers\.Integral)\b")
    found = [
        f"{path.relative_to(ROOT)}:{n}"
        for folder in ("fvkv", "integrations", "kernels", "benchmarks")
        for path in sorted((ROOT / folder).rglob("*.py"))
        for n, line in enumerate(path.read_text().splitlines(), 1)
        if pattern.search(line) and path.name != "_validate.py"
    ]
    assert not found, found
