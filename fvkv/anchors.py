"""The sparse anchor tier: reliable, novel frames promoted at a minimum gap and kept in a FIFO.

All decisions are made on the device from small per-stream tensors, so promotion needs no host
synchronisation. The tier is the same for every layer: it decides *which frame* becomes an anchor
and which historical anchor is dropped; the cache moves the slots of every layer accordingly.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from fvkv import _validate as check
from fvkv.config import FrameKVConfig, FrameStats

#: ITU-R BT.601 luma weights, as OpenCV's RGB2GRAY uses.
_GRAY_WEIGHTS = (0.299, 0.587, 0.114)
#: Floor of the min-max range: a constant window normalises to 0 rather than dividing by zero.
_RANGE_FLOOR = 1e-12


def laplacian_variance(image: torch.Tensor) -> torch.Tensor:
    """Sharpness of each image: the variance of its grayscale 3x3 Laplacian.

    The Laplacian is OpenCV's ``cv2.Laplacian(gray, ksize=1)`` kernel ``[[0,1,0],[1,-4,1],[0,1,0]]``
    with the reflect-101 border (torch's ``"reflect"`` padding), computed in fp32 on the image's device.

    Parameters
    ----------
    image : Tensor[B, 3, H, W] or Tensor[B, 1, H, W]
        RGB or grayscale, any float dtype; H, W >= 2.

    Returns
    -------
    Tensor[B], float32
        Population variance over the H x W responses.
    """
    image = image.float()
    # Channel weights and the stencil are written as scalar arithmetic on slices: no constant
    # tensor has to be copied to the device, which keeps the anchor tier capturable in a CUDA graph.
    if image.shape[1] == 3:
        gray = _GRAY_WEIGHTS[0] * image[:, 0] + _GRAY_WEIGHTS[1] * image[:, 1] + _GRAY_WEIGHTS[2] * image[:, 2]
    else:
        gray = image[:, 0]
    padded = F.pad(gray[:, None], (1, 1, 1, 1), mode="reflect")[:, 0]
    centre = padded[:, 1:-1, 1:-1]
    response = (padded[:, :-2, 1:-1] + padded[:, 2:, 1:-1] + padded[:, 1:-1, :-2] + padded[:, 1:-1, 2:]) - 4.0 * centre
    return response.flatten(1).var(dim=1, unbiased=False)


def pose_signature(pose_enc: torch.Tensor) -> torch.Tensor:
    """L2-normalised pose signature: translation and quaternion of the pose encoding.

    Parameters
    ----------
    pose_enc : Tensor[B, >= 7]

    Returns
    -------
    Tensor[B, 7], float32
    """
    return F.normalize(pose_enc[:, :7].float(), dim=-1, eps=1e-12)


def validate_stats(stats: FrameStats, batch_size: int, device: torch.device, *, finite: bool = False) -> None:
    """Raise a ``ValueError`` naming the field when ``stats`` does not fit the cache.

    Checks metadata only (types, shapes, dtypes, devices), which reads nothing back; with ``finite=True``
    also that every value of the three fields is finite, which reads a flag back per field (a host sync on
    CUDA: the cache asks for it only where its ``check_finite`` setting allows one).
    """
    if not isinstance(stats, FrameStats):
        raise TypeError(f"stats must be a FrameStats or None, got {type(stats).__name__}")
    conf = check.tensor("stats.confidence", stats.confidence, dtypes=check.FLOAT_DTYPES, device=device)
    image = check.tensor("stats.image", stats.image, ndim=4, dtypes=check.FLOAT_DTYPES, device=device)
    pose = check.tensor("stats.pose_enc", stats.pose_enc, ndim=2, dtypes=check.FLOAT_DTYPES, device=device)
    if conf.dim() < 1 or conf.shape[0] != batch_size or conf.numel() == 0:
        raise ValueError(f"stats.confidence must have shape [{batch_size}, ...], got {list(conf.shape)}")
    if image.shape[0] != batch_size or image.shape[1] not in (1, 3) or min(image.shape[2:]) < 2:
        raise ValueError(f"stats.image must have shape [{batch_size}, 3 or 1, H>=2, W>=2], got {list(image.shape)}")
    if pose.shape[0] != batch_size or pose.shape[1] < 7:
        raise ValueError(f"stats.pose_enc must have shape [{batch_size}, >=7], got {list(pose.shape)}")
    if finite:
        for name, value in (("stats.confidence", conf), ("stats.image", image), ("stats.pose_enc", pose)):
            if not bool(torch.isfinite(value).all()):
                raise ValueError(
                    f"{name} contains NaN or inf (FrameKVConfig(nonfinite_stats='skip') treats such "
                    "a stream's frame as one without statistics instead)"
                )


class AnchorTier:
    """Per-stream anchor bookkeeping on the device (first frame + a FIFO of ``num_anchors``).

    Entry 0 of the signature table is the first frame (when ``keep_first``); entries ``1..B_A`` are
    the historical anchors. Each stream counts the frames whose statistics it recorded (``stats_seen``), so a
    stream whose statistics are dropped for a frame (non-finite, see :meth:`decide`) keeps its own window.
    """

    def __init__(self, cfg: FrameKVConfig, device: torch.device):
        self.cfg = cfg
        B, A, W = cfg.batch_size, cfg.num_anchors, cfg.anchor_window
        f32 = dict(dtype=torch.float32, device=device)
        i64 = dict(dtype=torch.long, device=device)
        self.signature = torch.zeros(B, A + 1, 7, **f32)
        self.anchor_frame = torch.full((B, A + 1), -1, **i64)
        self.last_anchor = torch.zeros(B, **i64)
        self.conf_window = torch.zeros(B, W, **f32)
        self.sharp_window = torch.zeros(B, W, **f32)
        self.stats_seen = torch.zeros(B, **i64)
        self._window_pos = torch.arange(W, device=device)

    def tensors(self) -> dict[str, torch.Tensor]:
        """The state tensors by name (for state dicts and resets)."""
        return {
            "anchor_signature": self.signature,
            "anchor_frame": self.anchor_frame,
            "anchor_last": self.last_anchor,
            "anchor_conf_window": self.conf_window,
            "anchor_sharp_window": self.sharp_window,
            "anchor_stats_seen": self.stats_seen,
        }

    def reset(self) -> None:
        self.signature.zero_()
        self.anchor_frame.fill_(-1)
        self.last_anchor.zero_()
        self.conf_window.zero_()
        self.sharp_window.zero_()
        self.stats_seen.zero_()

    def reset_lanes(self, lanes: torch.Tensor) -> None:
        """:meth:`reset` for the streams where ``lanes`` (BoolTensor[B]) is True (device work only, no host sync)."""
        self.signature.masked_fill_(lanes[:, None, None], 0.0)
        self.anchor_frame.masked_fill_(lanes[:, None], -1)
        self.last_anchor.masked_fill_(lanes, 0)
        self.conf_window.masked_fill_(lanes[:, None], 0.0)
        self.sharp_window.masked_fill_(lanes[:, None], 0.0)
        self.stats_seen.masked_fill_(lanes, 0)

    def _normalised_latest(self, window: torch.Tensor, filled: torch.Tensor, latest: torch.Tensor) -> torch.Tensor:
        big = torch.finfo(torch.float32).max
        low = torch.where(filled, window, big).amin(dim=1)
        high = torch.where(filled, window, -big).amax(dim=1)
        return (latest - low) / (high - low).clamp_min(_RANGE_FLOOR)

    def decide(self, stats: FrameStats | None, frame: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Record frame ``frame``'s statistics and decide its promotion, for every stream.

        Parameters
        ----------
        stats : FrameStats or None
            None: the frame is not eligible and the windows are left as they are. A stream whose statistics
            hold NaN/inf (or whose confidence mean or sharpness overflow fp32) is treated the same way,
            alone: the other streams record theirs.
        frame : LongTensor[B]
            Stream index of the frame just processed, per stream (each lane counts its own frames).

        Returns
        -------
        promote : BoolTensor[B]
            Whether the frame becomes a historical anchor.
        dropped : LongTensor[B]
            Stream index of the historical anchor that leaves the tier (-1: none).
        """
        cfg = self.cfg
        B = cfg.batch_size
        device = self.signature.device
        no = torch.zeros(B, dtype=torch.bool, device=device)
        none = torch.full((B,), -1, dtype=torch.long, device=device)
        if stats is None:
            return no, none
        # The tier stores values: statistics that require grad must not attach its windows to autograd.
        conf, image, pose = stats.confidence.detach(), stats.image.detach(), stats.pose_enc.detach()
        q = conf.float().reshape(B, -1).mean(dim=1)
        s = laplacian_variance(image)
        # A stream whose statistics hold NaN/inf (or overflow fp32) has none this frame: decided on the device,
        # without a host sync, so that one bad value can poison neither its windows nor its anchors' poses.
        ok = torch.isfinite(q) & torch.isfinite(s) & torch.isfinite(pose).all(dim=1)
        q, s = q.masked_fill(~ok, 0.0), s.masked_fill(~ok, 0.0)
        sig = pose_signature(pose).masked_fill(~ok[:, None], 0.0)
        slot = (self.stats_seen % cfg.anchor_window)[:, None]
        self.conf_window.scatter_(1, slot, torch.where(ok[:, None], q[:, None], self.conf_window.gather(1, slot)))
        self.sharp_window.scatter_(1, slot, torch.where(ok[:, None], s[:, None], self.sharp_window.gather(1, slot)))
        self.stats_seen += ok.to(torch.long)
        filled = self._window_pos[None, :] < self.stats_seen[:, None]
        phi = self._normalised_latest(self.conf_window, filled, q) * self._normalised_latest(
            self.sharp_window, filled, s
        )

        if cfg.keep_first:
            # The first frame's signature is entry 0 (recorded when it comes with statistics).
            is_first = (frame == 0) & ok
            self.signature[:, 0] = torch.where(is_first[:, None], sig, self.signature[:, 0])
            self.anchor_frame[:, 0] = torch.where(is_first, frame, self.anchor_frame[:, 0])
        if cfg.num_anchors == 0:
            return no, none

        present = self.anchor_frame >= 0
        novelty = (1.0 - (self.signature @ sig[:, :, None]).squeeze(-1)).masked_fill(~present, float("inf"))
        novelty = novelty.amin(dim=1)
        promote = (
            ((frame - self.last_anchor) >= cfg.anchor_gap)
            & (phi >= cfg.tau_conf)
            & (novelty >= cfg.tau_novel)
            & (frame > 0)
            & ok
        )

        # FIFO position: the first empty historical entry (-1 sorts first), else the oldest anchor.
        target = self.anchor_frame[:, 1:].argmin(dim=1) + 1
        dropped = torch.where(promote, self.anchor_frame.gather(1, target[:, None]).squeeze(1), none)
        rows = torch.arange(B, device=device)
        keep_sig = self.signature[rows, target]
        keep_frame = self.anchor_frame[rows, target]
        self.signature[rows, target] = torch.where(promote[:, None], sig, keep_sig)
        self.anchor_frame[rows, target] = torch.where(promote, frame, keep_frame)
        self.last_anchor.copy_(torch.where(promote, frame, self.last_anchor))
        return promote, dropped
