"""Test-wide settings."""

import torch

# The cache's CPU ops are tiny: intra-op threads only add wake-up latency, which stalls badly when the
# two CI cores are shared. One thread keeps the suite fast and its timing-free results unchanged.
torch.set_num_threads(1)
