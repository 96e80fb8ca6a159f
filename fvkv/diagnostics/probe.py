"""Measuring one cache frame by frame: :class:`PolicyProbe`, and :class:`DiagnoseResult`, what a run measured.

A probe reads a cache only through its public accessors (``token_frames``, ``attn_mask``, ``frame_ids``,
``nbytes``) and the keys ``update`` returned, so it works the same on the frame-level
:class:`~fvkv.FrameKVCache` and the token-level :class:`~fvkv.TokenKVCache`. The measures are those of
:mod:`fvkv.diagnostics.metrics`.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from fvkv.diagnostics import metrics as dx

CSV_FIELDS = (
    "frame",
    "policy",
    "layer",
    "delta_k",
    "bound",
    "a_r",
    "a_n",
    "dispersion",
    "entropy",
    "s_eff",
    "attended_tokens",
    "retained_frames",
    "retained_tokens",
    "covering_radius",
    "cache_bytes",
    "unbounded_bytes",
)


def attended_frames(cache, layer: int, frame: int) -> torch.Tensor:
    """Frame of every key the new frame attends to in ``layer`` (between ``update`` and ``end_frame``).

    Parameters
    ----------
    cache : FrameKVCache or TokenKVCache
        Right after ``cache.update(..., layer)`` of frame ``frame``.
    layer, frame : int

    Returns
    -------
    LongTensor[B, S, T]
        S = 1 (one selection shared by heads) or H (token-level per-head selection); ``frame`` for the slots
        the new frame was written to, -1 for empty slots.
    """
    frames = cache.token_frames(layer)
    # Until end_frame the cache may still mark the new frame's slots free: then they are the free slots
    # attention looks at (every free slot once the pool is full, when the mask is None).
    mask = cache.attn_mask()
    free = frames < 0
    attended_free = free if mask is None else free & mask[:, :, 0, :]
    current = (frames == frame) | attended_free
    counts = current.sum(dim=2)
    if bool((counts != cache.cfg.tokens_per_frame).any()):
        raise RuntimeError(
            f"could not locate the new frame's {cache.cfg.tokens_per_frame} tokens in layer {layer} "
            f"(found {counts.flatten().tolist()}): was update() called for this layer?"
        )
    return torch.where(current, frame, frames)


def query_index(frame: int, tokens: int, queries: int, seed: int) -> torch.Tensor:
    """Which of the new frame's ``tokens`` serve as queries: ``min(queries, tokens)`` sorted indices.

    Drawn from a generator seeded by (seed, frame), so every policy (and every pass over the stream)
    measures the same queries.
    """
    if queries >= tokens:
        return torch.arange(tokens)
    gen = torch.Generator().manual_seed(seed * 1_000_003 + frame)
    return torch.randperm(tokens, generator=gen)[:queries].sort().values


def finite_mean(values) -> float:
    """Mean of the values that are not NaN (NaN when none is)."""
    finite = [v for v in values if not math.isnan(v)]
    return statistics.fmean(finite) if finite else float("nan")


@dataclass
class PolicyProbe:
    """Measures one cache at its probed layers, frame by frame (stream 0 of the batch).

    Per frame: :meth:`begin_frame`, then :meth:`observe` after each probed layer's ``update``, then
    :meth:`end_frame` after the cache's ``end_frame``.
    """

    policy: str
    window: int
    layers: Sequence[int]
    heatmap_layer: int
    cache: object = None
    rows: list[dict] = field(default_factory=list)
    retention: list[torch.Tensor] = field(default_factory=list)
    frame: int = -1
    _current: dict[int, dict] = field(default_factory=dict)
    _protos: dict[int, list[torch.Tensor]] = field(default_factory=dict)

    def begin_frame(self, frame: int) -> None:
        self.frame = frame
        self._current = {}

    def observe(self, layer: int, queries: torch.Tensor, keys: torch.Tensor) -> None:
        """Measure layer ``layer``'s attention of the current frame.

        Parameters
        ----------
        layer : int
        queries : Tensor[B, H, Q, D]
            A sample of the new frame's queries.
        keys : Tensor[B, H, T, D]
            The K the cache's ``update`` just returned (its ``attn_mask()`` describes it).
        """
        t, w = self.frame, self.window
        frames = attended_frames(self.cache, layer, t)[0]  # [S, T]
        k = keys[0]  # [H, T, D]
        valid = frames >= 0
        local = valid & (t - frames < w)
        groups = torch.unique(frames.clamp_min(0), return_inverse=True)[1]
        a_r, a_n, spread = dx.contrast_terms(k, local, groups, valid)  # [H] each
        # Per-frame spread of the retained keys, averaged over the frames (and heads) attention sees.
        disp = dx.group_dispersion(k, groups, valid)
        dispersion = float(disp[~disp.isnan()].mean())
        q = queries[0].float()
        scale = 1.0 / math.sqrt(k.shape[-1])
        scores = (q @ k.float().transpose(-1, -2)) * scale  # [H, Q, T]
        scores = scores.masked_fill(~valid[:, None, :], float("-inf"))
        entropy = dx.attention_entropy(scores)  # [H, Q]
        current = frames == t
        new_keys = torch.stack([k[h][current[h % current.shape[0]]] for h in range(k.shape[0])])  # [H, N, D]
        self._protos.setdefault(layer, []).append(dx.frame_prototypes(new_keys))
        has_n = bool((valid & ~local).any())
        self._current[layer] = {
            "delta_k": float((a_r - a_n).mean()) if has_n else float("nan"),
            "bound": float((1.0 - 0.5 * spread - a_n).mean()) if has_n else float("nan"),
            "a_r": float(a_r.mean()),
            "a_n": float(a_n.mean()) if has_n else float("nan"),
            "dispersion": dispersion,
            "entropy": float(entropy.mean()),
            "s_eff": float(entropy.exp().mean()),
            "attended_tokens": float(valid.sum(dim=1).float().mean()),
        }

    def end_frame(self, unbounded_bytes: int) -> None:
        """Record what each probed layer retains after the cache's ``end_frame``."""
        cache, t = self.cache, self.frame
        N = cache.cfg.tokens_per_frame
        missing = [l for l in self.layers if l not in self._current]
        if missing:
            raise RuntimeError(f"layers {missing} were not observed in frame {t}")
        for layer in self.layers:
            ids = cache.frame_ids(layer)[0]
            ids = ids[ids >= 0]
            token_frames = cache.token_frames(layer)[0]  # [S, T]
            retained_tokens = float((token_frames >= 0).sum(dim=1).float().mean())
            share = dx.token_retention(token_frames, t + 1, N)
            history = torch.stack(self._protos[layer])
            radius = dx.covering_radius(history[ids.to(history.device)], history) if ids.numel() else float("nan")
            if layer == self.heatmap_layer:
                self.retention.append(share)
            self.rows.append(
                {
                    "frame": t,
                    "policy": self.policy,
                    "layer": layer,
                    **self._current[layer],
                    "retained_frames": int(ids.numel()),
                    "retained_tokens": retained_tokens,
                    "covering_radius": radius,
                    "cache_bytes": cache.nbytes(),
                    "unbounded_bytes": unbounded_bytes,
                }
            )

    def heatmap(self) -> torch.Tensor:
        """Retention heatmap of the heatmap layer: Tensor[frames, frames], share of frame f held after step s."""
        frames = len(self.retention)
        out = torch.zeros(frames, frames)
        for s, row in enumerate(self.retention):
            out[s, : row.numel()] = row
        return out


@dataclass
class DiagnoseResult:
    """What a diagnose run measured: per-policy probes and the run's description."""

    probes: dict[str, PolicyProbe]
    source: str
    budget_tokens: int
    tokens_per_frame: int
    mid_capacity: int
    window: int
    queries: int
    layers: list[int]

    @property
    def frames(self) -> int:
        return len(next(iter(self.probes.values())).retention)

    def rows(self) -> list[dict]:
        """Every CSV row, by frame, then policy (in run order), then layer."""
        order = {p: i for i, p in enumerate(self.probes)}
        rows = [r for probe in self.probes.values() for r in probe.rows]
        return sorted(rows, key=lambda r: (r["frame"], order[r["policy"]], r["layer"]))

    def steady_from(self) -> int:
        """First frame at which every cache is full (the budget is reached); 0 if the stream is shorter."""
        start = self.budget_tokens // self.tokens_per_frame - 1
        return start if start < self.frames else 0

    @property
    def filled(self) -> bool:
        """Whether the caches filled within the stream (from then on each frame evicts one)."""
        return self.budget_tokens // self.tokens_per_frame - 1 < self.frames

    def summary(self) -> dict:
        """Means per policy over the steady-state frames (over every frame when the caches never fill).

        ``steady_state_from_frame`` is the first frame averaged, ``caches_filled`` says whether any frame was
        evicted. A measure no averaged frame defines is None (``Delta_k`` and its bound need keys older than
        the window; a stream of at most ``window`` frames has none).
        """
        start = self.steady_from()
        out = {
            "source": self.source,
            "frames": self.frames,
            "budget_tokens_per_layer": self.budget_tokens,
            "tokens_per_frame": self.tokens_per_frame,
            "mid_capacity": self.mid_capacity,
            "window": self.window,
            "queries_per_frame": self.queries,
            "layers": self.layers,
            "steady_state_from_frame": start,
            "caches_filled": self.filled,
            "policies": {},
        }
        for policy, probe in self.probes.items():
            rows = [r for r in probe.rows if r["frame"] >= start]
            means = {
                name: finite_mean(r[name] for r in rows)
                for name in (
                    "delta_k",
                    "bound",
                    "a_r",
                    "a_n",
                    "dispersion",
                    "entropy",
                    "s_eff",
                    "covering_radius",
                    "retained_frames",
                    "retained_tokens",
                    "attended_tokens",
                )
            }
            out["policies"][policy] = {k: (None if math.isnan(v) else v) for k, v in means.items()} | {
                "cache_bytes": probe.rows[-1]["cache_bytes"]
            }
        return out

    def summary_text(self) -> str:
        s = self.summary()
        frames, start = s["frames"], s["steady_state_from_frame"]
        fill_frame = self.budget_tokens // self.tokens_per_frame - 1
        if s["caches_filled"]:
            span = f"means over frames {start}-{frames - 1} (every cache full) and the measured layers:"
        else:
            span = (
                f"means over all {frames} frames and the measured layers; the stream ends before the caches fill "
                f"(at frame {fill_frame}): nothing was evicted, so every policy holds every frame"
            )
        lines = [
            f"fvkv diagnose: {s['source']}, {frames} frames, layers {s['layers']}",
            f"budget per layer: {s['budget_tokens_per_layer']} tokens = first frame + M={s['mid_capacity']} frames "
            f"+ the current frame ({s['tokens_per_frame']} tokens each); window w={s['window']}; "
            f"{s['queries_per_frame']} queries per frame",
            span,
            f"{'policy':<16}{'Delta_k':>9}{'bound':>8}{'A_R':>7}{'A_N':>8}{'s_eff':>9}{'of keys':>9}{'disp.':>8}"
            f"{'cover r':>9}{'frames':>8}{'MiB':>8}",
        ]

        def num(value, width, digits):
            return f"{'n/a':>{width}}" if value is None else f"{value:>{width}.{digits}f}"

        for policy, m in s["policies"].items():
            lines.append(
                f"{policy:<16}{num(m['delta_k'], 9, 3)}{num(m['bound'], 8, 3)}{num(m['a_r'], 7, 3)}"
                f"{num(m['a_n'], 8, 3)}{num(m['s_eff'], 9, 1)}{num(m['attended_tokens'], 9, 0)}"
                f"{num(m['dispersion'], 8, 3)}{num(m['covering_radius'], 9, 3)}"
                f"{num(m['retained_frames'], 8, 1)}{m['cache_bytes'] / 2**20:>8.2f}"
            )
        if all(m["delta_k"] is None for m in s["policies"].values()):
            lines.append(
                f"Delta_k, its bound and A_N: n/a, they need keys older than the window (w={s['window']}), "
                f"which a stream of {frames} frames does not have."
            )
        lines.append(
            "Delta_k = A_R - A_N, A_R (A_N) = mean cosine of the last w frames' keys (of the older keys) to "
            "the normalised mean direction mu_R of the last w frames' keys; bound = 1 - (1/2) sum_t w_t "
            "sigma_t^2 - A_N; s_eff = exp(attention entropy), keys effectively read; disp. = mean "
            "per-frame spread sigma_t^2 of the retained keys; cover r = k-center covering radius of the "
            "retained frames over all frames seen (lower covers history better); frames = frames with a "
            "retained token."
        )
        return "\n".join(lines)
