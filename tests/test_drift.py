"""Drift from the unbounded model (fvkv.diagnostics.drift): zero when nothing is evicted, the known frames of a
revisit, the reference against plain attention, the output measures, and the StreamVGGT passes (the protocol
test model always; the real StreamVGGT classes at a tiny size when they import)."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest
import torch

from fvkv import RetentionOptions
from fvkv.diagnostics import (
    DRIFT_POLICIES,
    attention,
    depth_relative_error,
    drift_simulated,
    drift_streamvggt,
    drift_variants,
    point_relative_error,
    relative_error,
    synthetic_video,
    trajectory_errors,
)
from fvkv.policies import FRAME, TOKEN, policy_names
from fvkv.synthetic import SyntheticStream, SyntheticStreamSpec
from tests.fake_streamvggt import FakeStreamVGGT

STREAMVGGT = importlib.util.find_spec("streamvggt") is not None
needs_streamvggt = pytest.mark.skipif(
    not STREAMVGGT,
    reason="StreamVGGT is not importable (put github.com/wzzheng/StreamVGGT's src/ on PYTHONPATH); "
    "the same checks run on the protocol test model and on the simulated stream",
)
FP32 = 1e-5  # fp32 tolerance: attention over the same keys in another order (pool slots vs. concatenation)


def _spec(frames, **kw):
    return SyntheticStreamSpec(
        frames=frames,
        **({"num_layers": 2, "num_heads": 2, "tokens_per_frame": 8, "head_dim": 16, "num_places": 4} | kw),
    )


# ---------------------------------------------------------------------------------------------- variants
def test_variants_share_one_pool_and_name_the_anchor_variants():
    variants = drift_variants(RetentionOptions(mid_capacity=6), anchors_from_mid=2)
    frame, token = policy_names(FRAME), policy_names(TOKEN)
    assert list(variants) == [v for p in frame for v in (p, p + "+anchors")] + list(token)
    for name, options in variants.items():
        assert int(options.keep_first) + options.num_anchors + options.mid_capacity == 7, name  # one budget
        assert options.num_anchors == (2 if name.endswith("+anchors") else 0)
        assert options.policy == name.split("+")[0]
    assert all(variants[p].backend == "torch" for p in token)  # token-level storage has no Triton path
    assert list(drift_variants(RetentionOptions(), ["fifo"])) == ["fifo"]  # anchors=0: no anchor variant


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            {"retention": RetentionOptions(mid_capacity=4), "anchors_from_mid": 4},
            "anchors_from_mid must be < mid_capacity",
        ),
        ({"retention": RetentionOptions.unbounded()}, "bounded"),
        ({"policies": ["fifo", "fifo"]}, "twice"),
        ({"policies": ["lru"]}, "not among"),
        ({"policies": []}, "at least one"),
        ({"anchors_from_mid": -1}, "anchors_from_mid"),
    ],
)
def test_variants_reject_bad_budgets(kwargs, match):
    with pytest.raises(ValueError, match=match):
        drift_variants(**kwargs)


# ---------------------------------------------------------------------------------------------- measures
def test_relative_error_and_output_measures_hand_values():
    ref = torch.tensor([3.0, 4.0])
    assert relative_error(torch.tensor([3.0, 4.0]), ref) == 0.0
    assert relative_error(torch.tensor([0.0, 4.0]), ref) == pytest.approx(3 / 5)
    assert relative_error(torch.zeros(2), torch.zeros(2)) == 0.0
    assert relative_error(torch.ones(2), torch.zeros(2)) == math.inf
    depth = torch.rand(6, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64) + 0.5
    assert depth_relative_error(2.5 * depth, depth) == pytest.approx(0.0, abs=1e-12)  # median scaling
    # ref = 1 everywhere, pred = (1, 1, 2): s = median(ref) / median(pred) = 1, AbsRel = (0 + 0 + 1) / 3.
    assert depth_relative_error(torch.tensor([1.0, 1.0, 2.0]), torch.ones(3)) == pytest.approx(1 / 3)
    assert math.isnan(depth_relative_error(torch.zeros(3), torch.ones(3)))  # no valid pixel
    points = torch.randn(4, 5, 3, generator=torch.Generator().manual_seed(1))
    assert point_relative_error(points, points) == 0.0
    ref = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 5.0]])
    assert point_relative_error(ref + torch.tensor([1.0, 0.0, 0.0]), ref) == pytest.approx(1 / 5)


def test_trajectory_errors_are_zero_after_a_similarity_and_nan_when_undefined():
    gen = np.random.default_rng(0)
    c2w = np.tile(np.eye(4), (6, 1, 1))
    c2w[:, :3, 3] = gen.normal(size=(6, 3))
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    moved = c2w.copy()
    moved[:, :3, :3] = rot @ c2w[:, :3, :3]
    moved[:, :3, 3] = 2.5 * c2w[:, :3, 3] @ rot.T + np.array([1.0, -2.0, 0.5])
    errors = trajectory_errors(moved, c2w)
    assert errors["ate"] == pytest.approx(0.0, abs=1e-9) and errors["rpe_rot"] == pytest.approx(0.0, abs=1e-6)
    assert errors["rpe_trans"] == pytest.approx(0.0, abs=1e-9)
    shifted = c2w.copy()
    shifted[3, :3, 3] += 1.0
    assert trajectory_errors(shifted, c2w)["ate"] > 0.1
    still = np.tile(np.eye(4), (4, 1, 1))  # every predicted position identical: the alignment is undefined
    assert all(math.isnan(v) for v in trajectory_errors(still, c2w[:4]).values())


def test_attention_is_fp32_sdpa_whatever_the_dtype():
    gen = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(1, 2, n, 8, generator=gen) for n in (3, 5, 5))
    mask = torch.tensor([True, True, False, True, True]).view(1, 1, 1, 5)
    scores = (q @ k.transpose(-1, -2)) / math.sqrt(8)
    expected = scores.masked_fill(~mask, float("-inf")).softmax(-1) @ v
    torch.testing.assert_close(attention(q, k, v, mask), expected)
    out = attention(q.bfloat16(), k.bfloat16(), v.bfloat16())
    assert out.dtype == torch.float32


# ---------------------------------------------------------------------------------------------- simulated stream
@pytest.mark.parametrize("values", ["keys", "stream"])
def test_capacity_at_least_the_stream_gives_zero_drift_for_every_policy(values):
    frames = 20
    result = drift_simulated(_spec(frames), mid_capacity=frames, values=values, queries=None)
    assert {r["variant"] for r in result.attention_rows} == set(DRIFT_POLICIES)
    assert len(result.attention_rows) == frames * len(DRIFT_POLICIES) * 2
    worst = max(r["teacher_forced"] for r in result.attention_rows)
    assert worst <= FP32
    summary = result.summary()
    assert summary["evicted"] is False and summary["variants"]["kcenter"]["free_running_final"] is None


def test_reference_is_plain_full_history_attention():
    """FIFO with M = 1 and no first frame attends to frames {t-1, t}: its drift row equals that attention
    against attention over every frame, computed here from the stream alone."""
    spec = _spec(12, num_layers=1)
    result = drift_simulated(spec, policies=["fifo"], mid_capacity=1, keep_first=False, queries=None)
    frames = [keys[0] for _, keys, _, _ in SyntheticStream(spec)]
    for t in range(1, 12):
        q = frames[t]
        full = torch.cat(frames[: t + 1], dim=2)
        window = torch.cat(frames[t - 1 : t + 1], dim=2)
        expected = relative_error(attention(q, window, window), attention(q, full, full))
        row = next(r for r in result.attention_rows if r["frame"] == t)
        assert row["teacher_forced"] == pytest.approx(expected, rel=1e-5, abs=1e-6)
    assert result.attention_rows[0]["teacher_forced"] <= FP32  # frame 0 attends to itself only


def _revisit(spec, *, visit=4, excursion=10, sharpness=12.0, seed=0):
    """Frame 0 at place A, frames 1..visit at place B, then an excursion through places close to each other
    (C, drifting slowly) and far from B; the last frame's queries look for B: the frames that matter are
    1..visit. Values name the place (a value direction per place, little noise)."""
    gen = torch.Generator().manual_seed(seed)
    H, N, D = spec.num_heads, spec.tokens_per_frame, spec.head_dim
    e = torch.eye(D)
    value_dirs = torch.nn.functional.normalize(torch.randn(3, D, generator=gen), dim=-1)
    assert spec.frames == 1 + visit + excursion + 1
    for t in range(spec.frames):
        if t == 0:
            key, value = e[0], value_dirs[0]
        elif t <= visit:
            key, value = e[1], value_dirs[1]
        else:
            key, value = torch.nn.functional.normalize(e[2] + 0.05 * (t - visit - 1) * e[3], dim=0), value_dirs[2]
        keys = key.view(1, 1, 1, D) + 0.05 * torch.randn(1, H, N, D, generator=gen)
        values = value.view(1, 1, 1, D) + 0.05 * torch.randn(1, H, N, D, generator=gen)
        queries = [sharpness * e[1].view(1, 1, 1, D).expand(1, H, N, D)] if t == spec.frames - 1 else None
        yield t, [keys], [values], queries


def test_kcenter_keeps_what_a_revisit_reads_and_fifo_does_not():
    spec = _spec(16, num_layers=1)
    final = {}
    for M in (1, 2):
        result = drift_simulated(spec, mid_capacity=M, values="stream", queries=None, stream=_revisit(spec))
        final[M] = {name: m["teacher_forced_final"] for name, m in result.summary()["variants"].items()}
    # M = 2: k-center keeps a frame of B through the excursion (B is the farthest from every new frame),
    # FIFO keeps the two newest excursion frames: the revisit's queries find B in one memory, not the other.
    assert final[2]["kcenter"] < 0.25 * final[2]["fifo"]
    assert final[2]["fifo"] > 0.5
    # M = 1: the bank holds only the newest candidate (it is never evicted), so every frame-level policy keeps
    # the same frames: the smallest bank where policies can differ is M = 2.
    frame_level = [final[1][p] for p in policy_names(FRAME)]
    assert max(frame_level) - min(frame_level) <= FP32


def test_simulated_rows_summary_and_ranking():
    result = drift_simulated(_spec(30), mid_capacity=3, queries=4)
    assert result.queries == 4 and result.budget_frames == 5 and result.steady_from == 5
    summary = result.summary()
    ranking = summary["ranking"]
    finals = [summary["variants"][n]["teacher_forced_final"] for n in ranking]
    assert finals == sorted(finals) and set(ranking) == set(DRIFT_POLICIES)
    for name, m in summary["variants"].items():
        frames, values = result.per_frame(name, "teacher_forced")
        assert m["teacher_forced_final"] == pytest.approx(values[-1])
        assert m["teacher_forced_mean"] == pytest.approx(np.mean(values[5:]))
        assert len(m["teacher_forced_final_per_layer"]) == 2
        assert all(v <= FP32 for v in values[:5])  # nothing evicted before the pool is full
    assert any(v > 0.01 for v in result.per_frame("fifo", "teacher_forced")[1][5:])
    text = result.summary_text()
    assert text.index(ranking[0]) < text.index(ranking[-1]) and "teacher-forced" in text


# ---------------------------------------------------------------------------------------------- StreamVGGT
def _fake_model():
    torch.manual_seed(0)
    return FakeStreamVGGT().eval()


def test_streamvggt_pass_is_zero_when_the_capacity_covers_the_stream():
    model = _fake_model()
    frames = torch.rand(8, 3, 28, 42)
    result = drift_streamvggt(model, frames, mid_capacity=8, anchors_from_mid=2, queries=None, device="cpu")
    assert result.frames == 8 and result.num_layers == len(model.aggregator.global_blocks)
    for r in result.attention_rows:
        assert r["teacher_forced"] <= FP32, r
        if r["policy"] != "token_diversity":
            assert r["free_running"] <= FP32, r
    for r in result.output_rows:
        assert r["depth_rel"] <= FP32 and r["points_rel"] <= FP32
        if r["frame"] >= 1:
            assert r["ate"] <= 1e-6 and r["rpe_trans"] <= 1e-6 and r["rpe_rot"] <= 1e-3
    assert {r["variant"] for r in result.output_rows} == set(result.variants) - {"token_diversity"}
    assert any("token_diversity" in note for note in result.notes)


def test_streamvggt_pass_measures_every_variant_under_a_small_budget():
    model = _fake_model()
    frames = torch.rand(9, 3, 28, 42)
    result = drift_streamvggt(model, frames, mid_capacity=3, anchors_from_mid=1, queries=5, device="cpu")
    layers, names = result.num_layers, list(result.variants)
    assert len(result.attention_rows) == 9 * len(names) * layers
    assert len(result.output_rows) == 9 * (len(names) - 1)
    assert result.queries == 5 and result.budget_frames == 5
    for r in result.attention_rows:
        if r["frame"] < 4:  # the pools still hold every frame: no drift yet (the +anchors bank fills at frame 3)
            assert r["teacher_forced"] <= FP32 or (r["anchors"] and r["frame"] == 3), r
        if r["policy"] == "token_diversity":
            assert math.isnan(r["free_running"])
        else:
            assert math.isfinite(r["free_running"])
    late = [r["teacher_forced"] for r in result.attention_rows if r["frame"] >= 6]
    assert max(late) > 1e-3  # evictions change the attention
    assert adapter_patched(model) is None  # every pass reverts the model
    with pytest.raises(ValueError, match="re-readable"):
        drift_streamvggt(model, iter(frames), mid_capacity=3)


def adapter_patched(model):
    from fvkv.integrations.streamvggt import patched_handle

    return patched_handle(model)


@needs_streamvggt
def test_streamvggt_tiny_random_weights_drift_on_cpu():
    from fvkv.diagnostics import random_streamvggt

    model = random_streamvggt("tiny", device="cpu", seed=0)
    frames = synthetic_video(8, 56, 70, seed=0)
    covered = drift_streamvggt(model, frames, mid_capacity=8, anchors_from_mid=2, queries=None, device="cpu")
    assert max(r["teacher_forced"] for r in covered.attention_rows) <= FP32
    assert max(r["free_running"] for r in covered.attention_rows if r["policy"] != "token_diversity") <= FP32
    assert max(r["depth_rel"] for r in covered.output_rows) <= FP32
    bounded = drift_streamvggt(model, frames, mid_capacity=2, anchors_from_mid=1, queries=None, device="cpu")
    late = [r["teacher_forced"] for r in bounded.attention_rows if r["frame"] >= 5]
    assert late and max(late) > 1e-3 and all(math.isfinite(v) for v in late)
    assert all(math.isfinite(r["depth_rel"]) for r in bounded.output_rows)


def test_synthetic_video_pans_and_returns():
    video = synthetic_video(9, 28, 42, seed=1)
    assert video.shape == (9, 3, 28, 42) and float(video.min()) >= 0 and float(video.max()) <= 1
    torch.testing.assert_close(video[0], video[-1])  # the pan comes back to where it started
    assert float((video[4] - video[0]).abs().mean()) > 0.01
    with pytest.raises(ValueError, match="frames"):
        synthetic_video(0)
