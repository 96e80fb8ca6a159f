"""Reading the next frame while the current one runs (integrations/read_ahead.py): order, errors, which sources.

The CPU tests pin down OneAhead's contract (items in order, an error raised where lazy reading would raise it,
after the item before it came out) and which sources are read ahead; the GPU tests check that ``stream()`` with a
CPU source read ahead through pinned buffers yields exactly what it yields from the same frames read lazily.
"""

from __future__ import annotations

import pytest
import torch

from fvkv.integrations.read_ahead import OneAhead, PinnedUpload, stored_source
from tests.test_streamvggt_adapter import _frames, _model


def _items(values, fail_at=None):
    for i, value in enumerate(values):
        if i == fail_at:
            raise ValueError(f"item {i} is bad")
        yield value


def test_one_ahead_yields_every_item_in_order_with_or_without_early_fetches():
    lazy = list(OneAhead(_items(range(5))))
    feed, early = OneAhead(_items(range(5))), []
    for item in feed:
        early.append(item)
        feed.fetch()
        feed.fetch()  # a second fetch holds the same next item, it does not skip one
    assert lazy == early == [0, 1, 2, 3, 4]


def test_an_error_met_while_fetching_early_comes_after_the_item_before_it():
    feed, seen = OneAhead(_items(range(5), fail_at=2)), []
    with pytest.raises(ValueError, match="item 2 is bad"):
        for item in feed:
            feed.fetch()  # reads item 2 (and fails) while item 1 is still to be handed out
            seen.append(item)
    assert seen == [0, 1]
    with pytest.raises(StopIteration):
        next(feed)  # the generator that raised is finished, as with lazy reading


def test_only_sources_whose_frames_exist_already_are_read_ahead(tmp_path):
    assert stored_source(torch.zeros(2, 3, 14, 14))
    assert stored_source([torch.zeros(3, 14, 14)]) and stored_source((tmp_path / "a.png",))
    assert stored_source(tmp_path) and stored_source(str(tmp_path / "clip.mp4"))
    assert not stored_source(0) and not stored_source("0")  # a camera index
    assert not stored_source("rtsp://camera.local/stream")
    assert not stored_source(iter([torch.zeros(3, 14, 14)]))  # a caller's iterator may be live
    assert not stored_source(f for f in [torch.zeros(3, 14, 14)])


@pytest.mark.gpu
def test_pinned_upload_copies_each_frame_and_alternates_two_buffers():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    device = torch.device("cuda")
    upload = PinnedUpload(device)
    frames = [torch.rand(3, 28, 42) for _ in range(5)]
    seen = []
    for frame in frames:
        dev = upload(frame)
        seen.append((dev.data_ptr(), dev.clone()))  # cloned on the current stream, after the copy
        upload.consumed(dev)
    torch.cuda.synchronize()
    for frame, (_, copy) in zip(frames, seen):
        assert torch.equal(copy.cpu(), frame)
    assert len({ptr for ptr, _ in seen}) == 2 and seen[0][0] == seen[2][0] != seen[1][0]


@pytest.mark.gpu
@pytest.mark.parametrize("cuda_graph", [False, True])
def test_stream_from_cpu_frames_read_ahead_equals_stream_read_lazily(cuda_graph):
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    from fvkv.integrations.streamvggt import stream

    model, frames = _model().cuda(), _frames(9)
    options = dict(progress=False, cuda_graph=cuda_graph, mid_capacity=3, outputs=("pose_enc", "depth"))
    ahead = [out for out in stream(model, frames, **options)]  # a CPU tensor: read ahead, pinned upload
    lazy = [out for out in stream(model, iter(list(frames)), **options)]  # an iterator: read when due
    assert len(ahead) == len(lazy) == 9
    for a, b in zip(ahead, lazy):
        assert a["frame"] == b["frame"]
        for name in ("pose_enc", "depth"):
            assert torch.equal(a[name], b[name]), (a["frame"], name)

    bad = list(frames)
    bad[4] = bad[4] * 255  # 0-255 values: refused when frame 4 is read
    got = []
    with pytest.raises(ValueError, match=r"frames\[4\]"):
        for out in stream(model, bad, **options):
            got.append(out["frame"])
    assert got == [0, 1, 2, 3]  # frame 3 still came out, though frame 4 was read (and refused) during it


@pytest.mark.gpu
def test_a_staged_batch_filled_row_by_row_reaches_the_device_whole():
    """``stage``/``send``, as LaneStep fills its lanes' frames into one pinned batch (CPU sibling: the lanes'
    eager tests, which fill the batch on the CPU)."""
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    upload = PinnedUpload(torch.device("cuda"))
    batches = [torch.rand(3, 3, 14, 28) for _ in range(4)]
    copies = []
    for batch in batches:
        host = upload.stage(batch.shape, batch.dtype)
        for row in range(batch.shape[0]):
            host[row].copy_(batch[row])
        dev = upload.send()
        copies.append(dev.clone())
        upload.consumed(dev)
    torch.cuda.synchronize()
    for batch, copy in zip(batches, copies):
        assert torch.equal(copy.cpu(), batch)
