"""The warm-up with anchors is a graph replay too: the fill level is read back asynchronously, never waited for.

CPU siblings: the :class:`fvkv._fill_probe.FillProbe` contract below and
``tests/test_cache_state.py::test_replayed_advances_the_host_bookkeeping_as_end_frame_does`` (replayed()
books warm-up frames with anchors as end_frame does).
"""

from __future__ import annotations

import pytest
import torch

from fvkv._fill_probe import FillProbe
from fvkv._spec import Tier
from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream
from tests.test_streamvggt_adapter import _frames, _model

needs_cuda = pytest.mark.skipif(
    not torch.cuda.is_available(), reason="asynchronous read-back and CUDA graphs need CUDA"
)
# Promote often (every other frame, no thresholds) so that the tier fills, then cycles, within a short stream.
ANCHORS = dict(mid_capacity=3, num_anchors=2, anchor_gap=2, tau_conf=0.0, tau_novel=0.0)


def test_fill_probe_on_the_cpu_reads_at_once_and_forgets():
    probe = FillProbe(torch.device("cpu"))
    assert probe.poll(torch.tensor(7)) == 7
    assert probe.poll(torch.tensor(3)) == 3
    probe.forget()
    assert probe.poll(torch.tensor(5)) == 5


class _SlowEvent:
    """A CUDA event stand-in whose copy completes only when waited for (a device far behind the host)."""

    def __init__(self):
        self.done = False

    def record(self):
        self.done = False

    def query(self):
        return self.done

    def synchronize(self):
        self.done = True


def test_fill_probe_waits_for_a_copy_only_after_max_lag_polls():
    probe = FillProbe(torch.device("cpu"))
    probe.device, probe._host, probe._event = torch.device("cuda"), torch.zeros((), dtype=torch.long), _SlowEvent()
    counts = [torch.tensor(n) for n in (5, 4, 3, 2, 1, 0)]
    seen = [probe.poll(c) for c in counts]
    # 5 is copied at the first poll; the second finds it in flight (lag 1); the third waits for it (lag 2) and
    # starts copying 3, which the fifth waits for.
    assert FillProbe.MAX_LAG == 2
    assert seen == [None, None, 5, 5, 3, 3] and probe.waits == 2
    probe._event.done = True  # a copy that landed by itself is read without waiting
    assert probe.poll(torch.tensor(9)) == 1 and probe.waits == 2


@pytest.mark.gpu
@needs_cuda
def test_fill_probe_never_waits_and_reports_a_landed_value():
    probe = FillProbe(torch.device("cuda"))
    count = torch.tensor(4, device="cuda")
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        first = probe.poll(count)  # starts the copy; nothing has landed yet
        assert first is None
    finally:
        torch.cuda.set_sync_debug_mode("default")
    torch.cuda.synchronize()
    assert probe.poll(count) == 4  # the copy landed: its value is reported (and a new one started)
    count.fill_(9)
    probe.forget()
    torch.cuda.synchronize()
    assert probe.poll(count) is None  # forgotten: only copies started after forget() count
    torch.cuda.synchronize()
    assert probe.poll(count) == 9


def _collect(results):
    return [{k: (v.clone() if isinstance(v, torch.Tensor) else v) for k, v in r.items()} for r in results]


@pytest.mark.gpu
@needs_cuda
def test_stream_with_anchors_replays_every_frame_after_the_first_without_a_host_sync(monkeypatch):
    model, frames = _model().cuda(), _frames(20).cuda()
    handle = apply_fvkv_to_streamvggt(model, **ANCHORS)
    last = len(model.aggregator.global_blocks) - 1
    outputs = ("pose_enc", "depth", "depth_conf")
    eager, anchors_seen = [], []
    for out in stream(model, frames, progress=False, outputs=outputs):
        eager.append({**out, "ids": handle.cache.frame_ids(last)})
        anchors_seen.append(handle.cache.tiers(last)["anchors"][0].tolist())

    replays = []
    original = torch.cuda.CUDAGraph.replay
    monkeypatch.setattr(torch.cuda.CUDAGraph, "replay", lambda self: (replays.append(1), original(self))[1])
    graphed = stream(model, frames, progress=False, outputs=outputs, cuda_graph=True)
    first = _collect([next(graphed)])
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        rest = _collect(graphed)  # frames 2..20: replays only, and no read-back waits on the device
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert len(replays) == len(frames) - 1

    # The tier filled and cycled (a promoted frame pushed out the oldest anchor) during the replays.
    assert len(anchors_seen[-1]) == 2 and anchors_seen[-1] != anchors_seen[len(frames) // 2]
    assert handle.cache.is_full  # learnt by the host from the asynchronous read-back
    assert not bool((handle.cache.slot_tiers(last) == int(Tier.EMPTY)).sum() > 1)
    for t, (a, b) in enumerate(zip(eager, first + rest, strict=True)):
        for key in outputs:
            # Masked and unmasked attention over the same keys (the read-back's lag of up to MAX_LAG frames) differ
            # by the order of fp32 sums only.
            torch.testing.assert_close(b[key], a[key], rtol=1e-4, atol=1e-5, msg=f"{key} differs at frame {t}")
    ids_graphed = handle.cache.frame_ids(last)
    assert torch.equal(ids_graphed, eager[-1]["ids"])
    revert_fvkv(model)
