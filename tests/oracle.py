"""A plain-Python oracle of the FrameVGGT retention algorithm, written from docs/design.md alone.

It shares no code with fvkv's selection: prototypes and distances are computed with numpy (float32), the
selection with Python lists, frame by frame, stream by stream, layer by layer. Only the contract's
constants come from :mod:`fvkv._spec` (the ``random`` policy's hash constants and the newest-frame
reserve, the tier codes a slot table stores), so that a constant is never copied: the algorithm around
them is this file's own.
"""

from __future__ import annotations

import math

import numpy as np

from fvkv._spec import HASH_GOLDEN, HASH_MASK32, HASH_MUL, Tier, protected_newest


def prototype(keys: np.ndarray) -> np.ndarray:
    """keys [H, N, D] -> normalised mean key [D] (float32)."""
    v = keys.astype(np.float32).reshape(-1, keys.shape[-1]).mean(axis=0, dtype=np.float32)
    return (v / max(float(np.linalg.norm(v)), 1e-12)).astype(np.float32)


def distance(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.float32(1.0) - np.dot(a, b).astype(np.float32))


def kcenter_keep(cands: list[int], protos: dict[int, np.ndarray], newest: int, capacity: int, recent: int) -> list[int]:
    """Greedy farthest-first from the newest frame (recent newest frames seed it); ties -> older."""
    by_age = sorted(cands, reverse=True)
    seeds = [newest] + sorted(f for f in by_age[: protected_newest(recent)] if f != newest)
    chosen = list(seeds)
    cover = {c: min(distance(protos[c], protos[q]) for q in chosen) for c in cands if c not in chosen}
    while len(chosen) < capacity and cover:
        best = max(cover.values())
        pick = min(c for c, m in cover.items() if m == best)
        chosen.append(pick)
        del cover[pick]
        for c in cover:
            cover[c] = min(cover[c], distance(protos[c], protos[pick]))
    return chosen


def _mix(x: int) -> int:
    x = (((x >> 16) ^ x) * HASH_MUL) & HASH_MASK32
    x = (((x >> 16) ^ x) * HASH_MUL) & HASH_MASK32
    return (x >> 16) ^ x


def random_score(seed: int, step: int, layer: int, stream: int, frame: int) -> int:
    # The lane (stream) does not enter the draw (issue 29): a source draws the same in any lane as alone.
    h = _mix((step * HASH_GOLDEN + seed) & HASH_MASK32)
    h = _mix(h ^ layer)
    return _mix(h ^ frame)


def laplacian_variance(image: np.ndarray) -> float:
    """image [3, H, W] RGB -> variance of the 3x3 Laplacian of its luma, reflect-101 border."""
    img = image.astype(np.float32)
    gray = (0.299 * img[0] + 0.587 * img[1] + 0.114 * img[2]).astype(np.float32)
    p = np.pad(gray, 1, mode="reflect")
    lap = p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4 * p[1:-1, 1:-1]
    return float(lap.var())


class Oracle:
    """Simulates one stream set; ``retained[l][b]`` is the sorted list of kept frames after each frame."""

    #: The policies :meth:`_evict` has a rule for (written from docs/design.md, not from fvkv's code).
    RULES = ("kcenter", "fifo", "random", "temporal")

    def __init__(
        self,
        *,
        layers: int,
        batch: int,
        mid_capacity: int,
        recent: int = 0,
        num_anchors: int = 0,
        keep_first: bool = True,
        policy: str = "kcenter",
        anchor_gap: int = 20,
        tau_conf: float = 0.25,
        tau_novel: float = 0.05,
        anchor_window: int = 32,
        seed: int = 0,
    ):
        self.L, self.B, self.M, self.K = layers, batch, mid_capacity, recent
        self.A, self.keep_first, self.policy = num_anchors, keep_first, policy
        self.gap, self.tau_conf, self.tau_novel, self.W, self.seed = (
            anchor_gap,
            tau_conf,
            tau_novel,
            anchor_window,
            seed,
        )
        self.t = 0
        self.protos = [[{} for _ in range(batch)] for _ in range(layers)]
        self.mid = [[[] for _ in range(batch)] for _ in range(layers)]
        self.first = [None] * batch
        self.anchors = [[] for _ in range(batch)]  # historical anchors, oldest first
        self.signatures = [{} for _ in range(batch)]  # frame -> pose signature (first frame too)
        self.last_anchor = [0] * batch
        self.window = [[] for _ in range(batch)]  # (q, s) of the last W frames with statistics

    # -- anchor tier
    def _promote(self, b: int, stats) -> bool:
        if stats is None:
            return False
        conf, image, pose = (np.asarray(x, dtype=np.float32) for x in stats)
        q = float(conf[b].astype(np.float32).mean())
        s = laplacian_variance(image[b])
        sig = pose[b, :7].astype(np.float64)
        sig = sig / max(float(np.linalg.norm(sig)), 1e-12)
        self.window[b] = (self.window[b] + [(q, s)])[-self.W :]
        if self.t == 0 and self.keep_first:
            self.signatures[b][0] = sig
        if self.A == 0:
            return False
        qs = [w[0] for w in self.window[b]]
        ss = [w[1] for w in self.window[b]]
        qn = (q - min(qs)) / max(max(qs) - min(qs), 1e-12)
        sn = (s - min(ss)) / max(max(ss) - min(ss), 1e-12)
        current = ([0] if (self.keep_first and 0 in self.signatures[b]) else []) + self.anchors[b]
        novelty = min((1.0 - float(np.dot(sig, self.signatures[b][a])) for a in current), default=math.inf)
        ok = (
            self.t - self.last_anchor[b] >= self.gap
            and qn * sn >= self.tau_conf
            and novelty >= self.tau_novel
            and self.t > 0
        )
        if ok:
            self.signatures[b][self.t] = sig
            self.last_anchor[b] = self.t
        return ok

    # -- mid-term policies
    def _evict(self, l: int, b: int, cands: list[int]) -> int:
        newest = self.t
        protected = set(sorted(cands, reverse=True)[: protected_newest(self.K)])
        evictable = [c for c in cands if c not in protected]
        if self.policy == "kcenter":
            kept = kcenter_keep(cands, self.protos[l][b], newest, self.M, self.K)
            (gone,) = [c for c in cands if c not in kept]
            return gone
        if self.policy == "fifo":
            return min(evictable)
        if self.policy == "random":
            scores = {c: random_score(self.seed, self.t, l, b, c) for c in evictable}
            best = max(scores.values())
            return min(c for c, v in scores.items() if v == best)
        if self.policy == "temporal":
            ordered = sorted(cands)
            spans = {}
            for i, c in enumerate(ordered[:-1]):
                left = ordered[i - 1] if i > 0 else 0
                spans[c] = ordered[i + 1] - left
            spans = {c: v for c, v in spans.items() if c in evictable}
            best = min(spans.values())
            return min(c for c, v in spans.items() if v == best)
        raise ValueError(self.policy)

    def step(self, keys: list[np.ndarray], stats=None) -> None:
        """keys[l]: [B, H, N, D] of frame t; stats: (confidence, image, pose_enc) numpy or None."""
        t = self.t
        promoted = [False] * self.B
        dropped = [None] * self.B
        for b in range(self.B):
            promoted[b] = self._promote(b, stats)
            if promoted[b]:
                if len(self.anchors[b]) == self.A:
                    dropped[b] = self.anchors[b].pop(0)
                self.anchors[b].append(t)
        for l in range(self.L):
            for b in range(self.B):
                self.protos[l][b][t] = prototype(keys[l][b])
                if t == 0 and self.keep_first:
                    self.first[b] = 0
                    continue
                if promoted[b]:
                    continue
                cands = self.mid[l][b] + [t]
                if len(cands) > self.M:
                    cands.remove(self._evict(l, b, cands))
                self.mid[l][b] = cands
        self.t += 1

    def retained(self, l: int, b: int) -> list[int]:
        first = [0] if (self.keep_first and self.t > 0) else []
        return sorted(first + self.anchors[b] + self.mid[l][b])

    def tiers(self, l: int, b: int) -> dict[str, list[int]]:
        return {
            "first": [0] if (self.keep_first and self.t > 0) else [],
            "anchors": sorted(self.anchors[b]),
            "mid": sorted(self.mid[l][b]),
        }

    def tier_codes(self, l: int, b: int) -> dict[int, int]:
        """Retained frame -> the ``Tier`` code its slot must carry."""
        tiers = self.tiers(l, b)
        codes = {f: int(Tier.MID) for f in tiers["mid"]}
        codes.update({f: int(Tier.ANCHOR) for f in tiers["anchors"]})
        codes.update({f: int(Tier.FIRST) for f in tiers["first"]})
        return codes
