"""fvkv.distributed outside torchrun: every call is local; the round-robin deal covers each item exactly once."""

from __future__ import annotations

import pytest

from fvkv.distributed import barrier, end_distributed, gather_objects, init_distributed, shard


@pytest.mark.parametrize("count, world", [(0, 1), (1, 3), (7, 1), (7, 3), (9, 4)])
def test_shard_deals_every_index_to_exactly_one_rank_round_robin(count, world):
    parts = [shard(count, rank, world) for rank in range(world)]
    assert sorted(i for part in parts for i in part) == list(range(count))
    for rank, part in enumerate(parts):
        assert part == list(range(rank, count, world))


def test_outside_torchrun_nothing_joins_a_group(monkeypatch):
    import torch.distributed as dist

    for env in (None, "1"):
        if env is None:
            monkeypatch.delenv("WORLD_SIZE", raising=False)
        else:
            monkeypatch.setenv("WORLD_SIZE", env)
        assert init_distributed() == (0, 1, False)
    assert not dist.is_initialized()
    assert gather_objects({"frames": 3}, 1) == [{"frames": 3}]
    barrier(1)
    end_distributed(False)  # not joined here: nothing to leave
    assert not dist.is_initialized()
