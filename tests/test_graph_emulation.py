"""The CPU emulation of CUDA graphs (``tests/_graph_emulation.py``) behaves as a capture and replays do."""

from __future__ import annotations

import pytest
import torch

from fvkv import _pooled
from tests._graph_emulation import RecordedGraph, emulated_cuda_graphs


def test_a_capture_runs_nothing_and_replays_bake_the_host_values_of_the_capture():
    state, image, host = torch.zeros(3), torch.zeros(3), {"scale": 1.0}

    def step():
        state.add_(image * host["scale"] + 1)  # a host scalar handed to an op
        tail = state[1:]  # a view: replays see the state through it
        return {"out": torch.cat([tail, image]), "tail": tail}

    with emulated_cuda_graphs():
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, pool=torch.cuda.graph_pool_handle()):
            out = step()
    assert torch.equal(state, torch.zeros(3))  # the capture left what existed before it as it was
    image.fill_(2.0)  # a static input, written before the replay
    host["scale"] = 10.0  # a host value changed after the capture: the replay keeps the capture's
    graph.replay()
    assert torch.equal(state, torch.full((3,), 3.0))
    assert torch.equal(out["out"], torch.tensor([3.0, 3.0, 2.0, 2.0, 2.0])) and torch.equal(out["tail"], state[1:])
    graph.replay()
    assert torch.equal(state, torch.full((3,), 6.0))


def test_a_read_back_inside_a_capture_raises_and_caches_see_a_capture():
    graph = RecordedGraph()
    graph.begin()
    try:
        assert _pooled._capturing(torch.device("cpu"))
        with pytest.raises(RuntimeError, match="reads a tensor back"):
            bool(torch.ones(2).sum() > 0)
    finally:
        graph.end()
    assert not _pooled._capturing(torch.device("cpu"))
