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

Sources: :func:`drift_simulated` (the simulated camera route of :mod:`fvkv.synthetic`: its keys, their
queries and values, teacher-forced only) and :func:`drift_streamvggt` (StreamVGGT, with a checkpoint or
random weights from :func:`random_streamvggt`). :func:`write_drift_outputs` writes CSV, JSON, text and PNGs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F

from fvkv.config import FrameKVConfig, FrameStats
from fvkv.diagnostics.probe import finite_mean, query_index
from fvkv.options import RetentionOptions, resolve_retention
from fvkv.policies import POLICIES

#: The policies a drift run compares by default: every registered one.
DRIFT_POLICIES = ("kcenter", "fifo", "random", "temporal", "token_diversity")
ANCHORS_SUFFIX = "+anchors"
ATTENTION_FIELDS = ("frame", "variant", "policy", "anchors", "layer", "teacher_forced", "free_running")
OUTPUT_FIELDS = ("frame", "variant", "depth_rel", "points_rel", "ate", "rpe_trans", "rpe_rot")
OUTPUT_MEASURES = ("depth_rel", "points_rel", "ate", "rpe_trans", "rpe_rot")
#: Errors below this are fp32 rounding (no eviction yet): the log-scale plots leave them out.
PLOT_FLOOR = 1e-6


# ---------------------------------------------------------------------------------------------- variants
def drift_variants(
    retention: RetentionOptions | None = None, policies: Sequence[str] = DRIFT_POLICIES, *, anchors: int = 0
) -> dict[str, RetentionOptions]:
    """The bounded memories a drift run compares, all holding the same number of frames per layer.

    Parameters
    ----------
    retention : RetentionOptions, optional
        The budget (``mid_capacity`` M, ``keep_first``, seed, backend; default ``RetentionOptions()``); must be
        bounded. Its ``policy`` and ``num_anchors`` are replaced per variant.
    policies : sequence of str
        Policies of :data:`fvkv.policies.POLICIES`, each once.
    anchors : int
        B_A >= 0. With B_A > 0, every frame-level policy also runs as ``"<policy>+anchors"``: B_A anchors and
        M - B_A mid-term frames, the same pool as M mid-term frames (so B_A < M). ``token_diversity`` has
        no anchor tier.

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
    policies = list(policies)
    if not policies:
        raise ValueError("policies must name at least one policy")
    unknown = [p for p in policies if p not in POLICIES]
    if unknown:
        raise ValueError(f"policies {unknown} are not among {POLICIES}")
    if len(set(policies)) != len(policies):
        raise ValueError(f"policies lists a policy twice: {policies}")
    if isinstance(anchors, bool) or not isinstance(anchors, int) or anchors < 0:
        raise ValueError(f"anchors must be an int >= 0, got {anchors!r}")
    M = retention.mid_capacity
    if anchors and anchors >= M:
        raise ValueError(
            f"anchors must be < mid_capacity ({M}): the anchor variants keep B_A anchors and M - B_A "
            f"mid-term frames, the same pool as M mid-term frames; got anchors={anchors}"
        )
    if anchors and retention.recent > M - anchors:
        raise ValueError(f"recent ({retention.recent}) must be <= mid_capacity - anchors ({M - anchors})")
    out: dict[str, RetentionOptions] = {}
    for policy in policies:
        if policy == "token_diversity":
            # No Triton path and no frame tiers: torch, no anchors, no recent reserve.
            out[policy] = retention.replace(policy=policy, num_anchors=0, recent=0, backend="torch")
            continue
        out[policy] = retention.replace(policy=policy, num_anchors=0)
        if anchors:
            out[policy + ANCHORS_SUFFIX] = retention.replace(
                policy=policy, num_anchors=anchors, mid_capacity=M - anchors
            )
    return out


def _make_cache(cfg: FrameKVConfig, device):
    if cfg.policy == "token_diversity":
        from fvkv.token_cache import TokenKVCache

        return TokenKVCache(cfg, device=device)
    from fvkv.cache import FrameKVCache

    return FrameKVCache(cfg, device=device)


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
                self.caches[name] = _make_cache(cfg, self.device)
        errors = {}
        for name, cache in self.caches.items():
            k_all, v_all = cache.update(k_new, v_new, layer)
            errors[name] = relative_error(attention(q, k_all, v_all, cache.attn_mask()), o_full)
        return errors

    def end_frame(self, stats: FrameStats | None = None) -> None:
        """Close the frame in every cache (``stats`` feed the anchor tiers; None: no promotion)."""
        for cache in self.caches.values():
            cache.end_frame(stats)


# ---------------------------------------------------------------------------------------------- output measures
def depth_relative_error(pred: torch.Tensor, ref: torch.Tensor) -> float:
    """AbsRel of ``pred`` against ``ref`` after median scaling: ``mean |s pred - ref| / ref``.

    ``s = median(ref) / median(pred)`` (the protocol's per-frame median alignment).

    Pixels where either depth is not finite or not positive are left out; NaN when none is left.
    """
    pred, ref = pred.double().flatten(), ref.double().flatten()
    valid = torch.isfinite(pred) & torch.isfinite(ref) & (pred > 0) & (ref > 0)
    if not bool(valid.any()):
        return math.nan
    pred, ref = pred[valid], ref[valid]
    scale = ref.median() / pred.median()
    return float(((scale * pred - ref).abs() / ref).mean())


def point_relative_error(pred: torch.Tensor, ref: torch.Tensor) -> float:
    """``mean |p - p_ref| / mean |p_ref|`` over the pixels of a point map [..., 3] (finite pixels only)."""
    pred, ref = pred.double().reshape(-1, 3), ref.double().reshape(-1, 3)
    valid = torch.isfinite(pred).all(-1) & torch.isfinite(ref).all(-1)
    if not bool(valid.any()):
        return math.nan
    den = float(ref[valid].norm(dim=-1).mean())
    num = float((pred[valid] - ref[valid]).norm(dim=-1).mean())
    if den == 0.0:
        return 0.0 if num == 0.0 else math.inf
    return num / den


def trajectory_errors(pred_c2w, ref_c2w) -> dict[str, float]:
    """ATE and RPE (translation, rotation in degrees) of ``pred`` against ``ref`` after Sim(3) alignment.

    Parameters
    ----------
    pred_c2w, ref_c2w : array [T, 4, 4]
        Camera-to-world poses; T >= 2.

    Returns
    -------
    dict with ``ate``, ``rpe_trans``, ``rpe_rot``
        NaN for each when the alignment is undefined (e.g. every predicted position identical).
    """
    from fvkv.eval.pose import ate, rpe

    try:
        trans, rot = rpe(pred_c2w, ref_c2w)
        return {"ate": ate(pred_c2w, ref_c2w), "rpe_trans": trans, "rpe_rot": rot}
    except ValueError:
        return {"ate": math.nan, "rpe_trans": math.nan, "rpe_rot": math.nan}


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


def _budget_frames(options: RetentionOptions) -> int:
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
    _check_queries(queries)
    retention = resolve_retention(retention, **overrides)
    variants = drift_variants(retention, policies, anchors=0)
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
                    rows.append(_attention_row(t, name, variants[name], l, err))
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
        budget_frames=_budget_frames(next(iter(variants.values()))),
        variants=variants,
        attention_rows=rows,
        notes=notes,
        device=str(device),
    )


def _attention_row(t, name, options, layer, teacher_forced, free_running=math.nan) -> dict:
    return {
        "frame": t,
        "variant": name,
        "policy": options.policy,
        "anchors": options.num_anchors,
        "layer": layer,
        "teacher_forced": teacher_forced,
        "free_running": free_running,
    }


def _check_queries(queries) -> None:
    if queries is not None and (isinstance(queries, bool) or not isinstance(queries, int) or queries < 1):
        raise ValueError(f"queries must be an int >= 1 or None (all tokens), got {queries!r}")


# ---------------------------------------------------------------------------------------------- StreamVGGT
def random_streamvggt(size: str = "full", *, device: torch.device | str = "cpu", seed: int = 0):
    """A StreamVGGT with random weights, built from the installed ``streamvggt`` package's own classes.

    Aggregator, camera head, depth head and point head (what :func:`stream` runs); not the track head.

    Parameters
    ----------
    size : ``"full"`` or ``"tiny"``
        ``"full"``: StreamVGGT's architecture (ViT-L patch embed, 24 + 24 blocks of width 1024, 16 heads) for
        518-wide frames. ``"tiny"``: a conv patch embed and 2 + 2 blocks of width 64 with 4 heads, small heads
        (for tests on the CPU; frames 56 x 70, see :func:`synthetic_video`).
    device : torch.device or str
        Where the weights are made (made there directly: the full model's initialisation is slow on a CPU).
    seed : int

    Raises
    ------
    ImportError
        When StreamVGGT is not importable (fvkv does not ship it).
    """
    if size not in ("full", "tiny"):
        raise ValueError(f"size must be 'full' or 'tiny', got {size!r}")
    try:
        from streamvggt.heads.camera_head import CameraHead
        from streamvggt.heads.dpt_head import DPTHead
        from streamvggt.models.aggregator import Aggregator
    except ImportError as err:
        raise ImportError(
            "StreamVGGT is not installed: put its public source (github.com/wzzheng/StreamVGGT, "
            "src/) on PYTHONPATH or pip-install it; fvkv does not ship it"
        ) from err
    torch.manual_seed(seed)
    model = torch.nn.Module()
    with torch.device(device):
        if size == "full":
            model.aggregator = Aggregator()
            model.camera_head = CameraHead(dim_in=2048)
            model.depth_head = DPTHead(dim_in=2048, output_dim=2, activation="exp", conf_activation="expp1")
            model.point_head = DPTHead(dim_in=2048, output_dim=4, activation="inv_log", conf_activation="expp1")
        else:
            model.aggregator = Aggregator(
                img_size=56, patch_size=14, embed_dim=64, depth=2, num_heads=4, patch_embed="conv"
            )
            model.camera_head = CameraHead(dim_in=128, trunk_depth=2, num_heads=4)
            dpt = dict(
                dim_in=128,
                features=16,
                out_channels=[8, 16, 32, 32],
                intermediate_layer_idx=[0, 1, 1, 1],
                conf_activation="expp1",
            )
            model.depth_head = DPTHead(output_dim=2, activation="exp", **dpt)
            model.point_head = DPTHead(output_dim=4, activation="inv_log", **dpt)
    return model.eval()


#: Frame size (height, width) of :func:`synthetic_video` per :func:`random_streamvggt` size.
VIDEO_SIZES = {"full": (392, 518), "tiny": (56, 70)}


def synthetic_video(frames: int, height: int = 392, width: int = 518, *, seed: int = 0) -> torch.Tensor:
    """A camera panning over a random smooth texture and back: frames ``[T, 3, height, width]`` in [0, 1].

    The view moves right for the first half of the stream and returns for the second half, so the last
    frames revisit the first ones' place: the structure a frame memory has to cover. For runs with random
    weights, where no video is given.
    """
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ValueError(f"frames must be an int >= 1, got {frames!r}")
    gen = torch.Generator().manual_seed(seed)
    canvas_w = 2 * width
    # Noise at three scales, upsampled: smooth structure with some detail, as a scene has.
    texture = torch.zeros(1, 3, height, canvas_w)
    for cells in (4, 12, 40):
        coarse = torch.rand(1, 3, cells, max(2, cells * canvas_w // height), generator=gen)
        texture += F.interpolate(coarse, size=(height, canvas_w), mode="bicubic", align_corners=False) / 3
    texture = texture.clamp(0, 1)
    out = torch.empty(frames, 3, height, width)
    for t in range(frames):
        phase = t / max(frames - 1, 1)
        offset = round((width - 1) * (1 - math.cos(2 * math.pi * phase)) / 2)  # 0 -> width - 1 -> 0
        out[t] = texture[0, :, :, offset : offset + width]
    return out


def drift_streamvggt(
    model,
    frames,
    *,
    policies: Sequence[str] = DRIFT_POLICIES,
    retention: RetentionOptions | None = None,
    anchors: int = 4,
    queries: int | None = 256,
    free_running: bool = True,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    stride: int = 1,
    max_frames: int | None = None,
    seed: int | None = None,
    progress: bool = False,
    **overrides,
) -> DriftResult:
    """Drift of every policy variant from the unbounded StreamVGGT on ``frames``: teacher-forced and free-running.

    First the unbounded model runs (``RetentionOptions.unbounded()`` through :func:`stream`: its pool holds
    every frame, and its outputs equal the unpatched model's); an attention hook feeds every variant's cache
    with its keys and values and measures the teacher-forced error. Then (``free_running``) each frame-level
    variant runs its own stream, and its attention outputs and predictions are compared with the unbounded
    run's.

    Parameters
    ----------
    model : StreamVGGT (unpatched)
        Patched per pass and reverted afterwards.
    frames : Tensor[T, 3, H, W] in [0, 1], or a folder, video or image paths (read once per pass)
        Its length must be known (a video needs ``max_frames``): the unbounded pool is allocated for it.
    policies, retention, anchors, **overrides
        As for :func:`drift_variants` (``anchors`` > 0: the ``+anchors`` variants; their tier is fed by each
        run's own depth confidence, image and pose, the reference's in the teacher-forced pass).
    queries : int or None
        Query tokens sampled per frame for the attention errors (None: all).
    free_running : bool
        Also run each frame-level variant's own stream (``token_diversity`` cannot: the adapter bounds only
        its aggregator, and :func:`stream` runs the camera head, whose cache follows frame slots).
    device : optional
        Defaults to the model's.
    dtype : torch.dtype, optional
        Autocast dtype (default bf16 on CUDA, none on the CPU).
    stride, max_frames : int
    seed : int, optional
        Seed of the query sample (default ``retention.seed``).
    progress : bool

    Returns
    -------
    DriftResult
    """
    from tqdm import tqdm

    from fvkv.integrations.frames import count_frames, iter_frames
    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream

    if hasattr(frames, "__next__"):
        raise ValueError(
            "frames must be re-readable (a path, a list or a tensor), not an iterator: it is read once per pass"
        )
    _check_queries(queries)
    retention = resolve_retention(retention, **overrides)
    variants = drift_variants(retention, policies, anchors=anchors)
    seed = retention.seed if seed is None else seed
    n = count_frames(frames, stride=stride, max_frames=max_frames)
    if n is None:
        raise ValueError(
            "the number of frames is unknown (a video or an iterator): pass max_frames, the unbounded "
            "reference allocates a pool for every frame"
        )
    if n < 1:
        raise ValueError(f"frames holds no frame: {frames}")
    device = torch.device(device) if device is not None else next(model.parameters()).device
    num_layers = len(model.aggregator.global_blocks)
    outputs = ("depth", "depth_conf", "world_points", "pose_enc")
    run = dict(device=device, dtype=dtype, stride=stride, max_frames=max_frames, progress=False)

    # ---- pass 1: the unbounded reference, and every variant teacher-forced on its inputs
    teacher = TeacherForcedDrift(variants, num_layers, device)
    state = {"t": -1, "n": None}
    o_ref: list[list[torch.Tensor]] = []  # [frame][layer] -> [B, H, Q, D] fp32 on the CPU
    rows: dict[tuple[int, str, int], dict] = {}

    def reference_hook(layer, q, k_all, v_all, mask):
        if layer == 0:
            state["t"] += 1
            o_ref.append([])
        t = state["t"]
        cache = handle.cache
        B, H, N, D = q.shape
        slot = int(cache.write_slots(layer)[0])
        k_new = k_all.view(B, H, -1, N, D)[:, :, slot]
        v_new = v_all.view(B, H, -1, N, D)[:, :, slot]
        idx = query_index(t, N, queries if queries is not None else N, seed).to(q.device)
        qs = q[:, :, idx]
        o_full = attention(qs, k_all, v_all, mask)
        if free_running:
            o_ref[t].append(o_full.cpu())
        state["n"] = N
        for name, err in teacher.layer(layer, qs, k_new, v_new, o_full).items():
            rows[(t, name, layer)] = _attention_row(t, name, variants[name], layer, err)

    reference = RetentionOptions.unbounded(backend=retention.backend, check_finite=retention.check_finite)
    handle = apply_fvkv_to_streamvggt(model, reference.for_length(n))
    hook = handle.register_attention_hook(reference_hook)
    ref_out: list[dict[str, torch.Tensor]] = []
    image_hw = None
    try:
        images = iter_frames(frames, stride=stride, max_frames=max_frames)
        bar = tqdm(total=n, desc="fvkv drift: unbounded + teacher-forced", unit="frame", disable=not progress)
        for out, image in zip(stream(model, frames, outputs=outputs, **run), images):
            image = image.to(device)[None]
            image_hw = tuple(image.shape[2:])
            teacher.end_frame(FrameStats(confidence=out["depth_conf"], image=image, pose_enc=out["pose_enc"]))
            ref_out.append({k: out[k][0].float().cpu() for k in ("depth", "world_points", "pose_enc")})
            bar.update(1)
        bar.close()
    finally:
        hook.remove()
        revert_fvkv(model)
    frames_run = len(ref_out)
    if frames_run == 0:
        raise ValueError(f"frames holds no frame: {frames}")
    ref_c2w = _c2w(torch.stack([o["pose_enc"] for o in ref_out]), image_hw)

    # ---- pass 2: every frame-level variant's own stream
    notes = []
    output_rows: list[dict] = []
    if free_running:
        if "token_diversity" in variants:
            notes.append(
                "token_diversity: teacher-forced only; no free run, since the StreamVGGT adapter bounds "
                "only its aggregator and stream() runs the camera head, whose cache follows frame slots"
            )
        for name, options in variants.items():
            if options.policy == "token_diversity":
                continue
            output_rows += _free_run(
                model,
                frames,
                name,
                options,
                o_ref,
                ref_out,
                ref_c2w,
                image_hw,
                rows,
                queries=queries,
                seed=seed,
                run=run,
                progress=progress,
                total=frames_run,
            )
    else:
        notes.append("free-running not run (free_running=False)")
    ordered = [rows[key] for key in sorted(rows, key=lambda k: (k[0], list(variants).index(k[1]), k[2]))]
    tokens = state["n"] or 0
    return DriftResult(
        source=f"StreamVGGT ({num_layers} global layers, {tokens} tokens per frame)",
        frames=frames_run,
        num_layers=num_layers,
        queries=min(queries or tokens, tokens),
        budget_frames=_budget_frames(next(iter(variants.values()))),
        variants=variants,
        attention_rows=ordered,
        output_rows=output_rows,
        notes=notes,
        device=_device_name(device),
    )


def _free_run(
    model, frames, name, options, o_ref, ref_out, ref_c2w, image_hw, rows, *, queries, seed, run, progress, total
) -> list[dict]:
    """One variant's own stream: its attention errors (into ``rows``) and its output errors (returned)."""
    from tqdm import tqdm

    from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream

    state = {"t": -1}

    def hook(layer, q, k_all, v_all, mask):
        if layer == 0:
            state["t"] += 1
        t = state["t"]
        N = q.shape[2]
        idx = query_index(t, N, queries if queries is not None else N, seed).to(q.device)
        err = relative_error(attention(q[:, :, idx], k_all, v_all, mask), o_ref[t][layer].to(q.device))
        rows[(t, name, layer)]["free_running"] = err

    handle = apply_fvkv_to_streamvggt(model, options)
    removable = handle.register_attention_hook(hook)
    out_rows, poses = [], []
    try:
        for t, out in enumerate(
            tqdm(
                stream(model, frames, outputs=("depth", "world_points", "pose_enc"), **run),
                total=total,
                desc=f"fvkv drift: {name}",
                unit="frame",
                disable=not progress,
            )
        ):
            ref = ref_out[t]
            poses.append(out["pose_enc"][0].float().cpu())
            row = {
                "frame": t,
                "variant": name,
                "depth_rel": depth_relative_error(out["depth"][0], ref["depth"].to(out["depth"].device)),
                "points_rel": point_relative_error(
                    out["world_points"][0], ref["world_points"].to(out["world_points"].device)
                ),
            }
            if t >= 1:
                c2w = _c2w(torch.stack(poses), image_hw)
                row |= trajectory_errors(c2w, ref_c2w[: t + 1])
            else:
                row |= {"ate": math.nan, "rpe_trans": math.nan, "rpe_rot": math.nan}
            out_rows.append(row)
    finally:
        removable.remove()
        revert_fvkv(model)
    return out_rows


def _c2w(pose_enc: torch.Tensor, image_hw):
    """Camera-to-world poses [T, 4, 4] of pose encodings [T, 9] (the intrinsics, unused here, may divide by 0)."""
    import numpy as np

    from fvkv.eval.pose import pose_enc_to_c2w

    with np.errstate(divide="ignore", invalid="ignore"):
        return pose_enc_to_c2w(pose_enc.double().numpy(), image_hw)[0]


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return str(device)


# ---------------------------------------------------------------------------------------------- outputs
def write_drift_outputs(result: DriftResult, out: Path, *, plot: bool = True) -> list[Path]:
    """Write ``drift_attention.csv``, ``drift_outputs.csv`` (free runs), ``drift_summary.json``/``.txt`` and PNGs.

    PNGs: ``drift_attention.png`` (teacher-forced and, with free runs, free-running error over frames),
    ``drift_layers.png`` (the last frame's error per layer) and, with free runs, ``drift_outputs.png``
    (depth, point map, ATE, RPE over frames). Returns the paths written.
    """
    import csv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    def fmt(v):
        return f"{v:.6g}" if isinstance(v, float) else v

    written = [out / "drift_attention.csv"]
    with written[0].open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(ATTENTION_FIELDS))
        writer.writeheader()
        writer.writerows({k: fmt(v) for k, v in r.items()} for r in result.attention_rows)
    if result.output_rows:
        written.append(out / "drift_outputs.csv")
        with written[-1].open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(OUTPUT_FIELDS))
            writer.writeheader()
            writer.writerows({k: fmt(v) for k, v in r.items()} for r in result.output_rows)
    summary = result.summary()
    summary["retention"] = {name: options.to_dict() for name, options in result.variants.items()}
    written.append(out / "drift_summary.json")
    written[-1].write_text(json.dumps(summary, indent=2, allow_nan=False))
    return written + _write_text_and_plots(result, out, plot=plot)


def _write_text_and_plots(result: DriftResult, out: Path, *, plot: bool = True) -> list[Path]:
    text = out / "drift_summary.txt"
    text.write_text(result.summary_text() + "\n")
    return [text, *(_plot(result, out) if plot else ())]


def replot_drift(folder: Path) -> tuple[DriftResult, list[Path]]:
    """Write ``drift_summary.txt`` and the PNGs of the drift run in ``folder`` again, from its CSVs and JSON.

    For a run whose plots were not made where it ran (cut off at a time limit, or ``--no-plot``). Returns the
    result read back and the paths written; raises as :func:`read_drift_outputs`.
    """
    result = read_drift_outputs(folder)
    return result, _write_text_and_plots(result, Path(folder))


def read_drift_outputs(folder: Path) -> DriftResult:
    """The :class:`DriftResult` that :func:`write_drift_outputs` wrote to ``folder`` (its CSVs and JSON).

    For plotting a run again elsewhere, e.g. one whose plots were cut off on the machine that measured it.
    Raises ``FileNotFoundError`` naming the missing file, ``ValueError`` naming a file that is not a drift run's.
    """
    import csv

    folder = Path(folder)
    paths = {name: folder / name for name in ("drift_summary.json", "drift_attention.csv")}
    for path in paths.values():
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: not the folder of a drift run")
    summary = json.loads(paths["drift_summary.json"].read_text())
    try:
        variants = {name: RetentionOptions(**fields) for name, fields in summary["retention"].items()}
        result = DriftResult(
            source=summary["source"],
            frames=int(summary["frames"]),
            num_layers=int(summary["global_layers"]),
            queries=int(summary["queries_per_frame"]),
            budget_frames=int(summary["budget_frames_per_layer"]),
            variants=variants,
            notes=list(summary["notes"]),
            device=summary["device"],
        )
    except (KeyError, TypeError) as err:
        raise ValueError(f"{paths['drift_summary.json']} is not a drift summary: {err!r}") from None
    ints = {"frame", "anchors", "layer"}
    strings = {"variant", "policy"}

    def rows(path: Path, fields: tuple[str, ...]) -> list[dict]:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            if tuple(reader.fieldnames or ()) != fields:
                raise ValueError(f"{path} has columns {reader.fieldnames}, expected {list(fields)}")
            return [{k: v if k in strings else int(v) if k in ints else float(v) for k, v in r.items()} for r in reader]

    result.attention_rows = rows(paths["drift_attention.csv"], ATTENTION_FIELDS)
    outputs = folder / "drift_outputs.csv"
    if outputs.is_file():
        result.output_rows = rows(outputs, OUTPUT_FIELDS)
    return result


def _styles(result: DriftResult) -> dict[str, tuple[str, str]]:
    """A policy and its ``+anchors`` variant share a colour (solid / dashed)."""
    colors: dict[str, str] = {}
    styles = {}
    for name, options in result.variants.items():
        color = colors.setdefault(options.policy, f"C{len(colors)}")
        styles[name] = (color, "--" if options.num_anchors else "-")
    return styles


def _plot(result: DriftResult, out: Path) -> list[Path]:
    from fvkv.plots import plot_drift

    styles = _styles(result)
    names = list(result.variants)
    tail = (
        f"{result.source} on {result.device}; budget {result.budget_frames} frames per layer; log scale, values below "
        f"{PLOT_FLOOR:g} (fp32 rounding, before the first eviction) not drawn"
    )
    panels = [
        (
            "teacher-forced: each cache fed the unbounded run's K/V and queries",
            "relative error, mean over layers",
            {n: result.per_frame(n, "teacher_forced") for n in names},
        )
    ]
    if result.free_running:
        panels.append(
            (
                "free-running: each variant's own stream",
                "relative error, mean over layers",
                {
                    n: result.per_frame(n, "free_running")
                    for n in names
                    if not all(math.isnan(v) for v in result.per_frame(n, "free_running")[1])
                },
            )
        )
    paths = [out / "drift_attention.png"]
    plot_drift(
        paths[0],
        panels,
        styles=styles,
        floor=PLOT_FLOOR,
        suptitle=f"attention drift ||o - o_full|| / ||o_full|| from the unbounded model ({tail})",
    )
    last = result.frames - 1
    layer_series = {n: (list(range(result.num_layers)), result.per_layer(n, "teacher_forced", last)) for n in names}
    paths.append(out / "drift_layers.png")
    plot_drift(
        paths[1],
        [
            (
                f"teacher-forced error per global layer at the last frame ({last})",
                "relative error",
                layer_series,
                "global layer",
            )
        ],
        styles=styles,
        floor=PLOT_FLOOR,
        suptitle=tail,
    )
    if result.output_rows:
        fr = sorted({r["variant"] for r in result.output_rows}, key=names.index)
        labels = {
            "depth_rel": ("depth (AbsRel after median scaling)", "AbsRel"),
            "points_rel": ("point map: mean |p - p_ref| / mean |p_ref|", "relative error"),
            "ate": ("ATE over the frames so far (Sim(3)-aligned)", "ATE (reference's units)"),
            "rpe_trans": ("RPE translation over the frames so far", "RPE (reference's units)"),
            "rpe_rot": ("RPE rotation over the frames so far", "degrees"),
        }
        paths.append(out / "drift_outputs.png")
        plot_drift(
            paths[-1],
            [(title, ylabel, {n: result.per_frame(n, m) for n in fr}) for m, (title, ylabel) in labels.items()],
            styles=styles,
            floor=PLOT_FLOOR,
            suptitle=f"free-running outputs against the unbounded model's ({tail})",
        )
    return paths
