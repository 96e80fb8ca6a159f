"""``--memory BYTES`` of ``fvkv stream``: the retention's ``mid_capacity`` picked from a budget, before the model
is built (from the model's skeleton on the meta device and the inputs' first frames).

:func:`plan_for_args` prints what it picked; when the budget cannot fit the model at all it warns (on stderr,
before the stream starts) and the run goes on with the smallest capacity, which may then run out of memory.
"""

from __future__ import annotations

import argparse
import sys


def compute_dtype(device):
    """What the stream's caches store on ``device``: bf16 under StreamVGGT's CUDA autocast, fp32 elsewhere."""
    import torch

    from fvkv.integrations._precision import autocast_dtype

    return autocast_dtype(None, device) or torch.float32


def plan_for_args(
    args: argparse.Namespace, retention, skeleton, device, frame_sizes, lengths=(), *, command: str = "stream"
):
    """The :class:`fvkv.memory.MemoryPlan` of ``--memory`` (None without it); says what it picked.

    Parameters
    ----------
    args : argparse.Namespace
        With ``memory`` (bytes or None) and ``lanes``.
    retention : RetentionOptions
        The other retention flags (anchors, recent, ...): the plan keeps them.
    skeleton : torch.nn.Module
        The model (the meta device will do): its shapes and weights.
    device : torch.device
    frame_sizes : list of (int, int) or None
        The first frame's size of each input; None for a live source (not opened twice).
    lengths : list of int or None
        Each input's frame count where known: the capacity stops at the longest (when all are known).
    """
    if getattr(args, "memory", None) is None:
        return None
    from fvkv.memory import plan_memory

    known = [size for size in frame_sizes if size is not None]
    if len(known) != len(frame_sizes) or not known:
        raise SystemExit(
            f"fvkv {command}: --memory needs each input's frame size before the stream starts, which a camera or "
            "stream URL does not give; pass --mid-capacity for it"
        )
    # Inputs of several sizes run group by group: the largest frame bounds every group's memory.
    image_hw = max(known, key=lambda hw: hw[0] * hw[1])
    try:
        plan = plan_memory(
            args.memory,
            skeleton,
            image_hw=image_hw,
            dtype=compute_dtype(device),
            batch_size=args.lanes or 1,
            retention=retention,
            max_capacity=max(lengths) if lengths and None not in lengths else None,
        )
    except ValueError as err:
        raise SystemExit(f"fvkv {command}: --memory: {err}") from None
    if plan.fits:
        print(f"fvkv {command}: {plan.describe()}", flush=True)
    else:
        print(
            f"fvkv {command}: warning: {plan.describe()}; running with M={plan.retention.mid_capacity} anyway",
            file=sys.stderr,
            flush=True,
        )
    return plan
