"""``fvkv diagnose``: measure what frame-level and token-level retention do to attention, under one budget.

Runs the same stream through one cache per policy (default ``kcenter``, ``fifo`` and ``token_diversity``),
all holding the same number of tokens per layer (first frame + M frames + the current frame), and at every
frame and global layer measures, over the keys the new frame attends to:

- the directional contrast ``Delta_k = A_R - A_N`` (R = keys of the last ``--window`` frames) and the
  paper's bound ``1 - (1/2) sum_t w_t sigma_t^2 - A_N``;
- the attention entropy and effective memory size ``s_eff = exp(H)`` of a sample of the new frame's queries;
- the mean per-frame directional dispersion of the retained keys;
- the k-center covering radius of the retained frames over every frame seen;
- which frames (or which share of each frame's tokens) the cache holds, and its memory.

By default the stream is the demo's simulated camera route (:mod:`fvkv.synthetic`): it has keys but no
queries, so the new frame's keys stand in for its queries (a query then scores highest against keys that
point its way, as a real query does against keys of the same place). With ``--checkpoint`` the stream is
StreamVGGT's global attention on ``--input`` frames, and the queries are the new frame's real post-RoPE
queries, read by a hook on the patched global attention. Only the aggregator runs there: global attention
is all the diagnostics look at, and no head feeds back into it.

Writes ``diagnose.csv`` (one row per frame, policy and layer), ``summary.txt`` and ``summary.json``, and
PNG plots: ``delta_k.png``, ``s_eff.png``, ``memory.png`` and ``retention_<policy>.png`` per policy.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from fvkv import diagnostics as dx
from fvkv.config import POLICIES, FrameKVConfig

DEFAULT_POLICIES = ("kcenter", "fifo", "token_diversity")
CSV_FIELDS = ("frame", "policy", "layer", "delta_k", "bound", "a_r", "a_n", "dispersion", "entropy", "s_eff",
              "attended_tokens", "retained_frames", "retained_tokens", "covering_radius", "cache_bytes",
              "unbounded_bytes")


# ---------------------------------------------------------------------------------------------- CLI
def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "diagnose", help="directional contrast, attention entropy, coverage and memory of several policies "
                         "under one budget (CSV + PNG)",
        description=__doc__, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--frames", type=int, default=300,
                   help="stream length (simulated stream), or the most frames read from --input")
    p.add_argument("--mid-capacity", type=int, default=8,
                   help="M: each cache holds first frame + M frames + the current frame, in tokens")
    p.add_argument("--policies", nargs="+", default=list(DEFAULT_POLICIES), choices=list(POLICIES),
                   help="policies to compare under the same budget")
    p.add_argument("--window", type=int, default=4,
                   help="w: R = keys of the last w frames (the query's own frame included), N = the rest")
    p.add_argument("--queries", type=int, default=16,
                   help="queries sampled from the new frame's tokens per frame (the same for every policy)")
    p.add_argument("--probe-layers", type=int, nargs="+", default=None,
                   help="global layers to measure (omitted: every layer)")
    p.add_argument("--heatmap-layer", type=int, default=0, help="layer whose retention the heatmaps show")
    p.add_argument("--layers", type=int, default=2, help="layers of the simulated model")
    p.add_argument("--heads", type=int, default=4, help="attention heads of the simulated model")
    p.add_argument("--tokens", type=int, default=32, help="tokens per frame of the simulated model")
    p.add_argument("--head-dim", type=int, default=32, help="head dimension of the simulated model")
    p.add_argument("--places", type=int, default=12, help="distinct places on the simulated route")
    p.add_argument("--noise", type=float, default=0.6,
                   help="token noise of the simulated keys relative to their place direction")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated stream and of the query sample")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="StreamVGGT checkpoint: diagnose StreamVGGT's global attention instead of the simulation")
    p.add_argument("--input", type=Path, default=None,
                   help="with --checkpoint: folder of images, a video file, or one image")
    p.add_argument("--stride", type=int, default=1, help="with --checkpoint: keep every n-th input frame")
    p.add_argument("--device", default="auto", help="'auto' (CUDA if available), 'cpu' or 'cuda'")
    p.add_argument("--backend", default="auto", choices=["auto", "triton", "torch"],
                   help="op backend of the frame-level caches (token_diversity runs on torch)")
    p.add_argument("--out", type=Path, default=Path("fvkv-diagnose"), help="output folder")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=run)


def _check_args(args: argparse.Namespace) -> None:
    for option, minimum in (("frames", 1), ("mid_capacity", 1), ("window", 1), ("queries", 1), ("layers", 1),
                            ("heads", 1), ("tokens", 1), ("head_dim", 1), ("places", 1), ("stride", 1),
                            ("seed", 0), ("heatmap_layer", 0)):
        if getattr(args, option) < minimum:
            raise SystemExit(f"fvkv diagnose: --{option.replace('_', '-')} must be >= {minimum}, "
                             f"got {getattr(args, option)}")
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise SystemExit(f"fvkv diagnose: --noise must be a finite number >= 0, got {args.noise}")
    if len(set(args.policies)) != len(args.policies):
        raise SystemExit(f"fvkv diagnose: --policies lists a policy twice: {args.policies}")
    if args.checkpoint is None and args.input is not None:
        raise SystemExit("fvkv diagnose: --input needs --checkpoint (without it the stream is simulated)")
    if args.checkpoint is not None:
        if args.input is None:
            raise SystemExit("fvkv diagnose: --checkpoint needs --input (a folder of images, a video or an image)")
        if not args.checkpoint.is_file():
            raise SystemExit(f"fvkv diagnose: checkpoint not found: {args.checkpoint}")
        if not args.input.exists():
            raise SystemExit(f"fvkv diagnose: input not found: {args.input}")


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    device = torch.device("cuda" if (args.device == "auto" and torch.cuda.is_available()) else
                          ("cpu" if args.device == "auto" else args.device))
    if device.type == "cpu":
        # The per-frame work is many tiny ops; intra-op threads only add wake-up latency (see fvkv demo).
        torch.set_num_threads(1)
    common = dict(policies=args.policies, mid_capacity=args.mid_capacity, window=args.window,
                  queries=args.queries, probe_layers=args.probe_layers, heatmap_layer=args.heatmap_layer,
                  seed=args.seed, backend=args.backend, progress=not args.no_progress)
    try:
        if args.checkpoint is None:
            from fvkv.synthetic import SyntheticStreamSpec

            spec = SyntheticStreamSpec(frames=args.frames, num_layers=args.layers, num_heads=args.heads,
                                       tokens_per_frame=args.tokens, head_dim=args.head_dim,
                                       num_places=args.places, noise=args.noise, seed=args.seed)
            result = diagnose_simulated(spec, device=device, **common)
        else:
            # The module, not the names, so a test can stand in a small model for load_streamvggt.
            import fvkv.integrations.streamvggt as adapter

            try:
                model = adapter.load_streamvggt(args.checkpoint, device=device)
            except ImportError as err:
                raise SystemExit(f"fvkv diagnose: {err}") from None
            result = diagnose_streamvggt(model, args.input, device=device, stride=args.stride,
                                         max_frames=args.frames, **common)
    except ValueError as err:
        raise SystemExit(f"fvkv diagnose: {err}") from None
    written = write_outputs(result, args.out, plot=not args.no_plot)
    print(result.summary_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


# ---------------------------------------------------------------------------------------------- measuring
def slot_frames(cache, layer: int, frame: int) -> torch.Tensor:
    """Frame of the key in every slot of ``layer`` while frame ``frame`` attends (between update and end_frame).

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
    if hasattr(cache, "token_frames"):
        frames = cache.token_frames(layer)
    else:
        # FrameKVCache has no per-token accessor: its slot table (a state tensor) maps slot -> frame,
        # and every token of a slot belongs to that slot's frame.
        frames = cache.slot_frame[layer][:, None, :].repeat_interleave(cache.cfg.tokens_per_frame, dim=2)
    # The new frame's slots are still marked free until end_frame: they are the free slots attention may
    # look at (all free slots once the pool is full, when the mask is None).
    free = frames < 0
    mask = cache.attn_mask()
    current = free if mask is None else free & mask[:, :, 0, :]
    counts = current.sum(dim=2)
    if bool((counts != cache.cfg.tokens_per_frame).any()):
        raise RuntimeError(f"could not locate the new frame's {cache.cfg.tokens_per_frame} tokens in layer {layer} "
                           f"(found {counts.flatten().tolist()}): was update() called for this layer?")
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


def _mean(values) -> float:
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
        frames = slot_frames(self.cache, layer, t)[0]                   # [S, T]
        k = keys[0]                                                     # [H, T, D]
        valid = frames >= 0
        local = valid & (t - frames < w)
        groups = torch.unique(frames.clamp_min(0), return_inverse=True)[1]
        a_r, a_n, spread = dx.contrast_terms(k, local, groups, valid)   # [H] each
        # Per-frame spread of the retained keys, averaged over the frames (and heads) attention sees.
        disp = dx.group_dispersion(k, groups, valid)
        dispersion = float(disp[~disp.isnan()].mean())
        q = queries[0].float()
        scale = 1.0 / math.sqrt(k.shape[-1])
        scores = (q @ k.float().transpose(-1, -2)) * scale             # [H, Q, T]
        scores = scores.masked_fill(~valid[:, None, :], float("-inf"))
        entropy = dx.attention_entropy(scores)                          # [H, Q]
        current = frames == t
        new_keys = torch.stack([k[h][current[h % current.shape[0]]] for h in range(k.shape[0])])  # [H, N, D]
        self._protos.setdefault(layer, []).append(dx.frame_prototypes(new_keys))
        has_n = bool((valid & ~local).any())
        self._current[layer] = {
            "delta_k": float((a_r - a_n).mean()) if has_n else float("nan"),
            "bound": float((1.0 - 0.5 * spread - a_n).mean()) if has_n else float("nan"),
            "a_r": float(a_r.mean()), "a_n": float(a_n.mean()) if has_n else float("nan"),
            "dispersion": dispersion, "entropy": float(entropy.mean()), "s_eff": float(entropy.exp().mean()),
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
            if hasattr(cache, "token_frames"):
                token_frames = cache.token_frames(layer)[0]                 # [S, T]
                retained_tokens = float((token_frames >= 0).sum(dim=1).float().mean())
                share = dx.token_retention(token_frames, t + 1, N)
            else:
                retained_tokens = float(ids.numel() * N)
                share = torch.zeros(t + 1)
                share[ids.cpu()] = 1.0
            history = torch.stack(self._protos[layer])
            radius = dx.covering_radius(history[ids.to(history.device)], history) if ids.numel() else float("nan")
            if layer == self.heatmap_layer:
                self.retention.append(share)
            self.rows.append({"frame": t, "policy": self.policy, "layer": layer, **self._current[layer],
                              "retained_frames": int(ids.numel()), "retained_tokens": retained_tokens,
                              "covering_radius": radius, "cache_bytes": cache.nbytes(),
                              "unbounded_bytes": unbounded_bytes})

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

    def summary(self) -> dict:
        start = self.steady_from()
        out = {"source": self.source, "frames": self.frames, "budget_tokens_per_layer": self.budget_tokens,
               "tokens_per_frame": self.tokens_per_frame, "mid_capacity": self.mid_capacity, "window": self.window,
               "queries_per_frame": self.queries, "layers": self.layers, "steady_state_from_frame": start,
               "policies": {}}
        for policy, probe in self.probes.items():
            rows = [r for r in probe.rows if r["frame"] >= start]
            out["policies"][policy] = {
                name: _mean(r[name] for r in rows)
                for name in ("delta_k", "bound", "a_r", "a_n", "dispersion", "entropy", "s_eff", "covering_radius",
                             "retained_frames", "retained_tokens", "attended_tokens")
            } | {"cache_bytes": probe.rows[-1]["cache_bytes"]}
        return out

    def summary_text(self) -> str:
        s = self.summary()
        lines = [
            f"fvkv diagnose: {s['source']}, {s['frames']} frames, layers {s['layers']}",
            f"budget per layer: {s['budget_tokens_per_layer']} tokens = first frame + M={s['mid_capacity']} frames "
            f"+ the current frame ({s['tokens_per_frame']} tokens each); window w={s['window']}; "
            f"{s['queries_per_frame']} queries per frame",
            f"means over frames >= {s['steady_state_from_frame']} and the measured layers:",
            f"{'policy':<16}{'Delta_k':>9}{'bound':>8}{'s_eff':>9}{'of keys':>9}{'disp.':>8}{'cover r':>9}"
            f"{'frames':>8}{'MiB':>8}",
        ]
        for policy, m in s["policies"].items():
            lines.append(f"{policy:<16}{m['delta_k']:>9.3f}{m['bound']:>8.3f}{m['s_eff']:>9.1f}"
                         f"{m['attended_tokens']:>9.0f}{m['dispersion']:>8.3f}{m['covering_radius']:>9.3f}"
                         f"{m['retained_frames']:>8.1f}{m['cache_bytes'] / 2**20:>8.2f}")
        lines.append("Delta_k = A_R - A_N (mean-direction energy of the last w frames' keys minus the rest's); "
                     "s_eff = exp(attention entropy), keys effectively read; disp. = mean per-frame spread "
                     "sigma_t^2 of the retained keys; cover r = k-center covering radius of the retained frames "
                     "over all frames seen (lower covers history better); frames = frames with a retained token.")
        return "\n".join(lines)


def _budget_config(cfg: FrameKVConfig, policy: str) -> FrameKVConfig:
    return cfg.replace(policy=policy, backend="torch" if policy == "token_diversity" else cfg.backend)


def _make_cache(cfg: FrameKVConfig, device):
    if cfg.policy == "token_diversity":
        from fvkv.token_cache import TokenKVCache

        return TokenKVCache(cfg, device=device)
    from fvkv.cache import FrameKVCache

    return FrameKVCache(cfg, device=device)


def _check_common(policies, mid_capacity, window, queries, num_layers, probe_layers, heatmap_layer) -> list[int]:
    if not policies:
        raise ValueError("policies must name at least one policy")
    unknown = [p for p in policies if p not in POLICIES]
    if unknown:
        raise ValueError(f"policies {unknown} are not among {POLICIES}")
    if len(set(policies)) != len(policies):
        raise ValueError(f"policies lists a policy twice: {list(policies)}")
    for name, value in (("mid_capacity", mid_capacity), ("window", window), ("queries", queries)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an int >= 1, got {value!r}")
    layers = list(range(num_layers)) if probe_layers is None else sorted(set(probe_layers))
    bad = [l for l in layers if not 0 <= l < num_layers]
    if bad or not layers:
        raise ValueError(f"probe_layers must be layers in [0, {num_layers}), got {probe_layers}")
    if heatmap_layer not in layers:
        raise ValueError(f"heatmap_layer must be one of the probed layers {layers}, got {heatmap_layer}")
    return layers


def diagnose_simulated(spec, *, policies: Sequence[str] = DEFAULT_POLICIES, mid_capacity: int = 8, window: int = 4,
                       queries: int = 16, probe_layers: Sequence[int] | None = None, heatmap_layer: int = 0,
                       seed: int = 0, device: torch.device | str = "cpu", backend: str = "auto",
                       progress: bool = False) -> DiagnoseResult:
    """Diagnose every policy on the simulated camera-route stream (the new frame's keys act as its queries).

    Parameters
    ----------
    spec : fvkv.synthetic.SyntheticStreamSpec
    policies : sequence of str
        Cache policies, each under the same token budget ``(1 + mid_capacity + 1) * spec.tokens_per_frame``.
    mid_capacity, window, queries : int
        M; w of ``Delta_k``; queries sampled per frame.
    probe_layers : sequence of int, optional
        Layers to measure (default all); ``heatmap_layer`` must be one of them.
    seed : int
        Seed of the query sample.
    device, backend
        Where the caches run; the frame-level caches' op backend.
    progress : bool

    Returns
    -------
    DiagnoseResult
    """
    from tqdm import tqdm

    from fvkv.synthetic import SyntheticStream

    layers = _check_common(policies, mid_capacity, window, queries, spec.num_layers, probe_layers, heatmap_layer)
    device = torch.device(device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    base = FrameKVConfig(num_layers=spec.num_layers, num_heads=spec.num_heads, head_dim=spec.head_dim,
                         tokens_per_frame=spec.tokens_per_frame, mid_capacity=mid_capacity, dtype=dtype,
                         backend=backend)
    caches = {p: _make_cache(_budget_config(base, p), device) for p in policies}
    probes = {p: PolicyProbe(p, window, layers, heatmap_layer, cache=caches[p]) for p in policies}
    frame_bytes = 2 * spec.num_layers * spec.num_heads * spec.tokens_per_frame * spec.head_dim * dtype.itemsize
    stream = SyntheticStream(spec, device=device, dtype=dtype)
    for t, keys, values, _ in tqdm(stream, total=len(stream), desc="fvkv diagnose", unit="frame",
                                   disable=not progress):
        idx = query_index(t, spec.tokens_per_frame, queries, seed).to(device)
        for policy, cache in caches.items():
            probe = probes[policy]
            probe.begin_frame(t)
            for l in range(spec.num_layers):
                k_all, _ = cache.update(keys[l], values[l], l)
                if l in layers:
                    probe.observe(l, keys[l][:, :, idx], k_all)
            cache.end_frame()
            probe.end_frame((t + 1) * frame_bytes)
    return DiagnoseResult(probes, source="simulated camera route (queries = the new frame's keys)",
                          budget_tokens=base.num_slots * spec.tokens_per_frame, tokens_per_frame=spec.tokens_per_frame,
                          mid_capacity=mid_capacity, window=window, queries=queries, layers=layers)


def diagnose_streamvggt(model, frames, *, policies: Sequence[str] = DEFAULT_POLICIES, mid_capacity: int = 8,
                        window: int = 4, queries: int = 16, probe_layers: Sequence[int] | None = None,
                        heatmap_layer: int = 0, seed: int = 0, device: torch.device | str | None = None,
                        backend: str = "auto", stride: int = 1, max_frames: int | None = None,
                        dtype: torch.dtype | None = None, progress: bool = False) -> DiagnoseResult:
    """Diagnose every policy on StreamVGGT's global attention (one pass over ``frames`` per policy).

    Parameters
    ----------
    model : StreamVGGT (unpatched)
        Patched here per policy and reverted afterwards.
    frames : anything :func:`fvkv.integrations.frames.iter_frames` reads
        A folder, a video, image paths, or a Tensor[T, 3, H, W] in [0, 1] (not a one-shot iterator: it
        is read once per policy).
    policies, mid_capacity, window, queries, probe_layers, heatmap_layer, seed
        As for :func:`diagnose_simulated`; the queries are the new frame's post-RoPE queries, read by a
        forward pre-hook on each patched global attention.
    device : optional
        Defaults to the model's device.
    backend : str
        Op backend of the frame-level caches.
    stride, max_frames : int
        Frame sub-sampling (stride first, then the cap).
    dtype : torch.dtype, optional
        Autocast dtype of the aggregator (default bf16 on CUDA, none on the CPU).
    progress : bool

    Returns
    -------
    DiagnoseResult
    """
    if hasattr(frames, "__next__"):
        raise ValueError("frames must be re-readable (a path, a list or a tensor), not an iterator: it is read "
                         "once per policy")
    num_layers = len(model.aggregator.global_blocks)
    layers = _check_common(policies, mid_capacity, window, queries, num_layers, probe_layers, heatmap_layer)
    device = torch.device(device) if device is not None else next(model.parameters()).device
    amp_dtype = dtype if dtype is not None else (torch.bfloat16 if device.type == "cuda" else None)
    probes: dict[str, PolicyProbe] = {}
    cfg = None
    for policy in policies:
        probes[policy], cfg = _streamvggt_pass(model, frames, policy, mid_capacity=mid_capacity, window=window,
                                               queries=queries, layers=layers, heatmap_layer=heatmap_layer,
                                               seed=seed, device=device, backend=backend, stride=stride,
                                               max_frames=max_frames, amp_dtype=amp_dtype, progress=progress)
    tokens_per_frame = cfg.tokens_per_frame
    return DiagnoseResult(probes, source="StreamVGGT global attention (queries = the new frame's queries)",
                          budget_tokens=cfg.num_slots * tokens_per_frame, tokens_per_frame=tokens_per_frame,
                          mid_capacity=mid_capacity, window=window, queries=queries, layers=layers)


def _streamvggt_pass(model, frames, policy: str, *, mid_capacity, window, queries, layers, heatmap_layer, seed,
                     device, backend, stride, max_frames, amp_dtype, progress) -> tuple[PolicyProbe, FrameKVConfig]:
    """One pass of ``frames`` through the aggregator patched with ``policy``; hooks feed a PolicyProbe."""
    from tqdm import tqdm

    from fvkv.integrations.frames import iter_frames
    from fvkv.integrations.streamvggt_patch import _new_frame_attention, apply_fvkv_to_streamvggt, revert_fvkv
    from fvkv.integrations.streamvggt_step import FrameStep

    handle = apply_fvkv_to_streamvggt(model, mid_capacity=mid_capacity, policy=policy,
                                      backend="torch" if policy == "token_diversity" else backend)
    probe = PolicyProbe(policy, window, layers, heatmap_layer)
    sampled: dict[int, torch.Tensor] = {}

    def pre_hook(module, args, kwargs, layer):
        if not kwargs.get("use_cache", False):
            return
        x = args[0] if args else kwargs["x"]
        pos = args[1] if len(args) > 1 else kwargs.get("pos")
        q, _, _ = _new_frame_attention(module, x, pos)  # exactly the q the patched forward computes
        sampled[layer] = q[:, :, query_index(probe.frame, q.shape[2], queries, seed).to(q.device)]

    def post_hook(module, args, kwargs, output, layer):
        if not kwargs.get("use_cache", False):
            return
        probe.cache = handle.cache
        k_view = output[1][0]  # past_key_values entry [B, H, P, N, D]: a view of the pool
        probe.observe(layer, sampled.pop(layer), k_view.flatten(2, 3))

    hooks = []
    for layer in layers:
        attn = model.aggregator.global_blocks[layer].attn
        hooks.append(attn.register_forward_pre_hook(
            lambda m, a, k, layer=layer: pre_hook(m, a, k, layer), with_kwargs=True))
        hooks.append(attn.register_forward_hook(
            lambda m, a, k, o, layer=layer: post_hook(m, a, k, o, layer), with_kwargs=True))
    step = None
    try:
        with torch.no_grad():
            bar = tqdm(iter_frames(frames, stride=stride, max_frames=max_frames), desc=f"fvkv diagnose {policy}",
                       unit="frame", disable=not progress)
            for t, image in enumerate(bar):
                image = image.to(device)[None]
                if step is None:
                    step = FrameStep(model, handle, tuple(image.shape), device, amp_dtype, heads=())
                    step.new_stream()
                elif tuple(image.shape[2:]) != step.image_hw:
                    raise ValueError(f"frame {t} has shape {list(image.shape[1:])}, the stream started with "
                                     f"{[3, *step.image_hw]}: every frame of a stream must have one size")
                probe.begin_frame(t)
                with torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None,
                                    cache_enabled=False):
                    step.aggregate(image[:, None])
                handle.end_frame(None)
                cfg = handle.cache.cfg
                frame_bytes = 2 * cfg.num_layers * cfg.num_heads * cfg.tokens_per_frame * cfg.head_dim * \
                    cfg.dtype.itemsize
                probe.end_frame((t + 1) * frame_bytes)
            bar.close()
    finally:
        for hook in hooks:
            hook.remove()
        revert_fvkv(model)
    if step is None:
        raise ValueError(f"frames holds no frame: {frames}")
    return probe, handle.cache.cfg


# ---------------------------------------------------------------------------------------------- outputs
def write_outputs(result: DiagnoseResult, out: Path, *, plot: bool = True) -> list[Path]:
    """Write ``diagnose.csv``, ``summary.txt``, ``summary.json`` and (``plot``) the PNGs; return their paths."""
    import csv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "diagnose.csv", out / "summary.txt", out / "summary.json"]
    with written[0].open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(CSV_FIELDS))
        writer.writeheader()
        for row in result.rows():
            writer.writerow({k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()})
    written[1].write_text(result.summary_text() + "\n")
    written[2].write_text(json.dumps(result.summary(), indent=2))
    if plot:
        written += _plot(result, out)
    return written


def _per_frame(probe: PolicyProbe, name: str) -> tuple[list[int], list[float]]:
    """Mean of a column over the probed layers, per frame."""
    by_frame: dict[int, list[float]] = {}
    for r in probe.rows:
        by_frame.setdefault(r["frame"], []).append(r[name])
    frames = sorted(by_frame)
    return frames, [_mean(by_frame[t]) for t in frames]


def _plot(result: DiagnoseResult, out: Path) -> list[Path]:
    from fvkv.plots import plot_memory, plot_policy_series, plot_retention_heatmap

    probes = result.probes
    paths = [out / "delta_k.png", out / "s_eff.png", out / "memory.png"]
    plot_policy_series(paths[0], {p: _per_frame(pr, "delta_k") for p, pr in probes.items()},
                       f"directional contrast Delta_k = A_R - A_N (w = {result.window}, mean over layers)", "Delta_k",
                       dashed={p: _per_frame(pr, "bound") for p, pr in probes.items()}, dashed_label="bound")
    plot_policy_series(paths[1], {p: _per_frame(pr, "s_eff") for p, pr in probes.items()},
                       f"effective memory size s_eff = exp(H) of the new frame's queries "
                       f"(budget {result.budget_tokens} tokens)", "keys effectively attended")
    first = next(iter(probes.values()))
    frames = [r["frame"] for r in first.rows if r["layer"] == result.layers[0]]
    unbounded = [r["unbounded_bytes"] for r in first.rows if r["layer"] == result.layers[0]]
    plot_memory(paths[2], frames, {p: [r["cache_bytes"] for r in pr.rows if r["layer"] == result.layers[0]]
                                   for p, pr in probes.items()}, unbounded)
    for policy, probe in probes.items():
        path = out / f"retention_{policy}.png"
        plot_retention_heatmap(path, probe.heatmap().numpy(), policy, probe.heatmap_layer)
        paths.append(path)
    return paths
