"""Drift from the unbounded model: how much a bounded memory changes a model's answers, with no ground truth.

Run the same frames through the unbounded model (every frame kept) and through each bounded policy under
one budget, and compare. No dataset and no labels are needed, so a user can run it on their own video
before trusting a policy.

For every policy variant (:func:`drift_variants`) and every frame:

- **Teacher-forced attention error**, per global layer: the new frame's attention output through the
  variant's cache, ``o = softmax(q K^T / sqrt(d)) V`` over what the variant retains, against full-history
  attention ``o_full`` over every frame, ``||o - o_full|| / ||o_full||`` (Frobenius norm over heads, queries
  and channels). Teacher-forced: each variant's cache is fed the unbounded run's own keys and values of the
  new frame and attends with the unbounded run's own queries, so the error of one layer or frame does not
  feed the next; it measures what the memory drops, nothing else.
- **Free-running** (StreamVGGT): each variant's own stream through
  :func:`fvkv.integrations.streamvggt.stream`, its hidden states drifting as they will in use: the same
  attention error (its own queries and cache against the unbounded run's ``o_full``), and its outputs against
  the unbounded model's: depth (AbsRel after median scaling), the point map (``mean |p - p_ref| /
  mean |p_ref|`` in the shared world frame, the first camera's: frame 0 is identical in every run), and the
  camera trajectory's ATE and RPE (:mod:`fvkv.eval.pose`, Sim(3) alignment to the unbounded poses) over the
  frames so far.

Attention outputs are computed in fp32 from the cached keys and values (bf16 under autocast on the GPU), on a
sample of ``queries`` of the new frame's tokens (:func:`fvkv.diagnostics.probe.query_index`: the same tokens
for every variant and pass). With a capacity at least the stream's length every variant holds every frame and
every error is 0 (``tests/test_drift.py``).

This module holds the variants, the teacher-forced measure (:class:`TeacherForcedDrift`), the result
(:class:`DriftResult`) and :func:`drift_simulated` (the simulated camera route of :mod:`fvkv.synthetic`: its
keys, their queries and values, teacher-forced only). StreamVGGT's run, with a checkpoint or random weights
(:func:`fvkv.diagnostics.stand_ins.random_streamvggt`), is :func:`fvkv.diagnostics.drift_model.drift_streamvggt`;
a run's files are written and read by :mod:`fvkv.diagnostics.drift_files`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F

from fvkv._validate import integer
from fvkv.config import FrameKVConfig, FrameStats
from fvkv.diagnostics.probe import finite_mean, query_index
from fvkv.factory import make_cache
from fvkv.options import RetentionOptions, resolve_retention
from fvkv.policies import TOKEN, check_policy_names, policy_names, storage_kind

#: The policies a drift run compares by default: every one fvkv registers.
DRIFT_POLICIES = policy_names()
ANCHORS_SUFFIX = "+anchors"
ATTENTION_FIELDS = ("frame", "variant", "policy", "anchors", "layer", "teacher_forced", "free_running")
OUTPUT_FIELDS = ("frame", "variant", "depth_rel", "points_rel", "ate", "rpe_trans", "rpe_rot")
OUTPUT_MEASURES = ("depth_rel", "points_rel", "ate", "rpe_trans", "rpe_rot")
#: Errors below this are fp32 rounding (no eviction yet): the log-scale plots leave them out.
PLOT_FLOOR = 1e-6


# ---------------------------------------------------------------------------------------------- variants
def drift_variants(
    retention: RetentionOptions | None = None,
    policies: Sequence[str] = DRIFT_POLICIES,
    *,
    anchors_from_mid: int = 0,
) -> dict[str, RetentionOptions]:
    """The bounded memories a drift run compares, all holding the same number of frames per layer.

    Parameters
    ----------
    retention : RetentionOptions, optional
        The budget (``mid_capacity`` M, ``keep_first``, seed, backend; default ``RetentionOptions()``); must be
        bounded. Its ``policy`` and ``num_anchors`` are replaced per variant.
    policies : sequence of str
        Policies of :data:`fvkv.policies.POLICIES`, each once.
    anchors_from_mid : int
        B >= 0. With B > 0, every frame-level policy also runs as ``"<policy>+anchors"``: B anchors taken out
        of the budget, M - B mid-term frames, the same pool as M mid-term frames (so B < M). Not
        ``num_anchors``, which adds B slots to the pool. ``token_diversity`` has no anchor tier.

    Returns
    -------
    dict
        Variant name (``"kcenter"``, ``"kcenter+anchors"``, ...) -> its options, in ``policies`` order, each
        policy followed by its anchor variant.
    """
    retention = resolve_retention(retention)
    if retention.is_unbounded:
        raise ValueError(
            "retention must be bounded: the drift is measured against the unbounded model, under "
            "a budget of mid_capacity frames"
        )
    policies = check_policy_names(policies)
    B = integer("anchors_from_mid", anchors_from_mid, minimum=0)
    M = retention.mid_capacity
    if B and B >= M:
        raise ValueError(
            f"anchors_from_mid must be < mid_capacity ({M}): the anchor variants keep B anchors and M - B "
            f"mid-term frames, the same pool as M mid-term frames; got anchors_from_mid={B}"
        )
    if B and retention.recent > M - B:
        raise ValueError(f"recent ({retention.recent}) must be <= mid_capacity - anchors_from_mid ({M - B})")
    out: dict[str, RetentionOptions] = {}
    for policy in policies:
        if storage_kind(policy) == TOKEN:
            # No Triton path and no frame tiers: torch, no anchors, no recent reserve.
            out[policy] = retention.replace(policy=policy, num_anchors=0, recent=0, backend="torch")
            continue
        out[policy] = retention.replace(policy=policy, num_anchors=0)
        if B:
            out[policy + ANCHORS_SUFFIX] = retention.replace(policy=policy, num_anchors=B, mid_capacity=M - B)
    return out


# ---------------------------------------------------------------------------------------------- attention
def attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """``softmax(q k^T / sqrt(d)) v`` in fp32, whatever the inputs' dtype and any autocast around the call.

    Parameters
    ----------
    q : Tensor[B, H, Q, D]
    k, v : Tensor[B, H, T, D]
    mask : BoolTensor broadcastable to [B, H, Q, T], optional
        True = attend (``cache.attn_mask()``).

    Returns
    -------
    Tensor[B, H, Q, D], fp32
    """
    with torch.autocast(q.device.type, enabled=False):
        return F.scaled_dot_product_attention(q.float(), k.float(), v.float(), attn_mask=mask)


def relative_error(out: torch.Tensor, ref: torch.Tensor) -> float:
    """``||out - ref|| / ||ref||`` (Frobenius, fp64 accumulation); 0 when both are 0, inf when only ``ref`` is."""
    num = float((out.double() - ref.double()).norm())
    den = float(ref.double().norm())
    if den == 0.0:
        return 0.0 if num == 0.0 else math.inf
    return num / den


class TeacherForcedDrift:
    """One bounded cache per variant, fed the reference's new-frame keys and values, attending with its queries.

    Per frame: :meth:`layer` for every layer (in order), then :meth:`end_frame`. The caches are allocated at
    the first call, from the shapes and dtype of the keys given.

    Parameters
    ----------
    variants : dict name -> RetentionOptions (bounded)
    num_layers : int
    device : torch.device or str
    """

    def __init__(self, variants: dict[str, RetentionOptions], num_layers: int, device):
        self.variants = dict(variants)
        self.num_layers = num_layers
        self.device = torch.device(device)
        self.caches: dict[str, object] = {}

    def layer(
        self, layer: int, q: torch.Tensor, k_new: torch.Tensor, v_new: torch.Tensor, o_full: torch.Tensor
    ) -> dict[str, float]:
        """Store the new frame of ``layer`` in every cache; return each variant's relative attention error.

        Parameters
        ----------
        layer : int
        q : Tensor[B, H, Q, D]
            The reference's queries (a sample of the new frame's tokens).
        k_new, v_new : Tensor[B, H, N, D]
            The reference's keys and values of the new frame, in the caches' dtype.
        o_full : Tensor[B, H, Q, D]
            Full-history attention of ``q`` (:func:`attention`).
        """
        if not self.caches:
            B, H, N, D = k_new.shape
            for name, options in self.variants.items():
                cfg = FrameKVConfig.from_retention(
                    options,
                    num_layers=self.num_layers,
                    num_heads=H,
                    head_dim=D,
                    tokens_per_frame=N,
                    batch_size=B,
                    dtype=k_new.dtype,
                )
                self.caches[name] = make_cache(cfg, self.device)
        errors = {}
        for name, cache in self.caches.items():
            k_all, v_all = cache.update(k_new, v_new, layer)
            errors[name] = relative_error(attention(q, k_all, v_all, cache.attn_mask()), o_full)
        return errors

    def end_frame(self, stats: FrameStats | None = None) -> None:
        """Close the frame in every cache (``stats`` feed the anchor tiers; None: no promotion)."""
        for cache in self.caches.values():
            cache.end_frame(stats)


# ---------------------------------------------------------------------------------------------- result
def _nan_to_none(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_nan_to_none(v) for v in value]
    return value


@dataclass
class DriftResult:
    """What a drift run measured.

    Attributes
    ----------
    source : str
    frames : int
    num_layers : int
        Global layers measured (every one).
    queries : int
        Query tokens per frame the attention errors are computed on.
    budget_frames : int
        Frame slots of every variant's pool: first frame (when kept) + M + the current frame.
    variants : dict name -> RetentionOptions
    attention_rows : list of dict
        One per (frame, variant, layer), :data:`ATTENTION_FIELDS`; ``free_running`` is NaN where no free
        run was made.
    output_rows : list of dict
        One per (frame, variant) of a free run, :data:`OUTPUT_FIELDS` (StreamVGGT only).
    notes : list of str
        What was not measured, and why.
    device : str
    """

    source: str
    frames: int
    num_layers: int
    queries: int
    budget_frames: int
    variants: dict[str, RetentionOptions]
    attention_rows: list[dict] = field(default_factory=list)
    output_rows: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    device: str = "cpu"

    @property
    def steady_from(self) -> int:
        """First frame that attends after an eviction in every variant (0 when the stream is shorter)."""
        return self.budget_frames if self.budget_frames < self.frames else 0

    @property
    def free_running(self) -> bool:
        return any(not math.isnan(r["free_running"]) for r in self.attention_rows)

    def per_frame(self, variant: str, measure: str) -> tuple[list[int], list[float]]:
        """(frames, values) of one variant: attention measures averaged over layers, output measures as they are."""
        if measure in OUTPUT_MEASURES:
            rows = [r for r in self.output_rows if r["variant"] == variant]
            return [r["frame"] for r in rows], [r[measure] for r in rows]
        by_frame: dict[int, list[float]] = {}
        for r in self.attention_rows:
            if r["variant"] == variant:
                by_frame.setdefault(r["frame"], []).append(r[measure])
        frames = sorted(by_frame)
        return frames, [finite_mean(by_frame[t]) for t in frames]

    def per_layer(self, variant: str, measure: str, frame: int) -> list[float]:
        """One measure at one frame, layer by layer."""
        rows = sorted(
            (r for r in self.attention_rows if r["variant"] == variant and r["frame"] == frame),
            key=lambda r: r["layer"],
        )
        return [r[measure] for r in rows]

    def summary(self) -> dict:
        """Per variant: final (last frame) and steady-state mean errors; ``ranking`` by the final teacher-forced error.

        NaN (a measure not taken) is written as None.
        """
        last, start = self.frames - 1, self.steady_from
        out = {
            "source": self.source,
            "frames": self.frames,
            "global_layers": self.num_layers,
            "queries_per_frame": self.queries,
            "budget_frames_per_layer": self.budget_frames,
            "steady_state_from_frame": start,
            "evicted": self.budget_frames < self.frames,
            "device": self.device,
            "free_running": self.free_running,
            "notes": list(self.notes),
            "ranked_by": "teacher_forced_final",
            "variants": {},
        }
        for name, options in self.variants.items():
            m: dict = {
                "policy": options.policy,
                "mid_capacity": options.mid_capacity,
                "num_anchors": options.num_anchors,
            }
            for measure in ("teacher_forced", "free_running"):
                frames, values = self.per_frame(name, measure)
                final = values[-1] if frames and frames[-1] == last else math.nan
                m[f"{measure}_final"] = final
                m[f"{measure}_mean"] = finite_mean(v for t, v in zip(frames, values) if t >= start)
                m[f"{measure}_final_per_layer"] = self.per_layer(name, measure, last)
            for measure in OUTPUT_MEASURES:
                frames, values = self.per_frame(name, measure)
                m[f"{measure}_final"] = values[-1] if frames else math.nan
                m[f"{measure}_mean"] = (
                    finite_mean(v for t, v in zip(frames, values) if t >= start) if frames else math.nan
                )
            out["variants"][name] = m

        def key(name):
            m = out["variants"][name]
            final, mean = m["teacher_forced_final"], m["teacher_forced_mean"]
            return (math.isnan(final), final if not math.isnan(final) else 0.0, mean if not math.isnan(mean) else 0.0)

        out["ranking"] = sorted(self.variants, key=key)
        return _nan_to_none(out)

    def summary_text(self) -> str:
        s = self.summary()

        def num(value, width, fmt=".2e"):
            return f"{'-':>{width}}" if value is None else f"{value:>{width}{fmt}}"

        example = next(iter(self.variants.values()))
        lines = [
            f"fvkv drift: {s['source']}, {s['frames']} frames, {s['global_layers']} global layers, "
            f"{s['queries_per_frame']} queries per frame, {s['device']}",
            f"budget: {s['budget_frames_per_layer']} frames per layer (first frame + M={example.mid_capacity} + "
            "the current frame; '+anchors': B_A anchors + M - B_A mid-term frames, the same pool)",
        ]
        if s["evicted"]:
            lines.append(
                f"errors ||o - o_full|| / ||o_full|| of the new frame's attention output, mean over layers: "
                f"at the last frame (final) and over frames {s['steady_state_from_frame']}-{s['frames'] - 1} "
                "(mean); ranked by the final teacher-forced error"
            )
        else:
            lines.append(
                f"the stream ends before any cache evicts (a pool of {s['budget_frames_per_layer']} frames "
                f"holds all {s['frames']}): every variant attends to every frame and every error is 0"
            )
        header = f"{'rank':<5}{'variant':<26}{'TF final':>10}{'TF mean':>10}"
        if s["free_running"]:
            header += f"{'FR final':>10}{'FR mean':>10}{'depth':>10}{'points':>10}{'ATE':>10}{'RPE t':>10}{'RPE r':>9}"
        lines.append(header)
        for rank, name in enumerate(s["ranking"], 1):
            m = s["variants"][name]
            line = f"{rank:<5}{name:<26}{num(m['teacher_forced_final'], 10)}{num(m['teacher_forced_mean'], 10)}"
            if s["free_running"]:
                line += (
                    f"{num(m['free_running_final'], 10)}{num(m['free_running_mean'], 10)}"
                    f"{num(m['depth_rel_final'], 10)}{num(m['points_rel_final'], 10)}{num(m['ate_final'], 10)}"
                    f"{num(m['rpe_trans_final'], 10)}{num(m['rpe_rot_final'], 9, '.3f')}"
                )
            lines.append(line)
        legend = "TF = teacher-forced (each cache fed the unbounded run's own K/V and queries)"
        if s["free_running"]:
            legend += (
                "; FR = free-running (each variant's own stream); depth = AbsRel after median scaling, "
                "points = mean |p - p_ref| / mean |p_ref|, at the last frame; ATE, RPE t (the reference's "
                "units) and RPE r (degrees) of the whole trajectory after Sim(3) alignment to the unbounded "
                "model's poses"
            )
        lines.append(legend + ".")
        lines += [f"note: {n}" for n in s["notes"]]
        return "\n".join(lines)


def budget_frames(options: RetentionOptions) -> int:
    return int(options.keep_first) + options.num_anchors + options.mid_capacity + 1


# ---------------------------------------------------------------------------------------------- simulated stream
def drift_simulated(
    spec,
    *,
    policies: Sequence[str] = DRIFT_POLICIES,
    retention: RetentionOptions | None = None,
    queries: int | None = 256,
    values: str = "keys",
    seed: int | None = None,
    device: torch.device | str = "cpu",
    progress: bool = False,
    stream=None,
    **overrides,
) -> DriftResult:
    """Teacher-forced drift of every policy on the simulated camera route (fp32, no model).

    The reference is plain full-history attention over every frame's keys and values so far (concatenated;
    no cache code involved). The new frame's keys act as its queries, as in :func:`diagnose_simulated`.

    Parameters
    ----------
    spec : fvkv.synthetic.SyntheticStreamSpec
    policies : sequence of str
    retention : RetentionOptions, optional
        The shared budget (bounded); ``**overrides`` are applied to it.
    queries : int or None
        Query tokens sampled per frame (None or more than the frame has: all of them).
    values : ``"keys"`` or ``"stream"``
        ``"keys"`` (default): the keys serve as values, so the attention output is the attention-weighted
        mean key, which carries the route's place structure as a real model's values carry content.
        ``"stream"``: the stream's own values, white noise independent of the place, whose weighted mean
        mostly measures how many tokens are averaged.
    seed : int, optional
        Seed of the query sample (default ``retention.seed``).
    device : torch.device or str
    progress : bool
    stream : iterable, optional
        Frames ``(t, keys, values, queries)`` to use instead of :class:`fvkv.synthetic.SyntheticStream`
        (keys/values: per layer [1, H, N, D]; queries: per layer [1, H, Q, D], or None for the keys); its
        shapes must match ``spec``. For tests with a known structure.

    Returns
    -------
    DriftResult
    """
    from tqdm import tqdm

    from fvkv.synthetic import SyntheticStream

    if values not in ("keys", "stream"):
        raise ValueError(f"values must be 'keys' or 'stream', got {values!r}")
    check_queries(queries)
    retention = resolve_retention(retention, **overrides)
    variants = drift_variants(retention, policies)
    seed = retention.seed if seed is None else seed
    device = torch.device(device)
    L, H, N, D, T = spec.num_layers, spec.num_heads, spec.tokens_per_frame, spec.head_dim, spec.frames
    if stream is None:
        stream = ((t, k, v, None) for t, k, v, _ in SyntheticStream(spec, device=device, dtype=torch.float32))
    teacher = TeacherForcedDrift(variants, L, device)
    ref_k = torch.zeros(L, 1, H, T * N, D, device=device)
    ref_v = torch.zeros_like(ref_k)
    rows: list[dict] = []
    seen = 0
    with torch.no_grad():
        for t, keys, vals, qs in tqdm(stream, total=T, desc="fvkv drift", unit="frame", disable=not progress):
            if t >= T:
                raise ValueError(f"stream yields more than spec.frames={T} frames")
            seen = t + 1
            idx = query_index(t, N, queries if queries is not None else N, seed).to(device)
            for l in range(L):
                k = keys[l].to(device, torch.float32)
                v = k if values == "keys" else vals[l].to(device, torch.float32)
                q = k[:, :, idx] if qs is None else qs[l].to(device, torch.float32)
                ref_k[l, :, :, t * N : (t + 1) * N] = k
                ref_v[l, :, :, t * N : (t + 1) * N] = v
                o_full = attention(q, ref_k[l, :, :, : (t + 1) * N], ref_v[l, :, :, : (t + 1) * N])
                for name, err in teacher.layer(l, q, k, v, o_full).items():
                    rows.append(attention_row(t, name, variants[name], l, err))
            teacher.end_frame(None)
    notes = [
        "anchor variants need per-frame statistics (confidence, image, pose), which the simulated stream "
        "does not have; free-running needs a model (the simulated keys do not depend on the memory)"
    ]
    source = "simulated camera route (queries = the new frame's keys" + (
        ", values = the keys)" if values == "keys" else ", values = the stream's white-noise values)"
    )
    return DriftResult(
        source=source,
        frames=seen,
        num_layers=L,
        queries=min(queries or N, N),
        budget_frames=budget_frames(next(iter(variants.values()))),
        variants=variants,
        attention_rows=rows,
        notes=notes,
        device=str(device),
    )


def attention_row(t, name, options, layer, teacher_forced, free_running=math.nan) -> dict:
    return {
        "frame": t,
        "variant": name,
        "policy": options.policy,
        "anchors": options.num_anchors,
        "layer": layer,
        "teacher_forced": teacher_forced,
        "free_running": free_running,
    }


def check_queries(queries) -> None:
    integer("queries", queries, minimum=1, allow_none=True)  # None: all tokens
