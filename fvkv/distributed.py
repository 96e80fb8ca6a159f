"""Running under ``torchrun``: the process group, how work is dealt over ranks, and what ranks exchange.

The evaluation runner and ``fvkv stream`` over many inputs share these: each rank takes the items whose index is
its rank modulo the world size, and results (small CPU objects) are gathered with gloo, which also runs on
CPU-only hosts. Outside ``torchrun`` (``WORLD_SIZE`` unset or 1) nothing joins a group and every call is local.
``torch.distributed`` is imported inside the functions only.
"""

from __future__ import annotations

import os


def init_distributed() -> tuple[int, int, bool]:
    """``(rank, world_size, created)``: join the ``torchrun`` process group (gloo) when ``WORLD_SIZE`` > 1.

    ``created`` says whether the group was joined here: the caller then ends it (:func:`end_distributed`).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, False
    import torch.distributed as dist

    created = False
    if not dist.is_initialized():
        # gloo: the gathered objects are small CPU results, and gloo also runs on CPU-only hosts.
        dist.init_process_group(backend="gloo", init_method="env://")
        created = True
    return dist.get_rank(), dist.get_world_size(), created


def end_distributed(created: bool) -> None:
    """Leave the process group when :func:`init_distributed` joined it (``created``); else nothing."""
    if created:
        import torch.distributed as dist

        dist.destroy_process_group()


def shard(count: int, rank: int, world: int) -> list[int]:
    """The indices of ``count`` items that ``rank`` of ``world`` runs: round-robin (``index % world == rank``)."""
    return [i for i in range(count) if i % world == rank]


def barrier(world: int) -> None:
    """Wait for every rank (nothing to wait for when ``world`` is 1)."""
    if world > 1:
        import torch.distributed as dist

        dist.barrier()


def gather_objects(value, world: int) -> list:
    """Every rank's ``value``, in rank order, on every rank (``[value]`` when ``world`` is 1).

    An all-gather rather than a gather: every rank learns of a failure elsewhere and can stop too.
    """
    if world == 1:
        return [value]
    import torch.distributed as dist

    gathered = [None] * world
    dist.all_gather_object(gathered, value)
    return gathered
