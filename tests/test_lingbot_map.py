"""The adapter against LingBot-Map's own code (tiny configuration, random weights, fp32, CPU).

LingBot-Map is imported from an installed ``lingbot_map`` package or from ``.third_party/lingbot-map`` (a
checkout of github.com/Robbyant/lingbot-map, git-ignored); the tests skip with the reason when neither is
there, or when a package LingBot-Map needs is not installed (``huggingface_hub``, ``einops``, ``safetensors``);
a present checkout that does not import fails (``tests._host.import_lingbot``).
"""

from __future__ import annotations

import pytest
import torch

from fvkv.cache import FrameKVCache
from fvkv.integrations.lingbot_map import apply_fvkv_to_lingbot_map, revert_fvkv, stream
from tests._host import import_lingbot


def _import_lingbot():
    """LingBot-Map's classes; skips when it is absent, fails when a present checkout does not import (tests._host)."""
    return import_lingbot()


GCTStream, DPTHead, WanRotaryPosEmbed = _import_lingbot()

SCALE = 2
FRAMES = 9
KEYS = ("pose_enc", "depth", "depth_conf")


def _model(window: int, *, rope3d: bool = False, camera_only: bool = False):
    """GCTStream at a tiny size: conv patch embed, embed 128 (16 heads of 8), small DPT head, SDPA blocks."""
    torch.manual_seed(0)
    m = GCTStream(
        img_size=56,
        patch_size=14,
        embed_dim=128,
        patch_embed="conv",
        kv_cache_sliding_window=window,
        kv_cache_scale_frames=SCALE,
        kv_cache_camera_only=camera_only,
        use_sdpa=True,
        camera_num_iterations=2,
        use_gradient_checkpoint=False,
    )
    m.depth_head = DPTHead(
        dim_in=256, patch_size=14, output_dim=2, activation="exp", conf_activation="expp1",
        features=16, out_channels=[8, 16, 32, 32],
    )  # fmt: skip
    if rope3d:
        # Its aggregator hard-codes a head dim of 64 for the 3-D RoPE; configure LingBot-Map's own module for 8.
        m.aggregator.enable_3d_rope = True
        m.aggregator.rope3d = WanRotaryPosEmbed(
            attention_head_dim=8, patch_size=(1, 14, 14), max_seq_len=64, fhw_dim=[4, 2, 2]
        )
    return m.eval()


@pytest.fixture(scope="module")
def images():
    torch.manual_seed(1)
    return torch.rand(FRAMES, 3, 28, 42)


def _run(model, images):
    with torch.no_grad():
        return model.inference_streaming(images, num_scale_frames=SCALE)


def _assert_close(out, ref, atol=1e-5):
    for key in KEYS:
        torch.testing.assert_close(out[key], ref[key], atol=atol, rtol=0, msg=lambda m, k=key: f"{k}: {m}")


@pytest.mark.parametrize("rope3d", [False, True], ids=["rope2d", "rope3d"])
def test_capacity_covers_stream_equals_sdpa_path(images, rope3d):
    model = _model(window=FRAMES + 4, rope3d=rope3d)  # LingBot-Map evicts nothing either
    ref = _run(model, images)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=FRAMES, policy="kcenter")
    out = _run(model, images)
    _assert_close(out, ref)
    # the same retained set: every streamed frame, nothing moved to the special ring
    handle.end_frame()
    assert handle.cache.frame_ids(0).tolist() == [list(range(FRAMES - SCALE))]
    assert handle.tiers.fixed_count == SCALE and handle.tiers.ring_count == 0
    revert_fvkv(model)


@pytest.mark.parametrize(
    "rope3d,camera_only", [(False, False), (True, False), (False, True)], ids=["rope2d", "rope3d", "camera_only"]
)
def test_fifo_at_window_size_equals_its_windowed_cache(images, rope3d, camera_only):
    window = 3
    model = _model(window=window, rope3d=rope3d, camera_only=camera_only)
    ref = _run(model, images)
    lingbot_special = model.aggregator.kv_cache["k_0_special"]
    assert lingbot_special is not None and lingbot_special.shape[2] > 0  # its window did evict
    # LingBot-Map's camera head keeps every frame whatever its window: compare with its own ("host")
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=window - 1, keep_first=False, policy="fifo", camera="host")
    out = _run(model, images)
    _assert_close(out, ref)
    # LingBot-Map evicts before attending, fvkv at end_frame: closing the last frame evicts one more
    evicted = FRAMES - SCALE - window
    assert handle.tiers.ring_count == evicted == lingbot_special.shape[2]
    handle.end_frame()
    assert handle.cache.frame_ids(0).tolist() == [list(range(evicted + 1, FRAMES - SCALE))]
    assert handle.tiers.ring_count == evicted + 1
    revert_fvkv(model)


def test_special_ring_is_bounded_and_keeps_the_newest(images):
    model = _model(window=2)
    _run(model, images)
    ref_model_specials = model.aggregator.kv_cache["k_0_special"]  # [B, H, evicted, n_special, D]
    ring = 2
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=1, policy="fifo", special_capacity=ring, camera="host")
    _run(model, images)
    tiers = handle.tiers  # the last frame is still open: as many evictions as LingBot-Map made
    evicted = ref_model_specials.shape[2]
    assert tiers.ring_count == evicted > ring
    # layer 0's keys depend on the frame alone, so its ring must hold LingBot-Map's newest `ring` entries
    B, H, _, n, D = ref_model_specials.shape
    got = tiers.ring_k[0].view(B, H, ring, n, D)
    order = [(evicted - ring + i) % ring for i in range(ring)]  # ring slot of each of the newest, oldest first
    torch.testing.assert_close(got[:, :, order], ref_model_specials[:, :, -ring:], atol=1e-6, rtol=0)
    assert tiers.T == ring * n + SCALE * handle.cache.cfg.tokens_per_frame + handle.cache.cfg.num_slots * (
        handle.cache.cfg.tokens_per_frame
    )
    revert_fvkv(model)


def test_revert_is_bit_identical(images):
    model = _model(window=3, rope3d=True)
    ref = _run(model, images)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    instance_attrs = {id(m): set(vars(m)) for m in model.modules()}
    apply_fvkv_to_lingbot_map(model, mid_capacity=2, policy="kcenter", special_capacity=1)
    _run(model, images)
    revert_fvkv(model)
    assert {id(m): set(vars(m)) for m in model.modules()} == instance_attrs
    after = model.state_dict()
    assert after.keys() == state.keys() and all(torch.equal(after[k], state[k]) for k in state)
    out = _run(model, images)
    for key in KEYS:
        assert torch.equal(out[key], ref[key]), key


def test_bad_options_raise_and_leave_the_model_unpatched():
    model = _model(window=3)
    forwards = [vars(b).get("forward") for b in model.aggregator.global_blocks]
    with pytest.raises(ValueError, match="special_tokens"):
        apply_fvkv_to_lingbot_map(model, special_tokens="some")
    with pytest.raises(ValueError, match="scale_frames"):
        apply_fvkv_to_lingbot_map(model, scale_frames=-1)
    with pytest.raises(TypeError, match="special_capacity"):
        apply_fvkv_to_lingbot_map(model, special_capacity=1.5)
    with pytest.raises(ValueError, match="mid_capacity"):
        apply_fvkv_to_lingbot_map(model, mid_capacity=0)
    with pytest.raises(ValueError, match="num_heads"):
        apply_fvkv_to_lingbot_map(model, num_heads=4)
    with pytest.raises(TypeError, match="windw"):
        apply_fvkv_to_lingbot_map(model, windw=3)
    with pytest.raises(ValueError, match="token_diversity"):
        apply_fvkv_to_lingbot_map(model, policy="token_diversity")
    model.train()
    with pytest.raises(ValueError, match="eval"):
        apply_fvkv_to_lingbot_map(model)
    model.eval()
    assert [vars(b).get("forward") for b in model.aggregator.global_blocks] == forwards
    assert not hasattr(model, "_fvkv_lingbot_handle")


def test_default_budget_is_its_window_and_reapply_rules():
    model = _model(window=5)
    handle = apply_fvkv_to_lingbot_map(model)
    assert handle.retention.mid_capacity == 4 and not handle.retention.keep_first
    assert handle.options.scale_frames == SCALE and handle.options.special_tokens == "all"
    assert apply_fvkv_to_lingbot_map(model) is handle
    with pytest.raises(ValueError, match="revert_fvkv"):
        apply_fvkv_to_lingbot_map(model, mid_capacity=7)
    revert_fvkv(model)


def test_stream_yields_each_frame_like_inference_streaming(images):
    model = _model(window=3)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2, policy="kcenter")
    ref = _run(model, images)
    results = list(stream(model, images, progress=False))
    assert [r["frame"] for r in results] == list(range(FRAMES))
    assert len({r["cache_bytes"] for r in results[SCALE:]}) == 1  # constant memory once streaming
    for key in KEYS:
        got = torch.stack([r[key] for r in results], dim=1)
        torch.testing.assert_close(got, ref[key][..., 0] if key == "depth" else ref[key], atol=1e-5, rtol=0)
    assert handle.stored == FRAMES
    revert_fvkv(model)


def test_stream_patches_and_reverts_and_keyframes_skip_storage(images):
    model = _model(window=3)
    gen = stream(model, images, progress=False, keyframe_interval=2, mid_capacity=2)
    first = next(gen)
    assert first["frame"] == 0
    handle = model._fvkv_lingbot_handle
    rest = list(gen)
    assert len(rest) == FRAMES - 1
    # frames 2..8 stream; keyframes at 2, 4, 6, 8: two scale frames + four stored
    assert handle.stored == SCALE + 4
    assert not hasattr(model, "_fvkv_lingbot_handle")  # reverted when the generator finished
    with pytest.raises(ValueError, match="CUDA device"):
        next(stream(model, images, progress=False, cuda_graph=True))
    with pytest.raises(ValueError, match="keyframe_interval"):
        next(stream(model, images, progress=False, keyframe_interval=0))
    with pytest.raises(ValueError, match="dtype must be None or one of"):
        next(stream(model, images, progress=False, dtype=torch.int32))
    assert not hasattr(model, "_fvkv_lingbot_handle")


def test_one_model_takes_one_adapter():
    from fvkv.integrations import streamvggt

    model = _model(window=3)
    with pytest.raises(ValueError, match="LingBot-Map's scale_token and kv_cache"):
        streamvggt.apply_fvkv_to_streamvggt(model, mid_capacity=2)
    assert not hasattr(model, "_fvkv_handle")
    model._fvkv_handle = object()  # as if the StreamVGGT adapter had patched it
    with pytest.raises(ValueError, match="patched by fvkv's StreamVGGT adapter"):
        apply_fvkv_to_lingbot_map(model, mid_capacity=2)
    assert not hasattr(model, "_fvkv_lingbot_handle")


def test_a_frame_of_another_size_is_refused_not_a_new_memory(images):
    model = _model(window=3)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2)
    other = torch.rand(3, images.shape[-2] + 14, images.shape[-1])
    for cut in (1, SCALE + 2):  # inside the scale phase and while streaming
        frames = [*images[:cut], other, *images[cut:]]
        with pytest.raises(ValueError, match=rf"frame {cut} has shape \[3, {other.shape[1]}, .* one size"):
            list(stream(model, frames, progress=False))
    assert model._fvkv_lingbot_handle is handle  # a model the caller patched stays patched
    revert_fvkv(model)


def test_the_patched_per_frame_loop_refuses_a_frame_of_another_size(images):
    model = _model(window=3)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2)
    other = torch.rand(1, 1, 3, images.shape[-2] + 14, images.shape[-1])
    model.clean_kv_cache()
    with torch.no_grad():
        model.forward(images[None, :SCALE], num_frame_for_scale=SCALE, num_frame_per_block=SCALE, causal_inference=True)
        model.forward(
            images[None, SCALE : SCALE + 1], num_frame_for_scale=SCALE, num_frame_per_block=1, causal_inference=True
        )
        handle.end_frame()  # what the next call does first: the frame before is complete
        stored, cache = handle.stored, handle.cache
        with pytest.raises(ValueError, match=r"a frame of \d+ tokens after frames of \d+ .*another size"):
            model.forward(other, num_frame_for_scale=SCALE, num_frame_per_block=1, causal_inference=True)
        assert handle.cache is cache and handle.stored == stored  # no new memory was started
        model.clean_kv_cache()  # a new stream may have the other size
        model.forward(
            other.expand(1, SCALE, -1, -1, -1),
            num_frame_for_scale=SCALE,
            num_frame_per_block=SCALE,
            causal_inference=True,
        )
    revert_fvkv(model)


def test_stream_feeds_the_anchor_tier(images):
    model = _model(window=3)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2, num_anchors=2, anchor_gap=1, tau_conf=0.0, tau_novel=0.0)
    results = list(stream(model, images, progress=False))
    assert len(results) == FRAMES and all(torch.isfinite(r["pose_enc"]).all() for r in results)
    assert len({r["cache_bytes"] for r in results[SCALE:]}) == 1
    anchors = handle.cache.tiers(0)["anchors"][0]
    assert len(anchors) == 2  # statistics reached the tier: promoted frames fill it
    revert_fvkv(model)


def test_frames_the_anchor_tier_drops_before_the_pool_fills_reach_the_ring(images, monkeypatch):
    # Every frame is promoted (tau 0, gap 1), so the anchor FIFO drops one frame per frame while the pool never
    # fills: the host cannot count those drops without a read-back, but their special tokens must reach the ring.
    model = _model(window=3)
    ring = 2
    handle = apply_fvkv_to_lingbot_map(
        model, mid_capacity=2, num_anchors=2, anchor_gap=1, tau_conf=0.0, tau_novel=0.0, special_capacity=ring
    )
    specials, dropped = {}, []
    close = FrameKVCache.end_frame

    def end_frame(cache, stats=None):  # note the layer-0 special keys of each frame and which frames leave
        frame = int(cache.selection_state.step[0])
        specials[frame] = cache.k_pool[0][0, :, int(cache.write_slots(0)[0])].clone()
        kept = set(cache.frame_ids(0)[0].tolist()) | {frame}
        close(cache, stats)
        dropped.extend(sorted(kept - set(cache.frame_ids(0)[0].tolist())))

    monkeypatch.setattr(FrameKVCache, "end_frame", end_frame)
    list(stream(model, images, progress=False))
    handle.end_frame()
    tiers, n = handle.tiers, handle.tiers.n_special
    assert not handle.cache.is_full and len(dropped) > ring and tiers.ring_count == 0
    assert bool(tiers._ring_valid.all())  # every layer's ring filled, the host's count notwithstanding
    H, D = tiers.ring_k.shape[2], tiers.ring_k.shape[4]
    got = tiers.ring_k[0, 0].view(H, ring, n, D)
    newest = dropped[-ring:]
    order = [(len(dropped) - ring + i) % ring for i in range(ring)]  # ring entry of each, oldest first
    for entry, frame in zip(order, newest):
        torch.testing.assert_close(got[:, entry], specials[frame][:, :n], atol=0, rtol=0)
    revert_fvkv(model)


def test_a_stream_past_the_rope_table_raises_naming_max_frame_num(images):
    model = _model(window=3, rope3d=True)
    model.aggregator.rope3d.max_seq_len = 5  # as if built with max_frame_num=5 (its table is only sliced less)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2)
    results = stream(model, images, progress=False)
    assert len([next(results) for _ in range(5)]) == 5
    with pytest.raises(ValueError, match="max_frame_num"):
        next(results)
    assert handle.stored == 5  # the frame that raised was neither attended nor stored
    revert_fvkv(model)


def test_bounded_camera_follows_the_retained_frames(images):
    model = _model(window=3)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2, policy="fifo")
    sizes = []
    model.clean_kv_cache()
    with torch.no_grad():
        model.forward(images[None, :SCALE], num_frame_for_scale=SCALE, num_frame_per_block=SCALE, causal_inference=True)
        for i in range(SCALE, FRAMES):
            model.forward(
                images[None, i : i + 1], num_frame_for_scale=SCALE, num_frame_per_block=1, causal_inference=True
            )
            sizes.append(handle.nbytes())
            # the camera head saw the scale frames, the frames the last global layer retains, and this frame
            retained = min(i - SCALE, 2) + 1
            assert int(handle.camera.mask.sum()) == SCALE + retained
    assert len(set(sizes)) == 1
    assert all(d[f"k_{j}"] is None for d in model.camera_head.kv_cache for j in range(4))  # its own cache unused
    with pytest.raises(ValueError, match="camera"):
        apply_fvkv_to_lingbot_map(_model(window=3), camera="all")
    revert_fvkv(model)


def test_split_attention_path_equals_the_copy_path(images):
    model = _model(window=2)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=1, policy="kcenter", special_capacity=2)
    split = _run(model, images)  # the ring fills after two evictions: later frames take the split path
    assert handle.tiers.split_attention and handle.tiers.ring_count > 2
    handle.tiers.split_attention = False
    _assert_close(_run(model, images), split)
    revert_fvkv(model)


@pytest.mark.parametrize("rope3d", [False, True], ids=["rope2d", "rope3d"])
def test_a_resumed_stream_equals_the_uninterrupted_one_bit_for_bit(images, rope3d):
    # LingBot-Map's own classes, camera head (bounded) and 3-D RoPE positions included: the handle's state taken
    # after frame 5 and loaded into a fresh model's stream goes on exactly (tests/test_lingbot_map_resume.py is the
    # stand-in sibling).
    import io

    options = dict(
        mid_capacity=2, policy="kcenter", special_capacity=2, num_anchors=1, anchor_gap=2, tau_conf=0.0, tau_novel=0.0
    )
    whole = list(stream(_model(window=3, rope3d=rope3d), images, progress=False, keyframe_interval=2, **options))
    model = _model(window=3, rope3d=rope3d)
    handle = apply_fvkv_to_lingbot_map(model, **options)
    buffer = io.BytesIO()
    for r in stream(model, images, progress=False, keyframe_interval=2):
        if r["frame"] == 5:
            torch.save(handle.state_dict(), buffer)
            break
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    assert state["frames"] == 6 and state["host"]["frame_idx"] == 6
    fresh = _model(window=3, rope3d=rope3d)
    rest = list(stream(fresh, images, progress=False, keyframe_interval=2, resume=state, **options))
    assert [r["frame"] for r in rest] == list(range(6, FRAMES))
    for got, want in zip(rest, whole[6:], strict=True):
        for key in KEYS:
            assert torch.equal(got[key], want[key]), key
    with pytest.raises(ValueError, match="inside the scale phase"):
        next(stream(_model(window=3), images, progress=False, resume={**state, "frames": 1}, **options))
