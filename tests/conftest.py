"""Test-wide settings, and the ``--skip-budget FILE`` option (tests/_skip_budget.py; .ci/run passes it)."""

import torch

from tests._skip_budget import pytest_addoption, pytest_configure  # noqa: F401 (hooks: pytest finds them here)

# The cache's CPU ops are tiny: intra-op threads only add wake-up latency, which stalls badly when the
# two CI cores are shared. One thread keeps the suite fast and its timing-free results unchanged.
torch.set_num_threads(1)
