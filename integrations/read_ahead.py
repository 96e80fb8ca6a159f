"""Frames reach the device one step ahead of the model: the host reads, checks and uploads frame i + 1 while the
GPU runs frame i.

A replayed frame costs the host a launch, but reading the next frame (decoding, the CPU range check, the copy to
the GPU) is host work the GPU waits for when a caller reads every frame's outputs before asking for the next one.
:class:`OneAhead` takes the next frame while the current one runs; :class:`PinnedUpload` copies it through pinned
buffers on a side stream, so that the copy overlaps the running frame too.

Reading ahead never delays a result: it is used only for stored sources (:func:`stored_source`), whose next frame
already exists; a camera, a stream URL or a caller's iterator (which may be live) is read when its frame is due.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path

import torch

from fvkv.integrations.frames import live_source


def stored_source(frames) -> bool:
    """Whether every frame of ``frames`` exists before the stream asks for it.

    True for a ``[T, 3, H, W]`` tensor, a list or tuple, and a folder, image or video file; False for a camera,
    a stream URL and any other iterable (a generator may wait on a live camera).
    """
    if isinstance(frames, (torch.Tensor, list, tuple)):
        return True
    if isinstance(frames, (str, Path)):
        return live_source(frames) is None
    return False


class OneAhead:
    """An iterator over ``items`` that can take its next item early (:meth:`fetch`) and hand it out later.

    An exception raised while fetching early is raised by the ``next()`` that would have returned that item, so a
    bad frame ends the stream after the frame before it came out, exactly where reading it lazily would.
    """

    def __init__(self, items: Iterable):
        self._items: Iterator = iter(items)
        self._item = None
        self._held = False
        self._error: BaseException | None = None
        self._done = False

    def fetch(self) -> None:
        """Take the next item now (a no-op if one is held or the items ended)."""
        if self._held or self._done:
            return
        try:
            self._item = next(self._items)
            self._held = True
        except StopIteration:
            self._done = True
        except Exception as err:  # noqa: BLE001 - raised again by the next __next__, in order
            self._error, self._done = err, True

    def __iter__(self) -> OneAhead:
        return self

    def __next__(self):
        self.fetch()
        if self._held:
            item, self._item, self._held = self._item, None, False
            return item
        if self._error is not None:
            error, self._error = self._error, None
            raise error
        raise StopIteration


class PinnedUpload:
    """Copies CPU frames to ``device`` (CUDA) through two pinned buffers on a side stream, without host waits.

    ``upload(image)`` returns a device tensor the current stream may use at once (it waits on the copy's stream,
    on the device); ``stage(shape)`` and ``send()`` do the same for a buffer the caller fills in place (a batch
    assembled row by row, with no intermediate tensor). The two device buffers alternate: frame i + 2 reuses
    frame i's buffer only after the current stream has passed frame i's step (an event :meth:`consumed`
    records). Frames already on a device are moved with ``.to`` (no copy when ``device`` holds them).
    """

    def __init__(self, device: torch.device):
        self.device = device
        self.copies = torch.cuda.Stream(device)
        self._slots: list[tuple | None] = [None, None]
        self._turn = 0

    def _slot(self, shape, dtype) -> tuple:
        slot = self._slots[self._turn]
        if slot is None or tuple(slot[0].shape) != tuple(shape) or slot[0].dtype != dtype:
            host = torch.empty(shape, dtype=dtype, pin_memory=True)
            dev = torch.empty(shape, dtype=dtype, device=self.device)
            slot = (host, dev, torch.cuda.Event(), torch.cuda.Event())
            self._slots[self._turn] = slot
        return slot

    def stage(self, shape, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """The pinned host buffer of the next upload, of ``shape`` and ``dtype``, free to be written (its last
        copy, two uploads ago, has left it); :meth:`send` then copies it to the device."""
        host, _, copied, _ = self._slot(shape, dtype)
        copied.synchronize()
        return host

    def send(self) -> torch.Tensor:
        """Copy the buffer :meth:`stage` returned to the device on the side stream; the device tensor, which the
        current stream may use at once (it waits on the copy on the device, not on the host)."""
        host, dev, copied, used = self._slots[self._turn]
        self.copies.wait_event(used)  # the step that read this device buffer has run
        with torch.cuda.stream(self.copies):
            dev.copy_(host, non_blocking=True)
            copied.record(self.copies)
        torch.cuda.current_stream(self.device).wait_event(copied)
        self._turn ^= 1
        return dev

    def __call__(self, image: torch.Tensor) -> torch.Tensor:
        if image.device.type != "cpu":
            return image.to(self.device)
        self.stage(image.shape, image.dtype).copy_(image)
        return self.send()

    def consumed(self, image: torch.Tensor) -> None:
        """Mark ``image`` (a buffer :meth:`__call__` returned) as read by the work queued so far on the current
        stream: its next copy waits for that work on the device."""
        for slot in self._slots:
            if slot is not None and slot[1] is image:
                slot[3].record(torch.cuda.current_stream(self.device))
