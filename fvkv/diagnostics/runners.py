"""The diagnose runners: one stream through one cache per policy under one budget, measured frame by frame.

:func:`diagnose_simulated` runs the simulated camera route of :mod:`fvkv.synthetic` (it has keys but no
queries, so the new frame's keys stand in for its queries: a query then scores highest against keys that
point its way, as a real query does against keys of the same place). :func:`diagnose_streamvggt` runs
StreamVGGT's global attention, whose queries are the new frame's real post-RoPE queries, read by the
adapter's public attention hook. Only the aggregator runs there: global attention is all the diagnostics
look at, and no head feeds back into it. :func:`write_outputs` writes what a run measured as CSV, text,
JSON and PNG plots.

Every cache holds the same number of tokens per layer: first frame + M frames + the current frame, M being
``retention.mid_capacity``; the policies differ only in what they keep.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from fvkv._files import open_atomic, write_json, write_text
from fvkv._validate import device_for, integer
from fvkv.config import FrameKVConfig
from fvkv.diagnostics.probe import CSV_FIELDS, DiagnoseResult, PolicyProbe, finite_mean, query_index
from fvkv.factory import make_cache
from fvkv.options import RetentionOptions, resolve_retention
from fvkv.policies import TOKEN, check_policy_names, storage_kind

DEFAULT_POLICIES = ("kcenter", "fifo", "token_diversity")


def _for_policy(retention: RetentionOptions, policy: str) -> RetentionOptions:
    """The shared budget under ``policy`` (token-level storage runs on torch: it has no Triton path)."""
    backend = "torch" if storage_kind(policy) == TOKEN else retention.backend
    return retention.replace(policy=policy, backend=backend)


def _check_common(policies, window, queries, num_layers, probe_layers, heatmap_layer) -> list[int]:
    check_policy_names(policies)
    integer("window", window, minimum=1)
    integer("queries", queries, minimum=1)
    layers = list(range(num_layers)) if probe_layers is None else sorted(set(probe_layers))
    bad = [l for l in layers if not 0 <= l < num_layers]
    if bad or not layers:
        raise ValueError(f"probe_layers must be layers in [0, {num_layers}), got {probe_layers}")
    if heatmap_layer not in layers:
        raise ValueError(f"heatmap_layer must be one of the probed layers {layers}, got {heatmap_layer}")
    return layers


def _resolve(retention, overrides, policies) -> RetentionOptions:
    retention = resolve_retention(retention, **overrides)
    for policy in policies:
        _for_policy(retention, policy)  # e.g. anchors with token_diversity: raise before any work
    return retention


def diagnose_simulated(
    spec,
    *,
    policies: Sequence[str] = DEFAULT_POLICIES,
    retention: RetentionOptions | None = None,
    window: int = 4,
    queries: int = 16,
    probe_layers: Sequence[int] | None = None,
    heatmap_layer: int = 0,
    seed: int | None = None,
    device: torch.device | str = "cpu",
    progress: bool = False,
    **overrides,
) -> DiagnoseResult:
    """Diagnose every policy on the simulated camera-route stream (the new frame's keys act as its queries).

    Parameters
    ----------
    spec : fvkv.synthetic.SyntheticStreamSpec
    policies : sequence of str
        Cache policies, each under the same token budget ``(1 + M + 1) * spec.tokens_per_frame``.
    retention : RetentionOptions, optional
        The shared budget (M, backend of the frame-level caches, ...; default ``RetentionOptions()``); its
        ``policy`` is replaced by each of ``policies``. Unbounded resolves to M = ``spec.frames``.
    window, queries : int
        w of ``Delta_k``; queries sampled per frame.
    probe_layers : sequence of int, optional
        Layers to measure (default all); ``heatmap_layer`` must be one of them.
    seed : int, optional
        Seed of the query sample (default: ``retention.seed``).
    device : torch.device or str
        Where the caches run.
    progress : bool
    **overrides
        :class:`~fvkv.RetentionOptions` fields applied to ``retention`` (e.g. ``mid_capacity=8``).

    Returns
    -------
    DiagnoseResult
    """
    from tqdm import tqdm

    from fvkv.synthetic import SyntheticStream

    retention = _resolve(retention, overrides, policies).for_length(spec.frames)
    seed = retention.seed if seed is None else seed
    layers = _check_common(policies, window, queries, spec.num_layers, probe_layers, heatmap_layer)
    device = torch.device(device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    shapes = dict(
        num_layers=spec.num_layers,
        num_heads=spec.num_heads,
        head_dim=spec.head_dim,
        tokens_per_frame=spec.tokens_per_frame,
        dtype=dtype,
    )
    caches = {
        p: make_cache(FrameKVConfig.from_retention(_for_policy(retention, p), **shapes), device) for p in policies
    }
    probes = {p: PolicyProbe(p, window, layers, heatmap_layer, cache=caches[p]) for p in policies}
    frame_bytes = 2 * spec.num_layers * spec.num_heads * spec.tokens_per_frame * spec.head_dim * dtype.itemsize
    stream = SyntheticStream(spec, device=device, dtype=dtype)
    for t, keys, values, _ in tqdm(stream, total=len(stream), desc="fvkv diagnose", unit="frame", disable=not progress):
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
    num_slots = next(iter(caches.values())).cfg.num_slots
    return DiagnoseResult(
        probes,
        source="simulated camera route (queries = the new frame's keys)",
        budget_tokens=num_slots * spec.tokens_per_frame,
        tokens_per_frame=spec.tokens_per_frame,
        mid_capacity=retention.mid_capacity,
        window=window,
        queries=queries,
        layers=layers,
    )


def diagnose_streamvggt(
    model,
    frames,
    *,
    policies: Sequence[str] = DEFAULT_POLICIES,
    retention: RetentionOptions | None = None,
    window: int = 4,
    queries: int = 16,
    probe_layers: Sequence[int] | None = None,
    heatmap_layer: int = 0,
    seed: int | None = None,
    device: torch.device | str | None = None,
    stride: int = 1,
    max_frames: int | None = None,
    dtype: torch.dtype | None = None,
    progress: bool = False,
    **overrides,
) -> DiagnoseResult:
    """Diagnose every policy on StreamVGGT's global attention (one pass over ``frames`` per policy).

    Parameters
    ----------
    model : StreamVGGT (unpatched)
        Patched here per policy and reverted afterwards.
    frames : anything :func:`fvkv.integrations.frames.iter_frames` reads
        A folder, a video, image paths, or a Tensor[T, 3, H, W] in [0, 1] (not a one-shot iterator: it
        is read once per policy).
    policies, retention, window, queries, probe_layers, heatmap_layer, seed, **overrides
        As for :func:`diagnose_simulated` (``retention`` must be bounded: the stream's length is not known
        in advance); the queries are the new frame's post-RoPE queries, read by
        ``handle.register_attention_hook`` on the patched model.
    device : optional
        Defaults to the model's device.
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
        raise ValueError(
            "frames must be re-readable (a path, a list or a tensor), not an iterator: it is read once per policy"
        )
    retention = _resolve(retention, overrides, policies)
    if retention.is_unbounded:
        raise ValueError(
            "retention must be bounded for diagnose_streamvggt (the stream's length is not known "
            "before it is read): give a mid_capacity"
        )
    seed = retention.seed if seed is None else seed
    num_layers = len(model.aggregator.global_blocks)
    layers = _check_common(policies, window, queries, num_layers, probe_layers, heatmap_layer)
    device = device_for(model, device)
    amp_dtype = dtype if dtype is not None else (torch.bfloat16 if device.type == "cuda" else None)
    probes: dict[str, PolicyProbe] = {}
    cfg = None
    for policy in policies:
        probes[policy], cfg = _streamvggt_pass(
            model,
            frames,
            _for_policy(retention, policy),
            window=window,
            queries=queries,
            layers=layers,
            heatmap_layer=heatmap_layer,
            seed=seed,
            device=device,
            stride=stride,
            max_frames=max_frames,
            amp_dtype=amp_dtype,
            progress=progress,
        )
    tokens_per_frame = cfg.tokens_per_frame
    return DiagnoseResult(
        probes,
        source="StreamVGGT global attention (queries = the new frame's queries)",
        budget_tokens=cfg.num_slots * tokens_per_frame,
        tokens_per_frame=tokens_per_frame,
        mid_capacity=retention.mid_capacity,
        window=window,
        queries=queries,
        layers=layers,
    )


def _streamvggt_pass(
    model,
    frames,
    retention: RetentionOptions,
    *,
    window,
    queries,
    layers,
    heatmap_layer,
    seed,
    device,
    stride,
    max_frames,
    amp_dtype,
    progress,
) -> tuple[PolicyProbe, FrameKVConfig]:
    """One pass of ``frames`` through the aggregator patched with ``retention``; a hook feeds a PolicyProbe."""
    from tqdm import tqdm

    from fvkv.integrations.frames import iter_frames
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv
    from fvkv.integrations.streamvggt.step import FrameStep

    handle = apply_fvkv_to_streamvggt(model, retention=retention)
    probe = PolicyProbe(retention.policy, window, layers, heatmap_layer)
    probed = set(layers)

    def on_attention(layer, q, k_all, v_all, mask):
        # Called by the patched global attention right after cache.update, with the q SDPA receives.
        if layer not in probed:
            return
        probe.cache = handle.cache
        idx = query_index(probe.frame, q.shape[2], queries, seed).to(q.device)
        probe.observe(layer, q[:, :, idx], k_all)

    hook = handle.register_attention_hook(on_attention)
    step = None
    try:
        with torch.no_grad():
            bar = tqdm(
                iter_frames(frames, stride=stride, max_frames=max_frames),
                desc=f"fvkv diagnose {retention.policy}",
                unit="frame",
                disable=not progress,
            )
            for t, image in enumerate(bar):
                image = image.to(device)[None]
                if step is None:
                    step = FrameStep(model, handle, tuple(image.shape), device, amp_dtype, heads=())
                    step.new_stream()
                elif tuple(image.shape[2:]) != step.image_hw:
                    raise ValueError(
                        f"frame {t} has shape {list(image.shape[1:])}, the stream started with "
                        f"{[3, *step.image_hw]}: every frame of a stream must have one size"
                    )
                probe.begin_frame(t)
                with torch.autocast(
                    device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None, cache_enabled=False
                ):
                    step.aggregate(image[:, None])
                handle.end_frame(None)
                cfg = handle.cache.cfg
                frame_bytes = (
                    2 * cfg.num_layers * cfg.num_heads * cfg.tokens_per_frame * cfg.head_dim * cfg.dtype.itemsize
                )
                probe.end_frame((t + 1) * frame_bytes)
            bar.close()
    finally:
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
    with open_atomic(written[0], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(CSV_FIELDS))
        writer.writeheader()
        for row in result.rows():
            writer.writerow({k: (round(v, 6) if isinstance(v, float) else v) for k, v in row.items()})
    write_text(written[1], result.summary_text() + "\n")
    write_json(written[2], result.summary(), indent=2)
    if plot:
        written += _plot(result, out)
    return written


def _per_frame(probe: PolicyProbe, name: str) -> tuple[list[int], list[float]]:
    """Mean of a column over the probed layers, per frame."""
    by_frame: dict[int, list[float]] = {}
    for r in probe.rows:
        by_frame.setdefault(r["frame"], []).append(r[name])
    frames = sorted(by_frame)
    return frames, [finite_mean(by_frame[t]) for t in frames]


def _plot(result: DiagnoseResult, out: Path) -> list[Path]:
    from fvkv.plots import plot_memory, plot_policy_series, plot_retention_heatmap

    probes = result.probes
    paths = [out / "delta_k.png", out / "s_eff.png", out / "memory.png"]
    plot_policy_series(
        paths[0],
        {p: _per_frame(pr, "delta_k") for p, pr in probes.items()},
        f"directional contrast Delta_k = A_R - A_N (w = {result.window}, mean over layers)",
        "Delta_k",
        dashed={p: _per_frame(pr, "bound") for p, pr in probes.items()},
        dashed_label="bound",
    )
    # Equal budgets give s_eff lines within a few keys of each other: the second panel shows each policy's
    # difference to FIFO (the recent-only window; else the first policy), where they separate.
    plot_policy_series(
        paths[1],
        {p: _per_frame(pr, "s_eff") for p, pr in probes.items()},
        f"effective memory size s_eff = exp(H) of the new frame's queries (budget {result.budget_tokens} tokens)",
        "keys effectively attended",
        reference="fifo" if "fifo" in probes else next(iter(probes)),
    )
    first = next(iter(probes.values()))
    frames = [r["frame"] for r in first.rows if r["layer"] == result.layers[0]]
    unbounded = [r["unbounded_bytes"] for r in first.rows if r["layer"] == result.layers[0]]
    plot_memory(
        paths[2],
        frames,
        {p: [r["cache_bytes"] for r in pr.rows if r["layer"] == result.layers[0]] for p, pr in probes.items()},
        unbounded,
    )
    for policy, probe in probes.items():
        path = out / f"retention_{policy}.png"
        plot_retention_heatmap(path, probe.heatmap().numpy(), policy, probe.heatmap_layer)
        paths.append(path)
    return paths
