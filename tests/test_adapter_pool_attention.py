"""The patched global attention through fvkv's pool attention equals it through SDPA, warm-up and eviction included.

CPU: the torch reference of ``pool_attention`` (fp32, the same mask as SDPA: equal within fp32 rounding).
GPU: the Triton kernel, in eager frames and in CUDA-graph replays.
"""

from __future__ import annotations

import pytest
import torch

from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream
from fvkv.integrations.streamvggt.patch import ATTENTION_CHOICES, AUTO_USES_POOL_KERNEL, auto_prefers_pool_kernel
from tests.test_streamvggt_adapter import _frames, _inference, _model

OUTPUTS = ("pose_enc", "depth", "depth_conf")


def _run(model, frames, attention, cuda_graph=False, dtype=None, **options):
    options = dict(mid_capacity=3, num_anchors=2, anchor_gap=2, tau_conf=0.0, tau_novel=0.0) | options
    handle = apply_fvkv_to_streamvggt(model, **options)
    handle.attention = attention
    last = len(model.aggregator.global_blocks) - 1
    results = [
        {**{k: out[k].clone() for k in OUTPUTS}, "ids": handle.cache.frame_ids(last)}
        for out in stream(model, frames, progress=False, outputs=OUTPUTS, cuda_graph=cuda_graph, dtype=dtype)
    ]
    revert_fvkv(model)
    return results


def _assert_same(a_run, b_run, rtol, atol):
    for t, (a, b) in enumerate(zip(a_run, b_run, strict=True)):
        assert torch.equal(a["ids"], b["ids"]), f"frame {t}: the selections differ"
        for key in OUTPUTS:
            torch.testing.assert_close(b[key], a[key], rtol=rtol, atol=atol, msg=f"{key} differs at frame {t}")


def test_pool_attention_equals_sdpa_in_the_patched_model_on_the_cpu():
    model, frames = _model(), _frames(12)
    _assert_same(_run(model, frames, "sdpa"), _run(model, frames, "pool"), rtol=1e-5, atol=1e-5)


def test_pool_attention_with_nothing_evicted_equals_the_unpatched_model():
    # An independent reference for the pool path: the host model's own loop (its own cache, its own attention).
    model, frames = _model(), _frames(8)
    ref = _inference(model, frames)
    got = _run(model, frames, "pool", mid_capacity=8, num_anchors=0)
    for t, (a, b) in enumerate(zip(ref, got, strict=True)):
        assert b["ids"].tolist() == [list(range(t + 1))]
        torch.testing.assert_close(b["pose_enc"], a["camera_pose"], rtol=1e-5, atol=1e-5, msg=f"frame {t}")
        torch.testing.assert_close(b["depth"], a["depth"][..., 0], rtol=1e-5, atol=1e-5, msg=f"frame {t}")
        torch.testing.assert_close(b["depth_conf"], a["depth_conf"], rtol=1e-5, atol=1e-5, msg=f"frame {t}")


def test_attention_choice_is_checked_and_fixed_inside_a_frame():
    handle = apply_fvkv_to_streamvggt(_model(), mid_capacity=3)
    assert handle.attention == "auto" and ATTENTION_CHOICES == ("auto", "sdpa", "pool")
    with pytest.raises(ValueError, match="attention must be one of"):
        handle.attention = "flash"
    assert handle.attention == "auto"
    handle.frame_open = True
    with pytest.raises(RuntimeError, match="open frame"):
        handle.attention = "sdpa"
    assert handle.attention == "auto"


@pytest.mark.parametrize(
    "batch, masked, kernel",
    [(1, False, True), (1, True, True), (2, False, True), (8, False, True), (9, False, False), (16, True, True)],
)
def test_auto_rule_follows_the_h200_measurements(batch, masked, kernel):
    # The 2026-12-21 H200 split sweep against cuDNN's SDPA (benchmarks/results/attention_nvidia-h200_2026-12-19.csv):
    # the kernel at every batch measured (1-8) and wherever slots are empty; cuDNN past the measurements.
    assert auto_prefers_pool_kernel(batch, masked) is kernel
    assert AUTO_USES_POOL_KERNEL is True  # the adapter's fp32 in-model GPU test of the kernel passed (H200)


def test_pool_attention_refuses_the_token_level_cache():
    model = _model()
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=3, policy="token_diversity")
    handle.attention = "pool"
    # Through the model's own loop: stream() refuses a token-level policy before any attention runs.
    with pytest.raises(ValueError, match="attention='pool' needs frame slots"), torch.no_grad():
        model.inference([{"img": f[None]} for f in _frames(2)])
    revert_fvkv(model)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="the Triton pool-attention kernel runs on CUDA here")
@pytest.mark.parametrize("cuda_graph", [False, True])
def test_pool_attention_kernel_equals_sdpa_in_the_patched_model_on_the_gpu(cuda_graph):
    model, frames = _model().cuda(), _frames(12).cuda()
    # fp32, no autocast (stream() runs bf16 on CUDA by default, whose rounding is far above this tolerance): the
    # kernel runs IEEE fp32 dot products, so SDPA and the kernel differ by the order of their sums only.
    sdpa = _run(model, frames, "sdpa", backend="triton", dtype=torch.float32)
    pool = _run(model, frames, "pool", backend="triton", cuda_graph=cuda_graph, dtype=torch.float32)
    _assert_same(sdpa, pool, rtol=1e-4, atol=1e-5)


_INTERPRETED_RUN = """
import torch
from tests.test_adapter_pool_attention import _assert_same, _run
from tests.test_streamvggt_adapter import _frames, _inference, _model

model, frames = _model(), _frames(8)
_assert_same(_run(model, frames, "sdpa"), _run(model, frames, "pool", backend="triton"), rtol=1e-4, atol=1e-5)
print("ok")
"""


def test_pool_attention_kernel_equals_sdpa_in_the_patched_model_in_the_interpreter():
    """The Triton path end to end (fused end_frame, frame writer, pool-attention kernel) on CPU tensors.

    A subprocess: the interpreter is chosen when Triton decorates the kernels (see tests/test_kernels_harness.py).
    """
    import os
    import subprocess
    import sys
    from pathlib import Path

    pytest.importorskip("triton")
    root = Path(__file__).resolve().parents[1]
    done = subprocess.run(
        [sys.executable, "-c", _INTERPRETED_RUN],
        cwd=root,
        env={**os.environ, "TRITON_INTERPRET": "1", "PYTHONPATH": str(root)},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0 and done.stdout.strip().endswith("ok"), done.stderr[-3000:]
