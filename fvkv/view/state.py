"""What the live view shows, as plain numpy: the bounded fused cloud, the cameras and their memory tier.

:class:`ViewState` folds :class:`fvkv.view.updates.FrameUpdate` objects in; a drawing backend (the viser
scene, or a test's recorder) reads it. Nothing here imports a viewer library.
"""

from __future__ import annotations

import numpy as np

from fvkv._spec import Tier
from fvkv._validate import positive_int

#: Frustum colours (RGB) of the frames the memory holds, by tier, and of the others.
TIER_COLORS: dict[str, tuple[int, int, int]] = {
    "first": (220, 40, 60),
    "anchor": (240, 150, 20),
    "mid": (30, 140, 230),
    "current": (20, 180, 60),
    "evicted": (200, 200, 200),
}
#: Panel/tier names of the Tier codes.
TIER_NAMES = {Tier.FIRST: "first", Tier.ANCHOR: "anchor", Tier.MID: "mid"}


def colorize(values: np.ndarray, cmap: str = "turbo") -> np.ndarray:
    """Values of any shape -> uint8 RGB [..., 3] through a matplotlib colormap (2nd-98th percentile range)."""
    from matplotlib import colormaps

    values = np.asarray(values, dtype=np.float64)
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return np.zeros((*values.shape, 3), np.uint8)
    lo, hi = np.percentile(finite, [2, 98])
    norm = np.clip((np.nan_to_num(values, nan=lo) - lo) / max(hi - lo, 1e-12), 0, 1)
    return (colormaps[cmap](norm)[..., :3] * 255).astype(np.uint8)


class PointReservoir:
    """A uniform random sample of at most ``capacity`` of all points ever added (reservoir sampling).

    Every point added so far has the same chance ``capacity / seen`` of being held, so the cloud covers the
    whole stream evenly however long it runs, in bounded memory.

    Parameters
    ----------
    capacity : int
        Most points held.
    seed : int
    """

    def __init__(self, capacity: int, seed: int = 0):
        self.capacity = positive_int("capacity", capacity)
        self.points = np.zeros((0, 3), np.float32)
        self.colors = np.zeros((0, 3), np.uint8)
        self.conf_rank = np.zeros((0,), np.float32)
        self.frames = np.zeros((0,), np.int64)
        self.seen = 0
        self._rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.points.shape[0]

    def add(self, points: np.ndarray, colors: np.ndarray, conf_rank: np.ndarray, frame: int) -> None:
        """Add ``points [m, 3]`` with ``colors [m, 3]`` uint8 and ``conf_rank [m]`` of one frame."""
        m = points.shape[0]
        if colors.shape != (m, 3) or conf_rank.shape != (m,):
            raise ValueError(
                f"colors must be [{m}, 3] and conf_rank [{m}] to match points {list(points.shape)}, "
                f"got {list(colors.shape)} and {list(conf_rank.shape)}"
            )
        frames = np.full(m, frame, np.int64)
        room = min(self.capacity - len(self), m)
        if room > 0:  # not full yet: append
            self.points = np.concatenate([self.points, points[:room].astype(np.float32)])
            self.colors = np.concatenate([self.colors, colors[:room].astype(np.uint8)])
            self.conf_rank = np.concatenate([self.conf_rank, conf_rank[:room].astype(np.float32)])
            self.frames = np.concatenate([self.frames, frames[:room]])
        rest = np.arange(max(room, 0), m)
        if rest.size:
            # Algorithm R: point number n (0-based, over the whole stream) replaces a uniform slot of
            # [0, n] when that slot is < capacity. Fancy assignment keeps the last write of a repeated
            # slot, which is what applying the points one by one in order would leave.
            n = self.seen + rest
            slot = (self._rng.random(rest.size) * (n + 1)).astype(np.int64)
            hit = slot < self.capacity
            slot, src = slot[hit], rest[hit]
            self.points[slot] = points[src]
            self.colors[slot] = colors[src]
            self.conf_rank[slot] = conf_rank[src]
            self.frames[slot] = frames[src]
        self.seen += m

    def visible(self, threshold: float) -> tuple[np.ndarray, np.ndarray]:
        """Points [k, 3] and colours [k, 3] whose confidence quantile is >= ``threshold``."""
        keep = self.conf_rank >= threshold
        return self.points[keep], self.colors[keep]


class ViewState:
    """The fused cloud, every camera seen, the latest frame and what the memory holds now.

    Parameters
    ----------
    max_points : int
        Bound on the fused cloud (:class:`PointReservoir`).
    max_frustums : int
        Most frustums drawn: every retained frame and the current one, plus evicted ones thinned evenly.
    """

    def __init__(self, max_points: int = 200_000, max_frustums: int = 128, seed: int = 0):
        self.cloud = PointReservoir(max_points, seed)
        self.max_frustums = positive_int("max_frustums", max_frustums)
        #: frame -> (c2w [4, 4], K [3, 3], image_hw), in arrival order.
        self.cameras: dict[int, tuple[np.ndarray, np.ndarray, tuple[int, int]]] = {}
        self.retained: dict[int, Tier] | None = None
        self._frames = np.zeros(64, np.int64)
        self._centres = np.zeros((64, 3))
        self._count = 0
        self.latest = None
        self.updates = 0
        #: Frustum size and the first frame's extent, in world units (None before the first points).
        self.scale: float | None = None
        self.extent: float | None = None

    def add_camera(self, frame: int, c2w: np.ndarray, K: np.ndarray, image_hw: tuple[int, int]) -> None:
        """Record one frame's camera only (what is kept of a dropped update: the trajectory stays whole)."""
        if frame not in self.cameras:
            if self._count == len(self._frames):  # grow by doubling: appends stay cheap on long streams
                self._frames = np.concatenate([self._frames, np.zeros_like(self._frames)])
                self._centres = np.concatenate([self._centres, np.zeros_like(self._centres)])
            self._frames[self._count] = frame
            self._centres[self._count] = c2w[:3, 3]
            self._count += 1
        self.cameras[frame] = (c2w, K, image_hw)

    def apply(self, update) -> None:
        """Fold one :class:`fvkv.view.updates.FrameUpdate` in."""
        self.cloud.add(update.points, update.colors, update.conf_rank, update.frame)
        self.add_camera(update.frame, update.c2w, update.K, update.image_hw)
        if update.retained is not None:
            self.retained = dict(update.retained)
        if self.scale is None and update.points.shape[0]:
            # Sizes follow the first frame: frustums a tenth of its median point distance (or of its extent
            # when smaller); the page's camera and the point size from that extent (5-95 percentile diagonal).
            dist = np.linalg.norm(update.points - update.c2w[:3, 3], axis=-1)
            lo, hi = np.percentile(update.points, [5, 95], axis=0)
            self.extent = float(max(np.linalg.norm(hi - lo), 1e-3))
            self.scale = float(max(min(np.median(dist), self.extent) * 0.1, 1e-3))
        self.latest = update
        self.updates += 1

    def role(self, frame: int) -> str:
        """``"current"``, a tier name (``"first"``, ``"anchor"``, ``"mid"``) or ``"evicted"``."""
        if self.latest is not None and frame == self.latest.frame:
            return "current"
        if self.retained is not None and frame in self.retained:
            return TIER_NAMES[self.retained[frame]]
        return "evicted"

    def frustums(self) -> dict[int, str]:
        """Frames whose frustum is drawn -> their role; at most ``max_frustums`` (retained ones first).

        Evicted frames are thinned to every ``k``-th frame index, ``k`` a power of two, so the set drawn
        changes rarely as the stream grows (no flicker).
        """
        kept = {f: self.role(f) for f in (*(self.retained or ()), *([self.latest.frame] if self.latest else ()))}
        kept = {f: r for f, r in kept.items() if f in self.cameras}
        room = max(self.max_frustums - len(kept), 0)
        if not room:
            return kept
        frames = self._frames[: self._count]
        evicted = frames[~np.isin(frames, list(kept))]
        # Start from the largest power of two below the count ratio, then double until the thinned set fits.
        k = 1 << max(int(np.floor(np.log2(max(len(evicted) / room, 1)))), 0)
        while np.count_nonzero(evicted % k == 0) > room:
            k *= 2
        kept.update({int(f): "evicted" for f in evicted[evicted % k == 0]})
        return kept

    def trajectory(self) -> np.ndarray:
        """Camera centres [T, 3] in frame order (cameras of dropped updates may arrive late)."""
        frames = self._frames[: self._count]
        order = np.argsort(frames, kind="stable")
        return self._centres[: self._count][order]

    def retained_summary(self) -> dict[str, list[int]]:
        """``{"first": [...], "anchor": [...], "mid": [...], "evicted": count}`` of the memory now."""
        out: dict = {name: [] for name in ("first", "anchor", "mid")}
        for frame, tier in sorted((self.retained or {}).items()):
            out[TIER_NAMES[tier]].append(frame)
        held = set(self.retained or ())
        out["evicted"] = sum(1 for f in self.cameras if f not in held)
        return out

    def retained_markdown(self) -> str:
        """The retained-frames panel: one line per tier listing frame indices."""
        if self.retained is None:
            return "**memory**: the cache does not report its frames"
        s = self.retained_summary()

        def names(frames):
            return ", ".join(map(str, frames)) if frames else "none"

        return (
            f"**memory holds {sum(len(s[k]) for k in ('first', 'anchor', 'mid'))} frames**\n\n"
            f"- first: {names(s['first'])}\n"
            f"- anchors: {names(s['anchor'])}\n"
            f"- mid-term: {names(s['mid'])}\n"
            f"- evicted: {s['evicted']} frames"
        )
