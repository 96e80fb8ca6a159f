"""The LingBot-Map adapter's own logic on a stand-in with LingBot-Map's attribute layout (no LingBot-Map needed).

The stand-in's unpatched global blocks implement the host's SDPA cache protocol as ``docs/lingbot-map.md``
states it (scale frames kept, a FIFO window evicted before attention, the special tokens of evicted frames
kept and prepended, non-keyframes attended but not stored), written here from that description, so the
patched model can be compared with it exactly as ``tests/test_lingbot_map.py`` compares with LingBot-Map.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from fvkv.integrations.lingbot_map import apply_fvkv_to_lingbot_map, revert_fvkv, stream
from fvkv.integrations.lingbot_map.tiers import SideTiers

C, HEADS, REG, PATCHES, LAYERS = 32, 4, 1, 5, 3
SPECIAL = REG + 2  # camera, registers, scale token
N = SPECIAL + PATCHES


class _Attn(nn.Module):
    def __init__(self, scale, window, camera_only, cross_special):
        super().__init__()
        self.num_heads, self.head_dim = HEADS, C // HEADS
        self.qkv, self.proj, self.proj_drop = nn.Linear(C, 3 * C), nn.Linear(C, C), nn.Identity()
        self.q_norm, self.k_norm, self.rope = nn.LayerNorm(self.head_dim), nn.LayerNorm(self.head_dim), None
        self.kv_cache_scale_frames, self.kv_cache_sliding_window = scale, window
        self.kv_cache_camera_only, self.kv_cache_cross_frame_special = camera_only, cross_special


class _Block(nn.Module):
    def __init__(self, attn):
        super().__init__()
        self.norm1, self.norm2, self.attn = nn.LayerNorm(C), nn.LayerNorm(C), attn
        self.mlp, self.ls1, self.ls2 = nn.Linear(C, C), nn.Identity(), nn.Identity()

    def forward(
        self,
        x,
        pos=None,
        num_patches=None,
        num_special=None,
        num_frames=None,
        enable_3d_rope=False,
        kv_cache=None,
        global_idx=0,
        num_frame_per_block=1,
        num_frame_for_scale=-1,
        num_register_tokens=REG,
    ):
        a, (B, T, _), S = self.attn, x.shape, num_frames
        q, k, v = a.qkv(self.norm1(x)).reshape(B, T, 3, HEADS, a.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = a.q_norm(q), a.k_norm(k)
        kf, vf = k.view(B, HEADS, S, T // S, a.head_dim), v.view(B, HEADS, S, T // S, a.head_dim)
        name, sp = f"k_{global_idx}", f"s_{global_idx}"
        old = kv_cache.get(name)
        cached_k = kf if old is None else torch.cat([old[0], kf], dim=2)
        cached_v = vf if old is None else torch.cat([old[1], vf], dim=2)
        if not kv_cache.get("_skip_append", False):
            F_, W = a.kv_cache_scale_frames, a.kv_cache_sliding_window
            n = cached_k.shape[2]
            if n > F_ + W:  # evict frames F_ .. n-W before attending; keep their special tokens
                keep = 1 if a.kv_cache_camera_only else SPECIAL
                if a.kv_cache_cross_frame_special:
                    ek, ev = cached_k[:, :, F_ : n - W, :keep], cached_v[:, :, F_ : n - W, :keep]
                    prev = kv_cache.get(sp)
                    kv_cache[sp] = (
                        (ek, ev) if prev is None else (torch.cat([prev[0], ek], 2), torch.cat([prev[1], ev], 2))
                    )
                cached_k = torch.cat([cached_k[:, :, :F_], cached_k[:, :, n - W :]], dim=2)
                cached_v = torch.cat([cached_v[:, :, :F_], cached_v[:, :, n - W :]], dim=2)
            kv_cache[name] = (cached_k, cached_v)
        keys, values = cached_k.flatten(2, 3), cached_v.flatten(2, 3)
        if kv_cache.get(sp) is not None:
            keys = torch.cat([kv_cache[sp][0].flatten(2, 3), keys], dim=2)
            values = torch.cat([kv_cache[sp][1].flatten(2, 3), values], dim=2)
        out = F.scaled_dot_product_attention(q, keys, values).transpose(1, 2).reshape(B, T, C)
        x = x + self.ls1(a.proj(out))
        return x + self.ls2(self.mlp(self.norm2(x)))


class _Aggregator(nn.Module):
    def __init__(self, scale, window, camera_only, cross_special):
        super().__init__()
        self.global_blocks = nn.ModuleList(
            [_Block(_Attn(scale, window, camera_only, cross_special)) for _ in range(LAYERS)]
        )
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, C))
        self.register_token = nn.Parameter(torch.randn(1, 2, REG, C))
        self.scale_token = nn.Parameter(torch.randn(1, 2, 1, C))
        self.num_register_tokens, self.num_special_tokens, self.patch_start_idx = REG, SPECIAL, SPECIAL
        self.num_frame_for_scale, self.kv_cache_sliding_window, self.kv_cache_scale_frames = scale, window, scale
        self.kv_cache = {}

    def clean_kv_cache(self):
        self.kv_cache = {}

    def _prepare_special_tokens(self, B, S_local, S_global, C_, num_frame_for_scale=None):
        cached = self.kv_cache["k_0"][0].shape[2] if self.kv_cache.get("k_0") is not None else 0
        scale = self.num_frame_for_scale if num_frame_for_scale is None else num_frame_for_scale
        rows = []
        for t in range(cached, cached + S_global):
            cam = 0 if t == 0 else 1
            rows.append(
                torch.cat(
                    [self.camera_token[0, cam], self.register_token[0, cam], self.scale_token[0, 0 if t < scale else 1]]
                )
            )
        return torch.stack(rows)[None].expand(B, -1, -1, -1).reshape(B * S_global, SPECIAL, C_)

    def forward(self, patches, num_frame_for_scale=None, num_frame_per_block=1):
        B, S = patches.shape[:2]
        x = torch.cat([self._prepare_special_tokens(B, S, S, C, num_frame_for_scale), patches.flatten(0, 1)], dim=1)
        x = x.reshape(B, S * N, C)
        for i, block in enumerate(self.global_blocks):
            x = block(x, num_frames=S, kv_cache=self.kv_cache, global_idx=i, num_frame_per_block=S)
        return x.view(B, S, N, C)


class _Model(nn.Module):
    """GCTStream's layout where the adapter reads it; ``forward`` takes patch tokens [B, S, PATCHES, C]."""

    def __init__(self, scale=2, window=3, camera_only=False, cross_special=True):
        super().__init__()
        torch.manual_seed(0)
        self.aggregator = _Aggregator(scale, window, camera_only, cross_special)

    def clean_kv_cache(self):
        self.aggregator.clean_kv_cache()

    def _set_skip_append(self, skip):
        self.aggregator.kv_cache["_skip_append"] = skip

    def forward(self, patches, num_frame_for_scale=None, num_frame_per_block=1, causal_inference=True):
        return self.aggregator(patches, num_frame_for_scale, num_frame_per_block)


def _run(model, patches, scale=2, keyframe_interval=1):
    """LingBot-Map's streaming loop: the scale frames at once, then one frame at a time."""
    model.clean_kv_cache()
    with torch.no_grad():
        outs = [model(patches[:, :scale], scale, scale)]
        for i in range(scale, patches.shape[1]):
            skip = (i - scale) % keyframe_interval != 0
            model._set_skip_append(skip)
            outs.append(model(patches[:, i : i + 1], scale, 1))
            model._set_skip_append(False)
    return torch.cat(outs, dim=1)


@pytest.fixture
def patches():
    torch.manual_seed(1)
    return torch.randn(1, 10, PATCHES, C)


def test_capacity_covers_stream_equals_host(patches):
    model = _Model(window=20).eval()
    ref = _run(model, patches)
    apply_fvkv_to_lingbot_map(model, mid_capacity=10, policy="kcenter")
    torch.testing.assert_close(_run(model, patches), ref, atol=1e-5, rtol=0)
    revert_fvkv(model)


@pytest.mark.parametrize("camera_only,cross_special", [(False, True), (True, True), (False, False)])
def test_fifo_at_window_equals_host_window(patches, camera_only, cross_special):
    model = _Model(window=3, camera_only=camera_only, cross_special=cross_special).eval()
    ref = _run(model, patches)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=2, policy="fifo")
    torch.testing.assert_close(_run(model, patches), ref, atol=1e-5, rtol=0)
    assert handle.options.special_tokens == ("none" if not cross_special else "camera" if camera_only else "all")
    revert_fvkv(model)


def test_keyframes_are_attended_not_stored(patches):
    # Without evictions: the host evicts when the next keyframe is appended, so a non-keyframe after a full
    # window sees one stored frame more there than in fvkv's pool (docs/lingbot-map.md).
    model = _Model(window=8).eval()
    ref = _run(model, patches, keyframe_interval=3)
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=7, policy="fifo")
    torch.testing.assert_close(_run(model, patches, keyframe_interval=3), ref, atol=1e-5, rtol=0)
    handle.end_frame()
    assert handle.stored == 2 + 3  # keyframes 2, 5, 8 after the two scale frames
    revert_fvkv(model)


def test_ring_overflow_keeps_shapes_and_memory_constant(patches):
    model = _Model(window=1).eval()
    handle = apply_fvkv_to_lingbot_map(model, mid_capacity=1, policy="kcenter", special_capacity=2)
    seen = []
    model.clean_kv_cache()
    with torch.no_grad():
        model(patches[:, :2], 2, 2)
        for i in range(2, patches.shape[1]):
            model(patches[:, i : i + 1], 2, 1)
            seen.append((handle.nbytes(), handle.tiers.T))
    assert len(set(seen)) == 1
    handle.end_frame()
    assert handle.tiers.ring_count == patches.shape[1] - 2 - 1  # every streamed frame but the retained one
    revert_fvkv(model)


def test_revert_is_bit_identical(patches):
    model = _Model().eval()
    ref = _run(model, patches)
    attrs = {id(m): dict(vars(m)) for m in model.modules()}
    apply_fvkv_to_lingbot_map(model, mid_capacity=2)
    _run(model, patches)
    revert_fvkv(model)
    for m in model.modules():
        assert set(vars(m)) == set(attrs[id(m)])
        for name in ("forward", "_prepare_special_tokens", "clean_kv_cache"):
            assert vars(m).get(name) is attrs[id(m)].get(name)
    assert torch.equal(_run(model, patches), ref)
    revert_fvkv(model)  # a no-op when unpatched


def test_layout_errors_name_what_is_missing():
    with pytest.raises(ValueError, match="model.aggregator is missing"):
        apply_fvkv_to_lingbot_map(nn.Linear(2, 2))
    model = _Model().eval()
    del model.aggregator.global_blocks[0].attn.qkv
    with pytest.raises(ValueError, match="'qkv'"):
        apply_fvkv_to_lingbot_map(model)
    model = _Model().eval()
    model.aggregator.global_blocks = nn.ModuleList()
    with pytest.raises(ValueError, match="global_blocks is empty"):
        apply_fvkv_to_lingbot_map(model)


def test_bad_options_raise_naming_the_argument():
    model = _Model().eval()
    for kwargs, err, name in [
        (dict(special_tokens="few"), ValueError, "special_tokens"),
        (dict(scale_frames=-2), ValueError, "scale_frames"),
        (dict(special_capacity=-1), ValueError, "special_capacity"),
        (dict(recent=5, mid_capacity=2), ValueError, "recent"),
        (dict(tokens_per_frame=8), ValueError, "tokens_per_frame"),
        (dict(nonsense=1), TypeError, "nonsense"),
    ]:
        with pytest.raises(err, match=name):
            apply_fvkv_to_lingbot_map(model, **kwargs)
    from fvkv.options import RetentionOptions

    with pytest.raises(ValueError, match="unbounded"):
        apply_fvkv_to_lingbot_map(model, RetentionOptions.unbounded())
    with pytest.raises(TypeError, match="retention"):
        apply_fvkv_to_lingbot_map(model, {"mid_capacity": 2})
    assert not hasattr(model, "_fvkv_lingbot_handle")
    assert "forward" not in vars(model.aggregator.global_blocks[0])


def test_a_second_scale_phase_needs_a_new_stream(patches):
    model = _Model().eval()
    apply_fvkv_to_lingbot_map(model, mid_capacity=2)
    _run(model, patches[:, :4])
    with torch.no_grad(), pytest.raises(RuntimeError, match="clean_kv_cache"):
        model(patches[:, :2], 2, 2)
    revert_fvkv(model)


def test_stream_rejects_bad_arguments():
    model = _Model().eval()
    with pytest.raises(ValueError, match="outputs"):
        next(stream(model, torch.rand(3, 3, 28, 28), outputs=("depth", "normals"), progress=False))
    with pytest.raises(ValueError, match="CUDA device"):
        next(stream(model, torch.rand(3, 3, 28, 28), cuda_graph=True, progress=False))
    assert not hasattr(model, "_fvkv_lingbot_handle")


def test_side_tiers_masks_and_ring_wrap():
    L, B, H, D, P = 2, 1, 2, 4, 3
    tiers = SideTiers(L, B, H, N, D, 1, slice(0, 1), 2, P, torch.float32, torch.device("cpu"))
    assert tiers.T == 2 * 1 + 1 * N + P * N
    q = torch.randn(B, H, N, D)
    k = torch.randn(B, H, N, D)
    tiers.write_fixed(0, 0, k, k)
    out = tiers.attend(q, 0, None, None, None, current_fixed=1)  # a scale frame alone: only itself
    torch.testing.assert_close(out, F.scaled_dot_product_attention(q, k, k))
    tiers.fixed_count = 1
    pool = torch.randn(B, H, P * N, D)
    mask = tiers._mask_for(None, 0, 0)
    assert mask is not None and not mask[..., :2].any() and mask[..., 2:].all()  # ring still empty
    tiers.ring_count = 3  # wrapped: both ring entries valid
    assert tiers._mask_for(None, 0, 0) is None  # everything valid: SDPA runs without a mask
    out = tiers.attend(q, 0, pool, pool, None)
    keys = torch.cat([tiers.ring_k[0], tiers.fixed_k[0], pool], dim=2)
    torch.testing.assert_close(out, F.scaled_dot_product_attention(q, keys, torch.cat([tiers.ring_v[0], k, pool], 2)))
    with pytest.raises(RuntimeError, match="fixed tier overflow"):
        tiers.write_fixed(1, 1, k, k)


def test_stream_resolves_unbounded_retention_and_keeps_lingbot_options():
    from fvkv.integrations.lingbot_map.streaming import _patch_for_stream
    from fvkv.options import RetentionOptions

    model = _Model().eval()
    frames = torch.rand(7, 3, 28, 28)
    handle, here = _patch_for_stream(
        model, RetentionOptions.unbounded(), {"special_capacity": 3, "camera": "host"}, frames, 1, None
    )
    assert here and handle.retention.mid_capacity == 7
    assert handle.options.special_capacity == 3 and handle.options.camera == "host"
    revert_fvkv(model)
    with pytest.raises(ValueError, match="length of frames is unknown"):
        _patch_for_stream(model, RetentionOptions.unbounded(), {}, iter([frames[0]]), 1, None)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_split_attention_equals_one_sdpa_over_the_concatenation(dtype):
    from fvkv.integrations.lingbot_map.tiers import split_attention

    torch.manual_seed(3)
    q = torch.randn(2, 3, 7, 8)
    segments = [(torch.randn(2, 3, t, 8, dtype=dtype), torch.randn(2, 3, t, 8, dtype=dtype)) for t in (5, 40)]
    keys, values = (torch.cat([s[i] for s in segments], dim=2) for i in (0, 1))
    want = F.scaled_dot_product_attention(q.to(dtype).float(), keys.float(), values.float())
    got = split_attention(q, *segments)
    assert got.dtype == dtype
    torch.testing.assert_close(got.float(), want, atol=1e-5 if dtype == torch.float32 else 2e-2, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_split_attention_with_a_pool_segment_equals_one_masked_sdpa(dtype):
    # The last segment as a frame pool (slots of N = 5 tokens, slot 1 empty and poisoned): the pool-attention op
    # with its log-sum-exp (the torch reference here, the Triton kernel on CUDA) merged with flash's.
    from fvkv.integrations.lingbot_map.tiers import split_attention

    torch.manual_seed(6)
    q = torch.randn(2, 3, 7, 8)
    side = (torch.randn(2, 3, 6, 8, dtype=dtype), torch.randn(2, 3, 6, 8, dtype=dtype))
    pool_k, pool_v = (torch.randn(2, 3, 4 * 5, 8, dtype=dtype) for _ in range(2))
    valid = torch.tensor([[True, False, True, True], [True, True, True, False]])
    pool_k.view(2, 3, 4, 5, 8).transpose(1, 2)[~valid] = float("nan")
    keys, values = torch.cat([side[0], pool_k], dim=2), torch.cat([side[1], pool_v], dim=2)
    keep = torch.cat([torch.ones(2, 6, dtype=torch.bool), valid.repeat_interleave(5, dim=1)], dim=1)
    keys, values = (torch.where(keep[:, None, :, None], t, 0.0).float() for t in (keys, values))
    want = F.scaled_dot_product_attention(q.to(dtype).float(), keys, values, attn_mask=keep[:, None, None, :])
    got = split_attention(q, side, (pool_k, pool_v), pool=(5, valid))
    assert got.dtype == dtype and torch.isfinite(got).all()
    torch.testing.assert_close(got.float(), want, atol=1e-5 if dtype == torch.float32 else 2e-2, rtol=0)


def test_side_tiers_split_and_copy_paths_agree():
    L, B, H, D, P = 1, 2, 2, 4, 3
    torch.manual_seed(4)
    made = [
        SideTiers(L, B, H, N, D, 2, slice(0, 2), 3, P, torch.float32, torch.device("cpu"), split_attention=s)
        for s in (True, False)
    ]
    for tiers in made:
        torch.manual_seed(5)
        tiers.side_k.normal_(), tiers.side_v.normal_()
        tiers.fixed_count, tiers.ring_count = 2, 3
    q, pool_k, pool_v = (torch.randn(B, H, n, D) for n in (N, P * N, P * N))
    split, copy = (t.attend(q, 0, pool_k, pool_v, None) for t in made)
    assert made[0].split_attention and not made[1].split_attention
    torch.testing.assert_close(split, copy, atol=1e-5, rtol=0)
