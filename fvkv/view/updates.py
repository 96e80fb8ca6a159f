"""What the live view receives per frame, and the bounded queue it travels through.

A :class:`FrameUpdate` is built on the streaming thread from one ``stream()`` result: a few thousand
subsampled points (on the host), the camera, small copies of the image and depth, and the frames the
bounded memory holds after this frame. It is small, so building it costs the stream little; it then goes
into an :class:`UpdateQueue`, which never blocks the producer: when the viewer falls behind, the oldest
pending update is dropped (and counted), never a frame of the stream.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np

from fvkv._spec import Tier
from fvkv._validate import positive_int

#: Longest side of the image and depth copies an update carries (the panel shows them small).
PREVIEW_SIDE = 256


@dataclass
class FrameUpdate:
    """One frame's contribution to the view (host numpy arrays only).

    Attributes
    ----------
    frame : int
        Stream index of the frame.
    c2w : float64 [4, 4]
        Camera-to-world (OpenCV axes: x right, y down, z forward).
    K : float64 [3, 3]
        Intrinsics at the model's image size ``image_hw``.
    image_hw : (int, int)
        Height and width of the image the model saw.
    points : float32 [n, 3]
        Subsampled world points (finite).
    colors : uint8 [n, 3]
    conf_rank : float32 [n]
        Confidence of each point as its quantile within the frame, in [0, 1] (the slider thresholds it).
    image : uint8 [h, w, 3] or None
        Downscaled RGB of the frame.
    depth : float32 [h, w] or None
        Downscaled depth.
    retained : dict[int, Tier] or None
        Frames the memory holds after this frame, with their tier (None: the cache does not say).
    """

    frame: int
    c2w: np.ndarray
    K: np.ndarray
    image_hw: tuple[int, int]
    points: np.ndarray
    colors: np.ndarray
    conf_rank: np.ndarray
    image: np.ndarray | None = None
    depth: np.ndarray | None = None
    retained: dict[int, Tier] | None = None


def retained_frames(cache, layer: int | None = None, stream: int = 0) -> dict[int, Tier] | None:
    """Frames a frame-level cache holds now in one layer and stream, with their tier (a small host sync).

    Read through the cache's public accessors ``slot_frames(layer)`` and ``slot_tiers(layer)``.

    Parameters
    ----------
    cache : FrameKVCache (or anything with ``slot_frames``/``slot_tiers``), an adapter handle, or None
        A handle (``apply_fvkv_to_streamvggt``'s) is read through its ``cache``, which it creates at the
        first frame: pass the handle to be given the cache of the stream running now.
    layer : int, optional
        Default: the last layer (the one the camera head's cache follows).
    stream : int
        Batch row.

    Returns
    -------
    dict[int, Tier] or None
        ``{frame index: Tier}`` for every occupied slot; None when ``cache`` is None or has no slot accessors.
    """
    if cache is not None and not hasattr(cache, "slot_frames") and hasattr(cache, "cache"):
        cache = cache.cache
    if cache is None or not (hasattr(cache, "slot_frames") and hasattr(cache, "slot_tiers")):
        return None
    if layer is None:
        layer = cache.cfg.num_layers - 1
    frames = cache.slot_frames(layer)[stream].cpu().tolist()
    tiers = cache.slot_tiers(layer)[stream].cpu().tolist()
    return {int(f): Tier(int(t)) for f, t in zip(frames, tiers) if f >= 0 and t != Tier.EMPTY}


def _first(value):
    """Drop a leading batch dim of 1 from a tensor/array: ``[1, ...] -> [...]``."""
    return value[0] if value.shape[0] == 1 and value.ndim >= 2 else value


def _host(value) -> np.ndarray:
    if hasattr(value, "detach"):
        return value.detach().float().cpu().numpy()
    return np.asarray(value, dtype=np.float32)


def _stride_for(h: int, w: int, budget: int) -> int:
    """Smallest pixel stride s with ceil(h/s) * ceil(w/s) <= budget."""
    s = max(1, int(np.sqrt(h * w / budget)))
    while -(-h // s) * -(-w // s) > budget:
        s += 1
    return s


def _rank(values: np.ndarray) -> np.ndarray:
    """Quantile of each value among ``values`` in [0, 1] (ties broken by position)."""
    n = values.shape[0]
    ranks = np.empty(n, dtype=np.float32)
    ranks[np.argsort(values, kind="stable")] = np.arange(n, dtype=np.float32) / max(n - 1, 1)
    return ranks


def make_update(
    result: dict,
    image=None,
    cache=None,
    *,
    points_per_frame: int = 4096,
    layer: int | None = None,
    preview_side: int = PREVIEW_SIDE,
) -> FrameUpdate:
    """Build a :class:`FrameUpdate` from one result of ``fvkv.integrations.streamvggt.stream``.

    Subsampling is a pixel stride applied before the copy to the host, so only ``~points_per_frame``
    points leave the device.

    Parameters
    ----------
    result : dict
        Needs ``frame`` and ``pose_enc`` [1, 9]; uses ``world_points`` [1, H, W, 3] with
        ``world_points_conf`` [1, H, W] (else ``depth_conf``), and ``depth`` [1, H, W] when present
        (points are then unprojected from depth if ``world_points`` is absent).
    image : Tensor[3, H, W] in [0, 1], optional
        The frame, for point colours and the panel; without it points are coloured by depth.
    cache : FrameKVCache or adapter handle, optional
        Read for the retained frames (:func:`retained_frames`).
    points_per_frame : int
        Upper bound on the points the update carries.
    layer : int, optional
        Cache layer whose retained frames are shown (default: the last).
    preview_side : int
        Longest side of the image/depth copies.
    """
    from fvkv.eval.pose import pose_enc_to_c2w

    positive_int("points_per_frame", points_per_frame)
    if "frame" not in result or "pose_enc" not in result:
        raise ValueError(f"result must hold 'frame' and 'pose_enc', got keys {sorted(result)}")
    if "world_points" in result:
        h, w = result["world_points"].shape[-3:-1]
    elif "depth" in result:
        h, w = result["depth"].shape[-2:]
    else:
        raise ValueError("result must hold 'world_points' or 'depth' to place points")
    c2w, K = pose_enc_to_c2w(_host(result["pose_enc"]).reshape(-1, 9)[:1], (h, w))
    c2w, K = c2w[0], K[0]
    s = _stride_for(h, w, points_per_frame)
    if "world_points" in result:
        pts = _host(_first(result["world_points"])[::s, ::s]).reshape(-1, 3)
    else:
        pts = _unproject(_host(_first(result["depth"])[::s, ::s]), K, c2w, s)
    conf_key = "world_points_conf" if "world_points_conf" in result else "depth_conf"
    conf = _host(_first(result[conf_key])[::s, ::s]).reshape(-1) if conf_key in result else np.ones(len(pts))
    if image is not None:
        rgb = (_host(image[:, ::s, ::s]).transpose(1, 2, 0).reshape(-1, 3).clip(0, 1) * 255).astype(np.uint8)
    else:
        rgb = None
    keep = np.isfinite(pts).all(-1) & np.isfinite(conf)
    pts, conf = pts[keep].astype(np.float32), conf[keep]
    if rgb is None:
        from fvkv.view.state import colorize

        dist = np.linalg.norm(pts - c2w[:3, 3], axis=-1)
        rgb = colorize(dist)
    else:
        rgb = rgb[keep]
    ps = max(1, -(-max(h, w) // preview_side))
    preview = None if image is None else (_host(image[:, ::ps, ::ps]).transpose(1, 2, 0).clip(0, 1) * 255)
    depth = _host(_first(result["depth"])[::ps, ::ps]) if "depth" in result else None
    return FrameUpdate(
        frame=int(result["frame"]),
        c2w=c2w,
        K=K,
        image_hw=(int(h), int(w)),
        points=pts,
        colors=rgb,
        conf_rank=_rank(conf),
        image=None if preview is None else preview.astype(np.uint8),
        depth=depth,
        retained=retained_frames(cache, layer),
    )


def _unproject(depth: np.ndarray, K: np.ndarray, c2w: np.ndarray, stride: int) -> np.ndarray:
    """World points [h*w, 3] of a strided depth map [h, w] (pixel (i, j) of it is pixel (i*s, j*s))."""
    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h) * stride, np.arange(w) * stride, indexing="ij")
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, dtype=float)], -1)
    cam = rays.reshape(-1, 3) * depth.reshape(-1, 1)
    return (cam @ c2w[:3, :3].T + c2w[:3, 3]).astype(np.float32)


class UpdateQueue:
    """A bounded, never-blocking queue of pending view updates: when full, the oldest is dropped.

    ``put`` is what the streaming thread calls; ``take`` is what the viewer thread calls. Counts of what
    was put, taken and dropped are kept (:attr:`dropped`).

    Parameters
    ----------
    maxsize : int
        Most pending updates; 1 makes it a latest-value slot.
    on_drop : callable, optional
        Called with each dropped item (on the producer's thread, under the queue's lock: keep it cheap).
    """

    def __init__(self, maxsize: int = 4, on_drop=None):
        self.maxsize = positive_int("maxsize", maxsize)
        self.on_drop = on_drop
        self._items: deque = deque()
        self._cond = threading.Condition()
        self.put_count = 0
        self.taken = 0
        self.dropped = 0
        self._closed = False

    def put(self, item) -> bool:
        """Add ``item`` without waiting; returns False if an older pending item was dropped to make room."""
        with self._cond:
            if self._closed:
                raise RuntimeError("the update queue is closed (the viewer was closed)")
            kept = len(self._items) < self.maxsize
            if not kept:
                dropped = self._items.popleft()
                self.dropped += 1
                if self.on_drop is not None:
                    self.on_drop(dropped)
            self._items.append(item)
            self.put_count += 1
            self._cond.notify()
            return kept

    def take(self, timeout: float | None = None) -> list:
        """Every pending item, oldest first (waits up to ``timeout`` seconds for one; [] if none came)."""
        with self._cond:
            if not self._items and not self._closed:
                self._cond.wait(timeout)
            items = list(self._items)
            self._items.clear()
            self.taken += len(items)
            self._cond.notify_all()
            return items

    def pending(self) -> int:
        with self._cond:
            return len(self._items)

    def close(self) -> None:
        """Refuse further puts and wake a waiting ``take``."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed
