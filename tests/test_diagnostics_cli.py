"""`fvkv diagnose`: every output is written and parses back, budgets are equal and exact, measurements agree
with the public diagnostics, and the StreamVGGT path runs on the protocol-faithful test model."""

from __future__ import annotations

import csv
import json
import math
import sys

import numpy as np
import pytest
import torch

import fvkv.integrations.streamvggt as adapter
from fvkv.cli import build_parser, main
from fvkv.config import FrameKVConfig
from fvkv.diagnostics import (
    CSV_FIELDS,
    DEFAULT_POLICIES,
    PolicyProbe,
    attended_frames,
    diagnose_simulated,
    diagnose_streamvggt,
    directional_contrast,
    local_mask,
)
from fvkv.synthetic import SyntheticStream, SyntheticStreamSpec
from tests.fake_streamvggt import FakeStreamVGGT
from tests.streams import write_image_folder

PNG = b"\x89PNG\r\n\x1a\n"
POLICIES = DEFAULT_POLICIES  # what fvkv diagnose compares by default
FRAMES, M, N, LAYERS = 24, 4, 8, 2
SMALL = [
    "--frames",
    str(FRAMES),
    "--mid-capacity",
    str(M),
    "--layers",
    str(LAYERS),
    "--heads",
    "2",
    "--tokens",
    str(N),
    "--head-dim",
    "8",
    "--places",
    "4",
    "--no-progress",
]


@pytest.fixture(scope="module")
def diagnose_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("diagnose")
    assert main(["diagnose", *SMALL, "--out", str(out)]) == 0
    return out


def _rows(out):
    return list(csv.DictReader((out / "diagnose.csv").open()))


def test_diagnose_writes_every_file_and_they_parse(diagnose_out):
    out = diagnose_out
    for name in ("delta_k.png", "s_eff.png", "memory.png", *(f"retention_{p}.png" for p in POLICIES)):
        assert (out / name).read_bytes()[:8] == PNG, name

    def png_height(name):
        return int.from_bytes((out / name).read_bytes()[20:24], "big")  # IHDR: width, height

    # s_eff has a second panel, each policy's difference to FIFO (equal budgets draw one line above it).
    assert png_height("s_eff.png") > 1.5 * png_height("delta_k.png")
    rows = _rows(out)
    assert list(rows[0]) == list(CSV_FIELDS)
    assert len(rows) == FRAMES * len(POLICIES) * LAYERS
    assert {(int(r["frame"]), r["policy"], int(r["layer"])) for r in rows} == {
        (t, p, l) for t in range(FRAMES) for p in POLICIES for l in range(LAYERS)
    }
    for r in rows:
        values = {k: float(r[k]) for k in CSV_FIELDS if k not in ("policy",)}  # every number parses
        assert 1.0 <= values["s_eff"] <= values["attended_tokens"] + 1e-6
        if not math.isnan(values["delta_k"]):
            assert values["delta_k"] <= values["bound"] + 1e-6
            assert -1.0 <= values["delta_k"] <= 2.0  # A_R in [0, 1], A_N in [-1, 1]
            assert values["delta_k"] == pytest.approx(values["a_r"] - values["a_n"], abs=2e-6)
        assert 0.0 <= values["covering_radius"] <= 2.0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["policies"]) == set(POLICIES) and summary["frames"] == FRAMES
    text = (out / "summary.txt").read_text()
    assert all(p in text for p in POLICIES) and "Delta_k" in text


def test_diagnose_budgets_are_equal_and_token_diversity_keeps_exactly_the_budget(diagnose_out):
    rows = _rows(diagnose_out)
    budget_after = (1 + M) * N  # first frame + M frames, once end_frame has evicted
    budget_attended = (1 + M + 1) * N  # ... plus the current frame, while it attends
    assert len({r["cache_bytes"] for r in rows}) == 1  # one memory for every policy and frame
    for r in rows:
        t = int(r["frame"])
        assert float(r["retained_tokens"]) == min(t + 1, 1 + M) * N
        assert float(r["attended_tokens"]) == min(t + 1, 2 + M) * N
        if r["policy"] != "token_diversity":
            assert int(r["retained_frames"]) == min(t + 1, 1 + M)
    steady = [r for r in rows if r["policy"] == "token_diversity" and int(r["frame"]) > M]
    assert steady and all(float(r["retained_tokens"]) == budget_after for r in steady)
    assert all(float(r["attended_tokens"]) == budget_attended for r in steady)
    # Token-level retention spreads the same budget over more frames than whole-frame retention.
    assert max(int(r["retained_frames"]) for r in steady) > 1 + M


def test_token_diversity_never_drops_the_first_frame():
    spec = SyntheticStreamSpec(frames=30, num_layers=1, num_heads=2, tokens_per_frame=N, head_dim=8, num_places=4)
    result = diagnose_simulated(spec, policies=["token_diversity", "fifo"], mid_capacity=3, window=2, queries=4)
    heat = result.probes["token_diversity"].heatmap()
    assert heat.shape == (30, 30)
    assert bool((heat[:, 0] > 0).all())  # some of frame 0 is always held (keep_first)
    assert bool((heat.sum(1) * N == torch.tensor([min(t + 1, 4) * N for t in range(30)])).all())
    fifo = result.probes["fifo"].heatmap()
    assert fifo[29].nonzero().flatten().tolist() == [0, 27, 28, 29]  # first frame + the 3 newest


def test_probe_measurements_equal_the_public_functions():
    """attended_frames + the batched core reproduce directional_contrast on the cache's own keys, per head."""
    spec = SyntheticStreamSpec(frames=12, num_layers=1, num_heads=3, tokens_per_frame=4, head_dim=8, num_places=3)
    cfg = FrameKVConfig(num_layers=1, num_heads=3, head_dim=8, tokens_per_frame=4, mid_capacity=3, dtype=torch.float32)
    from fvkv.cache import FrameKVCache
    from fvkv.token_cache import TokenKVCache

    for cache in (FrameKVCache(cfg), TokenKVCache(cfg.replace(policy="token_diversity"))):
        probe = PolicyProbe("p", window=2, layers=[0], heatmap_layer=0, cache=cache)
        for t, keys, values, _ in SyntheticStream(spec):
            probe.begin_frame(t)
            k_all, _ = cache.update(keys[0], values[0], 0)
            frames = attended_frames(cache, 0, t)[0, 0]
            assert int((frames == t).sum()) == 4  # the new frame's tokens are located
            if cache.attn_mask() is not None:
                assert torch.equal(frames >= 0, cache.attn_mask()[0, 0, 0])
            probe.observe(0, keys[0], k_all)
            cache.end_frame()
            probe.end_frame(0)
            valid = frames >= 0
            local = local_mask(frames[valid], t, 2)
            if t >= 2:
                expected = np.mean([directional_contrast(k_all[0, h][valid], local) for h in range(3)])
                assert probe.rows[-1]["delta_k"] == pytest.approx(expected, abs=1e-5)
            else:
                assert math.isnan(probe.rows[-1]["delta_k"])  # N is empty: every key is recent


def test_diagnose_help_documents_every_option():
    parser = build_parser()
    diagnose = parser._subparsers._group_actions[0].choices["diagnose"]
    options = [a for a in diagnose._actions if a.option_strings and a.dest != "help"]
    assert len(options) >= 20
    for action in options:
        assert action.help, f"--{action.dest} has no help text"


def _usage_error(capsys, argv, match):
    """``fvkv diagnose argv`` fails with one line on stderr naming ``match``, exit status 2, no traceback."""
    try:
        status = main(["diagnose", *argv])
    except SystemExit as err:  # argparse-level refusals exit; the library's errors return from main
        status = err.code
    assert status == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("fvkv diagnose: "), err
    assert match in err and "Traceback" not in err


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--window", "0"], "--window"),
        (["--policies", "fifo", "fifo"], "twice"),
        (["--input", "x"], "--input needs --checkpoint"),
        (["--probe-layers", "5"], "probe_layers"),
        (["--heatmap-layer", "1", "--probe-layers", "0"], "heatmap_layer"),
        (["--mid-capacity", "x"], "--mid-capacity"),
        (["--policies", "lru"], "--policies"),
        (["--noise", "-1"], "--noise"),
        (["--bogus"], "unrecognized arguments: --bogus"),
        (["--device", "tpu"], "--device"),
    ],
)
def test_diagnose_rejects_bad_options_in_one_line_with_status_2(tmp_path, capsys, argv, match):
    _usage_error(capsys, [*SMALL, "--out", str(tmp_path / "o"), *argv], match)


@pytest.fixture
def folder(tmp_path):
    return write_image_folder(tmp_path / "frames", 4)


def test_diagnose_names_what_is_missing_for_streamvggt(tmp_path, folder, monkeypatch, capsys):
    _usage_error(capsys, ["--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o")], "needs --input")
    _usage_error(
        capsys,
        ["--checkpoint", str(tmp_path / "none.pt"), "--input", str(folder), "--out", str(tmp_path / "o")],
        "checkpoint not found",
    )
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"x")
    monkeypatch.setitem(sys.modules, "streamvggt.models.streamvggt", None)
    _usage_error(
        capsys,
        ["--checkpoint", str(ckpt), "--input", str(folder), "--out", str(tmp_path / "o"), "--device", "cpu"],
        "StreamVGGT is not installed",
    )


def test_diagnose_a_stream_too_short_for_the_summary_window_says_so(tmp_path, capsys):
    """3 frames with w = 4: every key is recent, so Delta_k is undefined: n/a and one line why, never nan."""
    out = tmp_path / "short"
    assert main(["diagnose", *SMALL, "--frames", "3", "--out", str(out), "--no-plot"]) == 0
    text = capsys.readouterr().out
    assert "nan" not in text.lower()
    assert "the stream ends before the caches fill" in text
    assert "n/a, they need keys older than the window (w=4), which a stream of 3 frames does not have" in text
    summary = json.loads((out / "summary.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert summary["caches_filled"] is False and summary["steady_state_from_frame"] == 0
    for m in summary["policies"].values():
        assert m["delta_k"] is None and m["bound"] is None and m["a_n"] is None
        assert m["s_eff"] > 1 and m["a_r"] is not None  # what exists is summarised


def test_diagnose_on_streamvggt_layout_runs_every_policy(tmp_path, folder, monkeypatch):
    torch.manual_seed(0)
    model = FakeStreamVGGT().eval()
    monkeypatch.setattr(adapter, "load_streamvggt", lambda checkpoint, device: model)
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"stand-in")
    out = tmp_path / "out"
    assert (
        main(
            [
                "diagnose",
                "--checkpoint",
                str(ckpt),
                "--input",
                str(folder),
                "--out",
                str(out),
                "--mid-capacity",
                "2",
                "--window",
                "2",
                "--queries",
                "8",
                "--device",
                "cpu",
                "--no-progress",
            ]
        )
        == 0
    )
    rows = _rows(out)
    layers = len(model.aggregator.global_blocks)
    assert len(rows) == 4 * len(POLICIES) * layers
    tokens = 3 + (392 // 14) * (518 // 14)  # camera + 2 register tokens + patches of a 392 x 518 frame
    for r in rows:
        t = int(r["frame"])
        assert float(r["retained_tokens"]) == min(t + 1, 3) * tokens
        assert 1.0 <= float(r["s_eff"]) <= float(r["attended_tokens"])
        if r["delta_k"] != "nan":
            assert float(r["delta_k"]) <= float(r["bound"]) + 1e-6
    assert (out / "retention_token_diversity.png").read_bytes()[:8] == PNG
    # Everything is undone: no fvkv patch and no diagnostic hook is left on the model.
    assert adapter.patched_handle(model) is None
    for block in model.aggregator.global_blocks:
        assert "forward" not in vars(block.attn)
        assert not block.attn._forward_hooks and not block.attn._forward_pre_hooks


def test_streamvggt_queries_are_the_patched_attentions_queries(monkeypatch):
    """The hooked queries are the ones the patched attention uses: the entropy the probe reports equals the
    entropy of softmax(q k^T / sqrt(d)) recomputed from the q and K handed to SDPA."""
    import types

    import fvkv.integrations.streamvggt.patch as patch

    seen = []

    def recording_sdpa(q, k, v, attn_mask=None):
        seen.append((q.detach().clone(), k.detach().clone(), None if attn_mask is None else attn_mask.clone()))
        return torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)

    monkeypatch.setattr(patch, "F", types.SimpleNamespace(scaled_dot_product_attention=recording_sdpa))
    torch.manual_seed(1)
    model = FakeStreamVGGT().eval()
    frames = torch.rand(4, 3, 28, 42)  # 2 x 3 patches + 3 special tokens = 9 tokens per frame
    result = diagnose_streamvggt(
        model, frames, policies=["kcenter"], mid_capacity=2, window=1, queries=1000, probe_layers=[1], heatmap_layer=1
    )
    rows = result.probes["kcenter"].rows
    assert [r["frame"] for r in rows] == [0, 1, 2, 3]
    depth = len(model.aggregator.global_blocks)
    for t, row in enumerate(rows):
        q, k, mask = seen[t * depth + 1]  # layer 1 of frame t
        scores = (q @ k.transpose(-1, -2)) / math.sqrt(q.shape[-1])
        if mask is not None:
            scores = scores.masked_fill(~mask, float("-inf"))
        p = scores.softmax(-1)
        entropy = float(-(torch.where(p > 0, p * p.log(), torch.zeros_like(p))).sum(-1).mean())
        assert row["entropy"] == pytest.approx(entropy, abs=1e-4)
    # w = 1: frame 0 attends only to itself, so N is empty and Delta_k undefined; later frames have both.
    assert math.isnan(rows[0]["delta_k"]) and rows[0]["attended_tokens"] == 9
    assert all(not math.isnan(r["delta_k"]) for r in rows[1:])
    with pytest.raises(ValueError, match="re-readable"):
        diagnose_streamvggt(model, iter(frames), policies=["fifo"])
