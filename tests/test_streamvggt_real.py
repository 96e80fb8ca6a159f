"""The adapter against an installed StreamVGGT (its public source on PYTHONPATH); skipped when it is absent, failed
when it is there but does not import.

CPU: a small configuration (conv patch embed, 2 blocks). GPU (``FVKV_STREAMVGGT_FULL=1`` with CUDA): the full
518x392 architecture with random weights, bf16 autocast as StreamVGGT's demo runs it.
"""

from __future__ import annotations

import os

import torch

from fvkv.integrations.streamvggt import apply_fvkv_to_streamvggt, revert_fvkv, stream
from tests._host import import_streamvggt

# Absent: the module skips. Present but a module of its own missing or broken: it fails (tests/_host.py).
aggregator_mod, camera_mod, dpt_mod = import_streamvggt(
    ("streamvggt.models.aggregator", "streamvggt.heads.camera_head", "streamvggt.heads.dpt_head")
)

FULL = os.environ.get("FVKV_STREAMVGGT_FULL") == "1" and torch.cuda.is_available()


def _model():
    torch.manual_seed(0)
    m = torch.nn.Module()
    if FULL:
        m.aggregator = aggregator_mod.Aggregator()
        m.camera_head = camera_mod.CameraHead(dim_in=2048)
        m.depth_head = dpt_mod.DPTHead(dim_in=2048, output_dim=2, activation="exp", conf_activation="expp1")
        return m.cuda().eval(), (392, 518)
    m.aggregator = aggregator_mod.Aggregator(
        img_size=56, patch_size=14, embed_dim=64, depth=2, num_heads=4, patch_embed="conv"
    )
    m.camera_head = camera_mod.CameraHead(dim_in=128, trunk_depth=2, num_heads=4)
    m.depth_head = dpt_mod.DPTHead(
        dim_in=128,
        output_dim=2,
        features=16,
        out_channels=[8, 16, 32, 32],
        intermediate_layer_idx=[0, 1, 1, 1],
        activation="exp",
        conf_activation="expp1",
    )
    return m.eval(), (56, 70)


def _loop(model, frames, amp):
    """StreamVGGT's own streaming loop (as in StreamVGGT.inference): aggregator + camera head with caches."""
    past, past_cam, outs = [None] * model.aggregator.depth, [None] * model.camera_head.trunk_depth, []
    device = frames.device.type
    with torch.no_grad():
        for t, f in enumerate(frames):
            with torch.autocast(device, dtype=torch.bfloat16, enabled=amp):
                tokens, start, past = model.aggregator(
                    f[None, None], past_key_values=past, use_cache=True, past_frame_idx=t
                )
            with torch.autocast(device, enabled=False):
                poses, past_cam = model.camera_head(tokens, past_key_values_camera=past_cam, use_cache=True)
                depth, conf = model.depth_head(tokens, images=f[None, None], patch_start_idx=start)
            outs.append({"tokens": [x.float() for x in tokens], "pose": poses[-1][:, 0], "depth": depth[:, 0, ..., 0]})
    return outs


def _max_err(ref, got, key="tokens"):
    if key == "tokens":
        return max((y - x).abs().max().item() for a, b in zip(ref, got) for x, y in zip(a[key], b[key]))
    return max((b[key] - a[key]).abs().max().item() for a, b in zip(ref, got))


def test_patched_equals_unpatched_without_eviction():
    model, (h, w) = _model()
    device = next(model.parameters()).device
    frames = torch.rand(8, 3, h, w, device=device)
    ref32 = _loop(model, frames, amp=False)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=8)
    got32 = _loop(model, frames, amp=False)
    tol = 1e-5 if not FULL else 1e-3  # the full model in fp32 on the GPU sums 24 layers of 1041-token attention
    assert _max_err(ref32, got32) <= tol * max(1.0, max(x.abs().max().item() for x in ref32[-1]["tokens"]))
    assert _max_err(ref32, got32, "pose") <= tol
    if FULL:  # bf16: within the unpatched model's own bf16-vs-fp32 error
        got16 = _loop(model, frames, amp=True)
        revert_fvkv(model)
        ref16 = _loop(model, frames, amp=True)
        assert _max_err(ref32, got16) <= 1.5 * _max_err(ref32, ref16) + 1e-3
        assert _max_err(ref32, got16, "pose") <= 1.5 * _max_err(ref32, ref16, "pose") + 1e-3
    handle.end_frame()
    revert_fvkv(model)


def test_stream_matches_the_models_own_loop_and_bounds_memory():
    model, (h, w) = _model()
    device = next(model.parameters()).device
    frames = torch.rand(8, 3, h, w, device=device)
    ref = _loop(model, frames, amp=FULL)
    got = list(stream(model, frames, mid_capacity=8, progress=False, outputs=("pose_enc", "depth")))
    tol = 1e-5 if not FULL else 5e-2
    for a, b in zip(ref, got):
        torch.testing.assert_close(b["pose_enc"], a["pose"], rtol=tol, atol=tol)
        torch.testing.assert_close(b["depth"], a["depth"], rtol=tol, atol=tol)
    # with eviction the cache stays at its budget for any stream length
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2)
    list(stream(model, torch.rand(10, 3, h, w, device=device), progress=False, outputs=("pose_enc",)))
    assert handle.cache.frame_ids(0).shape == (1, 3) and handle.cache.frame_ids(0)[0, 0].item() == 0
    revert_fvkv(model)


def test_a_resumed_stream_equals_the_uninterrupted_one():
    # StreamVGGT's own classes: the state (frame cache, camera cache, counters, anchors) cut at frame 5 of 10 and
    # resumed in a fresh patch gives the uninterrupted stream's outputs, bit for bit in fp32 on the CPU.
    import io

    model, (h, w) = _model()
    device = next(model.parameters()).device
    frames = torch.rand(10, 3, h, w, device=device)
    options = dict(mid_capacity=2, num_anchors=1, anchor_gap=2, tau_conf=0.0, tau_novel=0.0)
    keys = ("depth", "pose_enc")
    whole = [{k: r[k].clone() for k in keys} for r in stream(model, frames, outputs=keys, progress=False, **options)]
    handle = apply_fvkv_to_streamvggt(model, **options)
    for r in stream(model, frames, outputs=keys, progress=False):
        if r["frame"] == 4:
            buffer = io.BytesIO()
            torch.save(handle.state_dict(), buffer)
            break
    revert_fvkv(model)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    rest = list(stream(model, frames, outputs=keys, progress=False, resume=state, **options))
    assert [r["frame"] for r in rest] == list(range(5, 10))
    exact = device.type == "cpu" and not FULL
    for got, want in zip(rest, whole[5:], strict=True):
        for k in keys:
            if exact:
                assert torch.equal(got[k], want[k]), k
            else:  # bf16 on the GPU: the same kernels on the same inputs, but allow for nondeterministic reductions
                torch.testing.assert_close(got[k], want[k], rtol=1e-2, atol=1e-2)
