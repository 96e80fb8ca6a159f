"""CUDA-graph capture and replay, emulated on the CPU: the recorded aten ops rerun, and no Python does.

A recording runs code under a ``TorchDispatchMode`` that logs every aten op it dispatches, with its arguments as
they were: tensors by identity, everything else (shapes, indices, scalars the host computed) by value. A replay
reruns exactly that list, writing each op's fresh results into the tensors the recording returned, so later ops
and the caller read them where a graph's static outputs would be. As on a GPU:

- a replay runs none of the recorded code's Python, and every host value handed to an op is the recording's;
- the recording leaves the tensors that existed before it as they were (each one an op writes is saved before
  the first write and put back at the end), as a capture, which runs no kernel, does;
- an op that reads a tensor's value back to the host inside the recording raises, as it would in a capture;
- fvkv's caches see a capture in progress (``fvkv._pooled._capturing`` is True) and take the paths they take
  under a real one.

:func:`emulated_cuda_graphs` puts this behind ``torch.cuda.CUDAGraph`` and ``torch.cuda.graph`` (with
``graph_pool_handle`` and ``synchronize``), so code written for CUDA graphs runs its capture and replays on the
CPU unchanged. Not emulated: memory pooling (a tensor Python rebinds after the recording is simply no longer
read, where a real graph would keep reading the old address) and anything below aten (streams, events).
"""

from __future__ import annotations

import contextlib
from unittest import mock

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from fvkv import _pooled

# Ops that read device values back to the host: a synchronisation, which a CUDA-graph capture refuses.
_HOST_READS = {
    "aten::_local_scalar_dense",
    "aten::is_nonzero",
    "aten::equal",
    "aten::nonzero",
    "aten::item",
}


class _Recorder(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.ops: list = []
        self._made: set[int] = set()  # storages the recording allocated
        self._saved: list[tuple[torch.Tensor, torch.Tensor]] = []  # (written tensor, its value before)
        self._saved_ids: set[int] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        schema = func._schema
        if schema.name in _HOST_READS:
            raise RuntimeError(f"{schema.name} reads a tensor back to the host inside a captured region")
        for arg, value in zip(schema.arguments, [*args, *[kwargs.get(a.name) for a in schema.arguments[len(args) :]]]):
            if arg.alias_info is not None and arg.alias_info.is_write:
                for t in tree_flatten(value)[0]:
                    self._save_before_write(t)
        out = func(*args, **kwargs)
        flat, _ = tree_flatten(out)
        # Outputs that alias an argument (views, in-place and out= results) are updated by rerunning the op;
        # fresh ones are where the replay copies its results.
        fresh = [i for i, r in enumerate(schema.returns) if r.alias_info is None]
        for i in fresh:
            if isinstance(flat[i], torch.Tensor):
                self._made.add(flat[i].untyped_storage().data_ptr())
        self.ops.append((func, args, kwargs, flat, fresh))
        return out

    def _save_before_write(self, t) -> None:
        if not isinstance(t, torch.Tensor) or id(t) in self._saved_ids:
            return
        if t.untyped_storage().data_ptr() in self._made:
            return  # made by the recording: a graph's own memory
        self._saved_ids.add(id(t))
        with torch.utils._python_dispatch._disable_current_modes():
            self._saved.append((t, t.clone()))

    def put_back(self) -> None:
        """Give every tensor that existed before the recording the value it had then (newest write first)."""
        for t, before in reversed(self._saved):
            t.copy_(before)
        self._saved.clear()


class RecordedGraph:
    """Code recorded between :meth:`begin` and :meth:`end`; :meth:`replay` reruns its aten ops."""

    def __init__(self):
        self.ops: list = []
        self._recorder: _Recorder | None = None
        self._capturing: contextlib.ExitStack | None = None

    def begin(self) -> None:
        self._recorder = _Recorder()
        self._capturing = contextlib.ExitStack()
        self._capturing.enter_context(mock.patch.object(_pooled, "_capturing", lambda device: True))
        self._capturing.enter_context(self._recorder)

    def end(self) -> None:
        self._capturing.close()
        self._recorder.put_back()
        self.ops = self._recorder.ops

    def replay(self) -> None:
        for func, args, kwargs, recorded, fresh in self.ops:
            out = func(*args, **kwargs)
            if fresh:
                flat, _ = tree_flatten(out)
                for i in fresh:
                    if isinstance(recorded[i], torch.Tensor):
                        recorded[i].copy_(flat[i])

    # torch.cuda.CUDAGraph's names
    def capture_begin(self, *args, **kwargs) -> None:
        self.begin()

    def capture_end(self) -> None:
        self.end()

    def pool(self):
        return ("emulated pool", id(self))


class _GraphContext:
    """``torch.cuda.graph(graph, pool=None, ...)`` over a :class:`RecordedGraph`."""

    def __init__(self, cuda_graph: RecordedGraph, pool=None, stream=None, capture_error_mode="global"):
        self.graph = cuda_graph

    def __enter__(self):
        self.graph.begin()
        return self

    def __exit__(self, *exc):
        self.graph.end()
        return False


@contextlib.contextmanager
def emulated_cuda_graphs():
    """Inside, ``torch.cuda.CUDAGraph`` / ``torch.cuda.graph`` record and replay on the CPU (see the module)."""
    with contextlib.ExitStack() as stack:
        stack.enter_context(mock.patch.object(torch.cuda, "CUDAGraph", RecordedGraph))
        stack.enter_context(mock.patch.object(torch.cuda, "graph", _GraphContext))
        stack.enter_context(mock.patch.object(torch.cuda, "graph_pool_handle", lambda: ("emulated pool",)))
        stack.enter_context(mock.patch.object(torch.cuda, "synchronize", lambda device=None: None))
        yield


class EmulatedGraphs:
    """``capture(fn, host)`` as :class:`fvkv.integrations.lingbot_map.graph.CudaGraphs`, emulated on the CPU.

    Attributes
    ----------
    step : the ``host`` of the last capture (the graphed step), for a test to read.
    """

    def __init__(self):
        self.step = None

    def capture(self, fn, host=None):
        self.step = host
        graph = RecordedGraph()
        graph.begin()
        try:
            out = fn()
        finally:
            graph.end()
        return graph.replay, out
