"""Read a small device count back without waiting for it: what lets a replayed warm-up learn that the pool filled.

With anchors, when the pool is full depends on the data (a slot of the anchor tier fills when a frame is
promoted), so the host cannot count it. Reading the count back at every frame would be a host sync per
frame. A :class:`FillProbe` instead copies the count into pinned host memory asynchronously, behind the
frame's work on the current stream, and looks at it on a later frame once the copy's event has completed:
the host learns of the fill a frame or two late and never waits. Until then the masked warm-up program
keeps running, which is exact over a full pool too (its mask then marks every slot).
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

    def __init__(self, device: torch.device):
        self.device = torch.device(device)
        self._latest: int | None = None
        self._pending = False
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
            On CUDA: the value of an earlier ``poll`` whose copy has completed (never waits); a copy still in
            flight is not overtaken, so at most one is pending. On the CPU: ``int(count)``.
        """
        if self.device.type != "cuda":
            self._latest = int(count)
            return self._latest
        if self._pending and self._event.query():
            self._latest = int(self._host)  # pinned host memory: reading it waits on nothing
            self._pending = False
        if not self._pending:
            self._host.copy_(count, non_blocking=True)
            self._event.record()
            self._pending = True
        return self._latest

    def forget(self) -> None:
        """Drop every value read so far (after a reset): later polls report only counts taken from now on.

        A copy still in flight lands before the next one (both are ordered on the stream), so it is no longer
        waited for: the next poll starts a fresh copy, and re-recording the event makes it mark that one.
        """
        self._pending = False
        self._latest = None
