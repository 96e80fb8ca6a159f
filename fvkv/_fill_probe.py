"""Read a small device count back without waiting for it: what lets a replayed warm-up learn that the pool filled.

With anchors, when the pool is full depends on the data (a slot of the anchor tier fills when a frame is
promoted), so the host cannot count it. Reading the count back at every frame would be a host sync per
frame. A :class:`FillProbe` instead copies the count into pinned host memory asynchronously, behind the
frame's work on the current stream, and looks at it on a later frame once the copy's event has completed.
Until then the masked warm-up program keeps running, which is exact over a full pool too (its mask then marks
every slot).

A host that only queues replays runs ahead of the device by as many frames as the device is slower, and
would learn of the fill that many frames late (or, for a short stream, never). So a copy may stay in flight
for :attr:`FillProbe.MAX_LAG` polls; the next poll waits on its event. The host then runs at most
``MAX_LAG`` frames ahead while it reads the fill level (the warm-up), and learns of the fill at most
``MAX_LAG`` frames late. It never waits for work it has just queued, and the device never runs dry. An
event wait is not a stream or device synchronisation (``torch.cuda.set_sync_debug_mode`` does not flag it).
"""

from __future__ import annotations

import torch


class FillProbe:
    """An asynchronous read-back of one integer tensor of the device.

    Parameters
    ----------
    device : torch.device
        On a CPU device :meth:`poll` reads the value at once (no device to wait for).
    """

    #: Polls a copy may stay in flight before the next poll waits for it (see the module docstring).
    MAX_LAG = 2

    def __init__(self, device: torch.device):
        self.device = torch.device(device)
        self._latest: int | None = None
        self._pending = False
        self._lag = 0  # polls since the pending copy started
        self.waits = 0  # polls that waited on a copy's event
        if self.device.type == "cuda":
            # Made with the cache, eagerly: a pinned allocation in the middle of a replayed stream could wait.
            self._host = torch.empty((), dtype=torch.long, pin_memory=True)
            self._event = torch.cuda.Event()

    def poll(self, count: torch.Tensor) -> int | None:
        """Start reading ``count`` back; return the most recent value that has arrived (None: none yet).

        Parameters
        ----------
        count : Tensor[] (int64, on ``device``)
            Computed by the caller on the current stream, after the work whose result it counts.

        Returns
        -------
        int or None
            On CUDA: the value of an earlier ``poll`` whose copy has completed. A copy still in flight is not
            overtaken, so at most one is pending; one started ``MAX_LAG`` polls ago is waited for. On the CPU:
            ``int(count)``.
        """
        if self.device.type != "cuda":
            self._latest = int(count)
            return self._latest
        if self._pending:
            if not self._event.query():
                self._lag += 1
                if self._lag < self.MAX_LAG:
                    return self._latest
                self._event.synchronize()  # queued MAX_LAG frames ago: the device has later frames queued
                self.waits += 1
            self._latest = int(self._host)  # pinned host memory, its copy complete: reading it waits on nothing
            self._pending = False
        self._host.copy_(count, non_blocking=True)
        self._event.record()
        self._pending, self._lag = True, 0
        return self._latest

    def forget(self) -> None:
        """Drop every value read so far (after a reset): later polls report only counts taken from now on.

        A copy still in flight lands before the next one (both are ordered on the stream), so it is no longer
        waited for: the next poll starts a fresh copy, and re-recording the event makes it mark that one.
        """
        self._pending, self._lag = False, 0
        self._latest = None
