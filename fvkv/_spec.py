"""The selection contract shared by the torch path and the fused Triton ``end_frame``: one place, no fvkv imports.

Everything both implementations of frame selection must agree on lives here, so that neither copies a
number from the other: the tier codes of a slot, the policy codes the kernel branches on, the constants of
the counter-based hash of the ``random`` policy, the newest-frame reserve, and the kernels' size limits.
This module sits at the bottom of the import graph: it imports nothing of fvkv (only the standard library),
so the kernels (``fvkv.kernels``) and the caches both read it without a layer sitting above the other.
"""

from __future__ import annotations

import enum


class Tier(enum.IntEnum):
    """What a pool slot holds (stored as int8 in the selection state's ``slot_tier``)."""

    EMPTY = 0
    FIRST = 1
    ANCHOR = 2
    MID = 3


class PolicyCode(enum.IntEnum):
    """The branch of the fused selection kernel that runs a mid-term policy (``fvkv.policies`` maps names)."""

    KCENTER = 0
    FIFO = 1
    RANDOM = 2
    TEMPORAL = 3


#: The counter-based 32-bit hash of the ``random`` policy: ``x = ((x >> 16) ^ x) * HASH_MUL`` twice, masked.
HASH_MASK32 = 0xFFFFFFFF
HASH_MUL = 0x45D9F3B
#: Multiplier of the frame counter before it is mixed with the seed (the golden ratio in 32 bits).
HASH_GOLDEN = 0x9E3779B1

#: Widest head the segment-mean kernels take: they hold a row of D fp32 accumulators per thread block.
SEGMENT_MEAN_MAX_HEAD_DIM = 256
#: Most candidates one greedy k-center program holds in registers.
KCENTER_MAX_CANDIDATES = 1024


def protected_newest(recent: int) -> int:
    """How many of the newest mid-term candidates no policy may evict: the ``recent`` reserve, at least 1.

    The newest frame is always protected, so that a frame never leaves in the step it arrives.
    """
    return max(int(recent), 1)


def head_dim_unsupported(head_dim: int) -> str | None:
    """Why the Triton segment mean (and so the fused ``end_frame``) cannot take this head dim (None: it can)."""
    if head_dim > SEGMENT_MEAN_MAX_HEAD_DIM:
        return f"head dim {head_dim} > {SEGMENT_MEAN_MAX_HEAD_DIM} (the segment-mean kernels' limit)"
    return None


#: Most slots per layer and stream the fused Triton ``end_frame`` takes: one program holds the group's
#: ``BLOCK_P x BLOCK_P`` distance tile (``BLOCK_P = next_pow2(P)``) and a ``BLOCK_P x BLOCK_D`` prototype tile in
#: registers; at 128 slots that is 64 KiB of fp32 distances per program, past which it spills (or exceeds
#: Triton's block size). Larger pools run the torch path under ``backend="auto"``.
END_FRAME_MAX_SLOTS = 128


def end_frame_slots_unsupported(num_slots: int) -> str | None:
    """Why the fused Triton ``end_frame`` cannot take a pool of ``num_slots`` slots (None: it can)."""
    if num_slots > END_FRAME_MAX_SLOTS:
        return (
            f"{num_slots} slots per layer and stream > {END_FRAME_MAX_SLOTS} (END_FRAME_MAX_SLOTS, the fused "
            "end_frame kernel's limit: it holds a slots x slots distance tile in registers)"
        )
    return None
