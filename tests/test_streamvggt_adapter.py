"""The StreamVGGT adapter on a test model that follows StreamVGGT's cache protocol exactly (CPU, in CI).

`tests/test_streamvggt_real.py` runs the same checks against an installed StreamVGGT when it imports.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fvkv import RetentionOptions
from fvkv.integrations.frames import count_frames
from fvkv.integrations.streamvggt import (
    apply_fvkv_to_streamvggt,
    fvkv_streamvggt,
    new_frame_qkv,
    patched_handle,
    revert_fvkv,
    stream,
)
from tests.fake_streamvggt import FakeStreamVGGT

H_IMG, W_IMG = 28, 42


def _model(seed=0):
    torch.manual_seed(seed)
    return FakeStreamVGGT().eval()


def _frames(n, seed=1):
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, H_IMG, W_IMG, generator=gen)


def _inference(model, frames):
    with torch.no_grad():
        return model.inference([{"img": f[None]} for f in frames])


def _assert_close_runs(ref, got, atol=1e-5):
    for t, (a, b) in enumerate(zip(ref, got)):
        for x, y in zip(a["tokens"], b["tokens"]):
            torch.testing.assert_close(y, x, rtol=1e-5, atol=atol, msg=f"tokens differ at frame {t}")
        torch.testing.assert_close(b["camera_pose"], a["camera_pose"], rtol=1e-5, atol=atol)


def test_no_eviction_equals_unpatched_inference():
    model, frames = _model(), _frames(10)
    ref = _inference(model, frames)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=10)
    got = _inference(model, frames)
    _assert_close_runs(ref, got)
    handle.end_frame()
    assert handle.cache.frame_ids(0).tolist() == [list(range(10))]


def test_stream_equals_unpatched_inference():
    model, frames = _model(), _frames(9)
    ref = _inference(model, frames)
    got = list(
        stream(
            model, frames, mid_capacity=9, progress=False, outputs=("depth", "depth_conf", "pose_enc", "world_points")
        )
    )
    assert patched_handle(model) is None  # stream() reverts what it patched
    assert [r["frame"] for r in got] == list(range(9))
    for a, b in zip(ref, got):
        torch.testing.assert_close(b["pose_enc"], a["camera_pose"], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(b["depth"], a["depth"][..., 0], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(b["depth_conf"], a["depth_conf"], rtol=1e-5, atol=1e-5)
        assert b["world_points"].shape == (1, H_IMG, W_IMG, 3)


def test_bf16_error_within_the_unpatched_models_own_bf16_error():
    model, frames = _model(), _frames(8)
    ref32 = _inference(model, frames)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        ref16 = _inference(model, frames)
        with fvkv_streamvggt(model, mid_capacity=8):
            got16 = _inference(model, frames)

    def err(run):
        return max(
            (y.float() - x).abs().max().item() for a, b in zip(ref32, run) for x, y in zip(a["tokens"], b["tokens"])
        )

    assert err(got16) <= 1.5 * err(ref16) + 1e-3


def _independent_qkv(attn, x, pos):
    """The test's own computation of one frame's q, k, v (norm and RoPE on this frame alone)."""
    B, N, _ = x.shape
    q, k, v = attn.qkv(x).reshape(B, N, 3, attn.num_heads, attn.head_dim).permute(2, 0, 3, 1, 4)
    q, k = attn.q_norm(q), attn.k_norm(k)
    if attn.rope is not None and pos is not None:
        q, k = attn.rope(q, pos), attn.rope(k, pos)
    return q, k, v


def test_with_eviction_attention_equals_attention_over_reported_frames():
    model, frames = _model(), _frames(14)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=3, num_anchors=1, anchor_gap=3, tau_conf=0.0, tau_novel=0.0)
    L = len(model.aggregator.global_blocks)
    keys, values, checked = {}, {}, {"global": 0, "camera": 0}
    frame = {"t": -1}
    camera_calls = {}

    def global_hook(layer):
        def hook(module, args, kwargs, output):
            x, pos = args[0], kwargs.get("pos")
            if layer == 0:
                frame["t"] += 1
            t = frame["t"]
            q, k, v = _independent_qkv(module, x, pos)
            keys[layer, t], values[layer, t] = k, v
            retained = [f for f in handle.cache.frame_ids(layer)[0].tolist() if f >= 0] + [t]
            K = torch.cat([keys[layer, f] for f in retained], dim=2)
            V = torch.cat([values[layer, f] for f in retained], dim=2)
            out = F.scaled_dot_product_attention(q, K, V).transpose(1, 2).reshape(x.shape)
            torch.testing.assert_close(output[0], module.proj(out), rtol=1e-5, atol=1e-5)
            checked["global"] += 1

        return hook

    def camera_hook(block):
        def hook(module, args, kwargs, output):
            t = frame["t"]
            j = camera_calls[block, t] = camera_calls.get((block, t), -1) + 1
            q, k, v = _independent_qkv(module, args[0], None)
            keys["cam", block, t, j], values["cam", block, t, j] = k, v
            retained = [f for f in handle.cache.frame_ids(L - 1)[0].tolist() if f >= 0]
            entries = [(f, i) for f in retained for i in range(4)] + [(t, i) for i in range(j + 1)]
            K = torch.cat([keys["cam", block, f, i] for f, i in entries], dim=2)
            V = torch.cat([values["cam", block, f, i] for f, i in entries], dim=2)
            out = F.scaled_dot_product_attention(q, K, V).transpose(1, 2).reshape(args[0].shape)
            torch.testing.assert_close(output[0], module.proj(out), rtol=1e-5, atol=1e-5)
            checked["camera"] += 1

        return hook

    hooks = [
        b.attn.register_forward_hook(global_hook(l), with_kwargs=True)
        for l, b in enumerate(model.aggregator.global_blocks)
    ]
    hooks += [
        b.attn.register_forward_hook(camera_hook(i), with_kwargs=True) for i, b in enumerate(model.camera_head.trunk)
    ]
    results = list(stream(model, frames, progress=False, outputs=("pose_enc",)))
    for h in hooks:
        h.remove()
    assert len(results) == 14
    assert checked == {"global": 14 * L, "camera": 14 * 4 * len(model.camera_head.trunk)}
    tiers = handle.cache.tiers(0)
    assert len(tiers["mid"][0]) == 3 and len(tiers["anchors"][0]) == 1  # eviction and promotion happened
    revert_fvkv(model)


def test_frame_count_seen_by_the_aggregator_is_bounded():
    model, frames = _model(), _frames(12)
    apply_fvkv_to_streamvggt(model, mid_capacity=2)
    past = [None] * model.aggregator.depth
    seen = []
    with torch.no_grad():
        for t, f in enumerate(frames):
            _, _, past = model.aggregator(f[None, None], past_key_values=past, use_cache=True, past_frame_idx=t)
            seen.append(past[0][0].shape[2])
    assert seen == [4] * 12  # P = first + M + 1 slots, from the first frame on


def test_revert_restores_outputs_bit_for_bit_and_originals():
    model, frames = _model(), _frames(6)
    ref = _inference(model, frames)
    forwards = [vars(b.attn).get("forward") for b in model.aggregator.global_blocks]
    apply_fvkv_to_streamvggt(model, mid_capacity=2)
    assert "forward" in vars(model.aggregator.global_blocks[0].attn)
    revert_fvkv(model)
    assert [vars(b.attn).get("forward") for b in model.aggregator.global_blocks] == forwards == [None] * 3
    assert "trunk_fn" not in vars(model.camera_head)
    back = _inference(model, frames)
    for a, b in zip(ref, back):
        assert all(torch.equal(x, y) for x, y in zip(a["tokens"], b["tokens"]))
        assert torch.equal(a["camera_pose"], b["camera_pose"])


def test_apply_twice_equals_once_and_models_do_not_share_state():
    a, b = _model(0), _model(0)
    frames = _frames(8)
    ha = apply_fvkv_to_streamvggt(a, mid_capacity=2)
    assert apply_fvkv_to_streamvggt(a, mid_capacity=2) is ha
    with pytest.raises(ValueError, match="already patched"):
        apply_fvkv_to_streamvggt(a, mid_capacity=3)
    hb = apply_fvkv_to_streamvggt(b, mid_capacity=2)
    _inference(a, frames)
    _inference(b, frames[:3])
    ha.end_frame()
    hb.end_frame()
    assert ha.cache is not hb.cache
    assert ha.cache.frames_seen == 8 and hb.cache.frames_seen == 3
    # a second inference call is a new stream: the cache starts again from frame 0
    _inference(a, frames[:2])
    ha.end_frame()
    assert ha.cache.frame_ids(0).tolist() == [[0, 1]]


def test_unknown_layout_and_inferred_options_raise_clearly():
    with pytest.raises(ValueError, match="model.aggregator is missing"):
        apply_fvkv_to_streamvggt(torch.nn.Linear(2, 2))
    model = _model()
    del model.camera_head.trunk
    with pytest.raises(ValueError, match="camera_head.trunk is missing"):
        apply_fvkv_to_streamvggt(model)
    with pytest.raises(ValueError, match="num_heads"):
        apply_fvkv_to_streamvggt(_model(), num_heads=4)
    with pytest.raises(ValueError, match="mid_capacity"):
        apply_fvkv_to_streamvggt(_model(), mid_capacity=0)


def test_stream_reads_a_folder_and_a_video(tmp_path):
    cv2 = pytest.importorskip("cv2", reason="opencv (the fvkv[eval] extra) reads the video")
    from PIL import Image

    rng = np.random.default_rng(0)
    pictures = (rng.uniform(0, 255, size=(4, 60, 80, 3))).astype(np.uint8)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, pic in enumerate(pictures):
        Image.fromarray(pic).save(folder / f"{i:03d}.png")
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (80, 60))
    for pic in pictures:
        writer.write(cv2.cvtColor(pic, cv2.COLOR_RGB2BGR))
    writer.release()
    model = _model()
    for source, count in ((folder, 4), (video, 2)):
        out = list(
            stream(
                model, source, mid_capacity=2, progress=False, outputs=("depth",), stride=2 if source == video else 1
            )
        )
        assert len(out) == count
        assert out[0]["depth"].shape == (1, 392, 518)  # 80x60 -> width 518, height 388.5 -> 392


def test_stream_rejects_unknown_outputs_and_mixed_sizes():
    model = _model()
    with pytest.raises(ValueError, match="outputs"):
        next(stream(model, _frames(2), outputs=("normals",), progress=False))
    mixed = [torch.rand(3, 28, 42), torch.rand(3, 42, 42)]
    with pytest.raises(ValueError, match="one size"):
        list(stream(model, mixed, progress=False, outputs=("pose_enc",)))
    with pytest.raises(ValueError, match="dtype must be None or one of"):
        next(stream(model, _frames(2), dtype=torch.int8, progress=False))
    assert patched_handle(model) is None


def test_a_model_patched_by_the_other_adapter_is_refused():
    model = _model()
    model._fvkv_lingbot_handle = object()  # as if fvkv's LingBot-Map adapter had patched it
    with pytest.raises(ValueError, match="patched by fvkv's LingBot-Map adapter"):
        apply_fvkv_to_streamvggt(model, mid_capacity=2)
    assert patched_handle(model) is None


def test_stream_refuses_a_token_level_policy_before_patching():
    # stream() runs the camera head, whose cache follows frame slots: refused up front, not at the first frame.
    model = _model()
    with pytest.raises(ValueError, match="stream needs a frame-level policy: policy='token_diversity'"):
        next(stream(model, _frames(2), progress=False, mid_capacity=2, policy="token_diversity"))
    assert patched_handle(model) is None
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2, policy="token_diversity")
    try:
        with pytest.raises(ValueError, match="stream needs a frame-level policy"):
            next(stream(model, _frames(2), progress=False))
        assert patched_handle(model) is handle and handle.cache is None
    finally:
        revert_fvkv(model)


def test_stream_dtype_float32_runs_without_autocast():
    """``dtype=torch.float32`` is no autocast: on the CPU (where the default is none) bit-identical to it."""
    model, frames = _model(), _frames(3)
    default = [o["pose_enc"] for o in stream(model, frames, progress=False, outputs=("pose_enc",), mid_capacity=2)]
    fp32 = stream(model, frames, progress=False, outputs=("pose_enc",), mid_capacity=2, dtype=torch.float32)
    for a, b in zip(default, [o["pose_enc"] for o in fp32], strict=True):
        assert torch.equal(a, b)
    # bf16 autocast does change them: the dtype reaches the step
    bf16 = stream(model, frames, progress=False, outputs=("pose_enc",), mid_capacity=2, dtype=torch.bfloat16)
    assert not all(torch.equal(a, b) for a, b in zip(default, [o["pose_enc"] for o in bf16], strict=True))


def _stream_with_ids(model, handle, frames, **kwargs):
    """stream()'s outputs plus the frames the last global layer retains after each frame."""
    results = []
    for out in stream(model, frames, progress=False, outputs=("pose_enc", "depth", "depth_conf"), **kwargs):
        results.append({**out, "ids": handle.cache.frame_ids(len(model.aggregator.global_blocks) - 1)})
    return results


@pytest.mark.gpu
@pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="CUDA graphs need a CUDA device (CPU sibling: "
    "test_cuda_graph_needs_a_cuda_device and test_cache_state's replayed() bookkeeping)",
)
@pytest.mark.parametrize("num_anchors", [0, 2])
def test_cuda_graph_stream_equals_eager_through_warmup_and_eviction(num_anchors):
    model, frames = _model().cuda(), _frames(16).cuda()
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=4, num_anchors=num_anchors)
    eager = _stream_with_ids(model, handle, frames)
    graphed = _stream_with_ids(model, handle, frames, cuda_graph=True)
    for t, (a, b) in enumerate(zip(eager, graphed, strict=True)):
        assert torch.equal(a["ids"], b["ids"]), f"frame {t}"
        for key in ("pose_enc", "depth", "depth_conf"):
            torch.testing.assert_close(b[key], a[key], rtol=1e-4, atol=1e-5, msg=f"{key} differs at frame {t}")
    assert handle.cache.frames_seen == 16 and eager[-1]["ids"].shape[1] < 16  # evicted, and counted right
    revert_fvkv(model)


@pytest.mark.gpu
@pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="CUDA graphs need a CUDA device (CPU sibling: "
    "test_attention_hook_sees_what_sdpa_gets_once_per_global_layer_per_frame)",
)
def test_cuda_graph_stream_with_an_attention_hook_runs_eagerly_and_calls_it():
    model, frames = _model().cuda(), _frames(8).cuda()
    L = len(model.aggregator.global_blocks)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=4)
    eager = _stream_with_ids(model, handle, frames)
    layers = []
    hook = handle.register_attention_hook(lambda layer, *_: layers.append(layer))
    hooked = _stream_with_ids(model, handle, frames, cuda_graph=True)
    hook.remove()
    assert layers == list(range(L)) * 8  # every frame's every global layer: no replay skipped the hook
    graphed = _stream_with_ids(model, handle, frames, cuda_graph=True)  # no hook: captured and replayed again
    for t, (a, b, c) in enumerate(zip(eager, hooked, graphed, strict=True)):
        assert torch.equal(a["ids"], b["ids"]) and torch.equal(a["ids"], c["ids"]), f"frame {t}"
        torch.testing.assert_close(b["pose_enc"], a["pose_enc"], rtol=1e-4, atol=1e-5, msg=f"frame {t}")
        torch.testing.assert_close(c["pose_enc"], a["pose_enc"], rtol=1e-4, atol=1e-5, msg=f"frame {t}")
    revert_fvkv(model)


@pytest.mark.gpu
@pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="needs a CUDA device (CPU sibling: test_frame_step_reads_the_normalisation_constants_once)",
)
def test_cuda_graph_stream_of_a_model_built_on_the_gpu():
    # Built under a default CUDA device, as bench_stream does: StreamVGGT's normalisation buffers stay on the CPU.
    torch.manual_seed(0)
    with torch.device("cuda"):
        model = FakeStreamVGGT().eval()
    assert model.aggregator._resnet_mean.device.type == "cpu"
    frames = _frames(8).cuda()
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=4)
    eager = _stream_with_ids(model, handle, frames)
    graphed = _stream_with_ids(model, handle, frames, cuda_graph=True)
    for t, (a, b) in enumerate(zip(eager, graphed, strict=True)):
        assert torch.equal(a["ids"], b["ids"]), f"frame {t}"
        torch.testing.assert_close(b["pose_enc"], a["pose_enc"], rtol=1e-4, atol=1e-5, msg=f"frame {t}")
    revert_fvkv(model)


def test_frame_step_reads_the_normalisation_constants_once():
    """The step copies the aggregator's mean/std to its device at set-up, not per frame (graph-capturable)."""
    model, frames = _model(), _frames(5)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2)
    expected = [out["pose_enc"] for out in stream(model, frames, progress=False, outputs=("pose_enc",))]
    agg = model.aggregator
    got = []
    for t, out in enumerate(stream(model, frames, progress=False, outputs=("pose_enc",))):
        got.append(out["pose_enc"])
        if t == 0:  # the step is built: later frames must not read the model's buffers again
            agg._resnet_mean.fill_(float("nan"))
    for t, (a, b) in enumerate(zip(expected, got, strict=True)):
        torch.testing.assert_close(b, a, rtol=0, atol=0, msg=f"frame {t}")
    handle.reset()
    revert_fvkv(model)


def _run_step(model, handle, frames, rehearse_after=()):
    """FrameStep outputs and the last layer's retained ids per frame; after frames in ``rehearse_after``
    both phases' steps run inside rehearsals (what the CUDA-graph runner does after the first frame)."""
    from fvkv.integrations.streamvggt.step import FrameStep

    step = FrameStep(model, handle, (1, *frames.shape[1:]), torch.device("cpu"), None, {"depth"})
    step.new_stream()
    results = []
    with torch.no_grad():
        for t, image in enumerate(frames):
            out = step(image[None])
            results.append({**out, "ids": handle.cache.frame_ids(len(model.aggregator.global_blocks) - 1)})
            if t in rehearse_after:
                for full in (False, True):
                    with step.rehearsal(full=full):
                        step(frames[(t + 3) % len(frames)][None])  # another image: its K/V must not leak
    return results


@pytest.mark.parametrize("num_anchors", [0, 2])
def test_rehearsed_steps_leave_the_stream_unchanged(num_anchors):
    """CPU sibling of the CUDA-graph test: the runner rehearses both phases after frame 0 to capture them."""
    model, frames = _model(), _frames(14)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=4, num_anchors=num_anchors)
    plain = _run_step(model, handle, frames)
    rehearsed = _run_step(model, handle, frames, rehearse_after=(0, 3, 9))
    assert handle.cache.frames_seen == 14 and plain[-1]["ids"].shape[1] < 14
    for t, (a, b) in enumerate(zip(plain, rehearsed, strict=True)):
        assert torch.equal(a["ids"], b["ids"]), f"frame {t}"
        for key in ("pose_enc", "depth", "depth_conf"):
            torch.testing.assert_close(b[key], a[key], rtol=0, atol=0, msg=f"{key} differs at frame {t}")
    revert_fvkv(model)


def test_rehearsal_needs_a_started_stream_and_a_closed_frame():
    from fvkv.integrations.streamvggt.step import FrameStep

    model = _model()
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2)
    step = FrameStep(model, handle, (1, 3, H_IMG, W_IMG), torch.device("cpu"), None, set())
    with pytest.raises(RuntimeError, match="first frame"):
        with step.rehearsal():
            pass
    step.new_stream()
    with torch.no_grad():
        step(_frames(1)[0][None])
    handle.frame_open = True  # as between a frame's global layers and its end_frame
    with pytest.raises(RuntimeError, match="open frame"):
        with step.rehearsal():
            pass
    revert_fvkv(model)


def test_cuda_graph_needs_a_cuda_device():
    with pytest.raises(ValueError, match="CUDA device"):
        next(stream(_model(), _frames(2), cuda_graph=True, progress=False, outputs=("pose_enc",)))


# ------------------------------------------------------------------------------------------ typed options
def test_retention_options_and_keyword_overrides_are_one_choice():
    model = _model()
    handle = apply_fvkv_to_streamvggt(model, RetentionOptions(mid_capacity=2, num_anchors=1))
    assert handle.retention == RetentionOptions(mid_capacity=2, num_anchors=1)
    # the same choice spelled as keyword overrides (the old calls) is the same patch
    assert apply_fvkv_to_streamvggt(model, mid_capacity=2, num_anchors=1) is handle
    assert apply_fvkv_to_streamvggt(model, RetentionOptions(mid_capacity=5), mid_capacity=2, num_anchors=1) is handle
    with pytest.raises(ValueError, match="already patched"):
        apply_fvkv_to_streamvggt(model, RetentionOptions(mid_capacity=2))
    _inference(model, _frames(6))
    handle.end_frame()
    assert handle.cache.cfg.retention == handle.retention and handle.cache.cfg.num_slots == 1 + 1 + 2 + 1
    revert_fvkv(model)
    assert apply_fvkv_to_streamvggt(model).retention == RetentionOptions()  # defaults: M = 16
    revert_fvkv(model)


def test_unbounded_and_unknown_options_raise_clearly():
    model = _model()
    with pytest.raises(ValueError, match="for_length"):
        apply_fvkv_to_streamvggt(model, RetentionOptions.unbounded())
    with pytest.raises(ValueError, match="unbounded"):
        apply_fvkv_to_streamvggt(model, mid_capacity=None)
    with pytest.raises(TypeError, match="mid_capacty"):
        apply_fvkv_to_streamvggt(model, mid_capacty=4)
    with pytest.raises(TypeError, match="retention"):
        apply_fvkv_to_streamvggt(model, {"mid_capacity": 4})
    with pytest.raises(ValueError, match="dtype"):
        apply_fvkv_to_streamvggt(model, RetentionOptions(), dtype=torch.float32)
    assert patched_handle(model) is None
    # a stream whose length is unknown cannot resolve "keep everything"
    with pytest.raises(ValueError, match="length"):
        next(
            stream(
                model, iter(_frames(3)), retention=RetentionOptions.unbounded(), progress=False, outputs=("pose_enc",)
            )
        )
    assert patched_handle(model) is None


def test_unbounded_stream_keeps_every_frame_and_equals_unpatched_inference():
    model, frames = _model(), _frames(7)
    ref = _inference(model, frames)
    capacities = []
    got = []
    for out in stream(
        model, frames, retention=RetentionOptions.unbounded(), progress=False, outputs=("pose_enc", "depth")
    ):
        capacities.append(patched_handle(model).retention.mid_capacity)
        got.append(out)
    assert capacities == [7] * 7 and patched_handle(model) is None
    for a, b in zip(ref, got, strict=True):
        torch.testing.assert_close(b["pose_enc"], a["camera_pose"], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(b["depth"], a["depth"][..., 0], rtol=1e-5, atol=1e-5)
    # an iterator of unknown length is bounded by max_frames; stride and max_frames count as iter_frames does
    lengths = []
    for _ in stream(
        model, iter(frames), retention=RetentionOptions.unbounded(), max_frames=3, progress=False, outputs=("pose_enc",)
    ):
        lengths.append(patched_handle(model).retention.mid_capacity)
    assert lengths == [3, 3, 3]


def test_count_frames_matches_iter_frames(tmp_path):
    from PIL import Image

    from fvkv.integrations.frames import iter_frames

    for i in range(5):
        Image.fromarray(np.zeros((28, 42, 3), dtype=np.uint8)).save(tmp_path / f"{i}.png")
    (tmp_path / "notes.txt").write_text("not a frame")
    sources = [_frames(7), list(_frames(7)), tmp_path, tmp_path / "0.png"]
    for source in sources:
        for stride, max_frames in ((1, None), (2, None), (3, 2), (1, 100)):
            expected = sum(1 for _ in iter_frames(source, stride=stride, max_frames=max_frames))
            assert count_frames(source, stride=stride, max_frames=max_frames) == expected, (source, stride)
    assert count_frames(iter(_frames(3))) is None and count_frames(iter(_frames(3)), max_frames=2) == 2
    assert count_frames(tmp_path / "clip.mp4") is None


# --------------------------------------------------------------------------------------- attention hook
def test_attention_hook_sees_what_sdpa_gets_once_per_global_layer_per_frame(monkeypatch):
    import types

    import fvkv.integrations.streamvggt.patch as patch

    sdpa_calls = []

    def recording_sdpa(q, k, v, attn_mask=None):
        sdpa_calls.append((q, k, v, attn_mask))
        return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)

    monkeypatch.setattr(patch, "F", types.SimpleNamespace(scaled_dot_product_attention=recording_sdpa))
    model, frames = _model(), _frames(6)
    L = len(model.aggregator.global_blocks)
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2)
    seen, other = [], []
    hook = handle.register_attention_hook(lambda *args: seen.append(args))
    second = handle.register_attention_hook(lambda layer, *_: other.append(layer))
    assert handle.has_attention_hooks
    for run in ("inference", "stream"):  # StreamVGGT's own loop, then the adapter's frame step
        seen.clear(), sdpa_calls.clear()
        if run == "inference":
            _inference(model, frames)
            handle.end_frame()
        else:
            list(stream(model, frames, progress=False, outputs=("pose_enc",)))
        assert [args[0] for args in seen] == list(range(L)) * len(frames), run
        cache = handle.cache
        P, N = cache.cfg.num_slots, cache.cfg.tokens_per_frame
        for layer, q, k_all, v_all, mask in seen:
            # the very tensors SDPA got (the global layer's call, not a copy)
            assert any(q is a and k_all is b and v_all is c and mask is d for a, b, c, d in sdpa_calls)
            assert q.shape == (1, cache.cfg.num_heads, N, cache.cfg.head_dim)
            # k_all / v_all are the pool views of that layer
            assert k_all.shape == (1, cache.cfg.num_heads, P * N, cache.cfg.head_dim)
            assert k_all.data_ptr() == cache.k_pool[layer].data_ptr()
            assert v_all.data_ptr() == cache.v_pool[layer].data_ptr()
        masks = [args[4] for args in seen]
        assert masks[0] is not None and masks[-1] is None  # warm-up masks the empty slots; a full pool does not
    # the q the hook sees is the new frame's post-norm, post-RoPE query: the test's own computation, and
    # new_frame_qkv's (the public function diagnostics use outside the hook)
    inputs = {}

    def keep_inputs(module, args, kwargs):
        inputs["x"], inputs["pos"] = args[0], kwargs["pos"]

    layer0 = model.aggregator.global_blocks[0].attn
    pre = layer0.register_forward_pre_hook(keep_inputs, with_kwargs=True)
    seen.clear()
    _inference(model, frames[:1])
    pre.remove()
    q_test, k_test, v_test = _independent_qkv(layer0, inputs["x"], inputs["pos"])
    q, k, v = new_frame_qkv(layer0, inputs["x"], inputs["pos"])
    for got, want in ((seen[0][1], q_test), (q, q_test), (k, k_test), (v, v_test)):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    hook.remove()
    other.clear(), seen.clear()
    _inference(model, frames[:2])
    assert seen == [] and other == list(range(L)) * 2  # remove() stops that hook only
    second.remove()
    assert not handle.has_attention_hooks
    handle.end_frame()
    revert_fvkv(model)


def test_attention_hook_must_be_callable_and_dies_with_the_handle():
    model = _model()
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2)
    with pytest.raises(TypeError, match="fn"):
        handle.register_attention_hook("not a function")
    calls = []
    handle.register_attention_hook(lambda *args: calls.append(args[0]))
    revert_fvkv(model)
    _inference(model, _frames(2))  # the reverted model runs StreamVGGT's own attention: no hook call
    assert calls == []


def test_revert_undoes_the_frame_steps_rope_patch_and_restores_instance_attributes():
    model = _model()
    rope = model.aggregator.rope
    handle = apply_fvkv_to_streamvggt(model, mid_capacity=2)
    list(stream(model, _frames(3), progress=False, outputs=("pose_enc",)))
    list(stream(model, _frames(3), progress=False, outputs=("pose_enc",)))  # a second step re-patches it
    assert "forward" in vars(rope)
    marker = object()
    head = model.camera_head
    head.custom = marker
    handle.patch_method(head, "custom", lambda self: None)
    assert head.custom is not marker
    revert_fvkv(model)
    assert "forward" not in vars(rope) and head.custom is marker
