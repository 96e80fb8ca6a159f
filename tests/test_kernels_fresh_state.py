"""Issue 29 on the Triton path (interpreter on CPU, compiled on GPU): the twins of tests/test_fresh_state.py.

Finite keys near fp32's ends give unit prototypes in ``segment_mean`` and the fused ``end_frame``; keys that are
scaled copies of one direction are ties, so the Triton and torch paths keep the same (documented) frames; the
``random`` policy's draw does not depend on the lane; a reset lane whose keys were NaN restarts as a fresh stream;
``pool_attention`` ignores what empty slots hold.
"""

import sys

import torch
import torch.nn.functional as F

try:  # under pytest (tests/ is a package)
    from tests.test_kernels_harness import CaseSet
except ImportError:  # run as a script: python tests/test_kernels_fresh_state.py
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    from tests.test_kernels_harness import CaseSet
from tests.streams import SMALL_SHAPES, small_config

CASES = CaseSet(__file__)
L, H, N, D = SMALL_SHAPES


def _cfg(backend, **opts):
    return small_config(backend=backend, **opts)


def _ids(cache, layer, lane):
    return [f for f in cache.frame_ids(layer)[lane].tolist() if f >= 0]


def check_huge_keys_give_unit_prototypes(device, dtype):
    from fvkv import reference
    from fvkv.kernels.segment_mean import segment_mean, segment_mean_slots

    g = torch.Generator().manual_seed(0)
    for magnitude in (1e20, 1e30, 3e38):
        base = torch.randn(3, 1, 1, 16, generator=g) + 0.1 * torch.randn(3, 4, 5, 16, generator=g)
        keys = (base.clamp(-1, 1) * magnitude).to(dtype).to(device)
        assert torch.isfinite(keys).all()
        out = segment_mean(keys)
        ref = reference.segment_mean(keys)
        torch.testing.assert_close(out.norm(dim=-1).cpu(), torch.ones(3), rtol=1e-6, atol=0)
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
        pool = keys[None, :, :, None].expand(2, 3, 4, 2, 5, 16).contiguous()
        slots = torch.zeros(2, 3, dtype=torch.long, device=device)
        torch.testing.assert_close(segment_mean_slots(pool, slots)[0], ref, rtol=1e-5, atol=1e-6)


def check_end_frame_huge_keys(device):
    from fvkv import FrameKVCache

    caches = [FrameKVCache(_cfg(b), device=device) for b in ("torch", "triton")]
    g = torch.Generator().manual_seed(1)
    for t in range(7):
        keys = [(torch.randn(2, H, N, D, generator=g) * 1e20).to(device) for _ in range(L)]
        for cache in caches:
            for l in range(L):
                cache.update(keys[l], keys[l], l)
            cache.end_frame(None)
        for l in range(L):
            assert torch.equal(caches[0].frame_ids(l), caches[1].frame_ids(l)), (t, l)
    state = caches[1].selection_state
    norms = state.proto.norm(dim=-1)[state.slot_tier != 0].cpu()
    torch.testing.assert_close(norms, torch.ones_like(norms))


def check_scaled_copies_are_ties_on_both_paths(device):
    from fvkv import FrameKVCache

    M = 3
    caches = [FrameKVCache(_cfg(b, mid_capacity=M), device=device) for b in ("torch", "triton")]
    g = torch.Generator().manual_seed(2)
    base = [torch.randn(2, H, N, D, generator=g) for _ in range(L)]
    for t, c in enumerate(torch.empty(14).uniform_(0.3, 7.0, generator=g)):
        for cache in caches:
            for l in range(L):
                k = (base[l] * float(c)).to(device)
                cache.update(k, k, l)
            cache.end_frame(None)
        want = sorted({0, *range(1, M), t}) if t > M else list(range(t + 1))
        for cache in caches:
            for l in range(L):
                for b in range(2):
                    assert _ids(cache, l, b) == want, (cache.backend, t, l, b)


def check_random_policy_lane_independent(device):
    from fvkv import FrameKVCache

    cfg = _cfg("triton", policy="random", seed=11)
    pair, solo = FrameKVCache(cfg, device=device), FrameKVCache(cfg.replace(batch_size=1), device=device)
    g = torch.Generator().manual_seed(3)
    for t in range(20):
        for l in range(L):
            source, other = torch.randn(1, H, N, D, generator=g), torch.randn(1, H, N, D, generator=g)
            k = torch.cat([other, source]).to(device)
            pair.update(k, k, l)
            solo.update(k[1:], k[1:], l)
        pair.end_frame(None)
        solo.end_frame(None)
        for l in range(L):
            assert _ids(pair, l, 1) == _ids(solo, l, 0), (t, l)


def check_reset_lane_after_nan_is_fresh(device):
    from fvkv import FrameKVCache

    cache = FrameKVCache(_cfg("triton", check_finite="never"), device=device)
    solo = FrameKVCache(_cfg("triton", batch_size=1), device=device)
    g = torch.Generator().manual_seed(4)
    for _ in range(6):
        for l in range(L):
            k = torch.randn(2, H, N, D, generator=g)
            k[1] = float("nan")
            cache.update(k.to(device), k.to(device), l)
        cache.end_frame(None)
    cache.reset(lanes=[1])
    for t in range(8):
        for l in range(L):
            k = torch.randn(2, H, N, D, generator=g).to(device)
            k_all, v_all = cache.update(k, k + 1, l)
            s_all, w_all = solo.update(k[1:], k[1:] + 1, l)
            got = F.scaled_dot_product_attention(k, k_all, v_all, attn_mask=cache.attn_mask())[1:]
            want = F.scaled_dot_product_attention(k[1:], s_all, w_all, attn_mask=solo.attn_mask())
            assert torch.isfinite(got).all(), (t, l)
            torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-6)
        cache.end_frame(None)
        solo.end_frame(None)
        for l in range(L):
            assert _ids(cache, l, 1) == _ids(solo, l, 0), (t, l)


def check_pool_attention_ignores_empty_slots(device):
    from fvkv import ops

    g = torch.Generator().manual_seed(5)
    B, P = 2, 4
    q = torch.randn(B, H, 5, D, generator=g).to(device)
    k = torch.randn(B, H, P * N, D, generator=g).to(device)
    v = torch.randn(B, H, P * N, D, generator=g).to(device)
    valid = torch.tensor([[True, False, True, False], [False, True, True, True]], device=device)
    keep = valid.repeat_interleave(N, dim=1)[:, None, :, None]
    want = ops.pool_attention(q, k, v, valid, N, backend="torch")
    for poison in (float("nan"), float("inf")):
        got = ops.pool_attention(
            q, k.masked_fill(~keep, poison), v.masked_fill(~keep, poison), valid, N, backend="triton"
        )
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


for dtype in (torch.float32, torch.bfloat16):
    CASES.add_cpu(
        f"huge-keys-prototypes-{str(dtype)[6:]}", check_huge_keys_give_unit_prototypes, device="cpu", dtype=dtype
    )
CASES.add_cpu("end-frame-huge-keys", check_end_frame_huge_keys, device="cpu")
CASES.add_cpu("scaled-copies-ties", check_scaled_copies_are_ties_on_both_paths, device="cpu")
CASES.add_cpu("random-lane-independent", check_random_policy_lane_independent, device="cpu")
CASES.add_cpu("reset-lane-after-nan", check_reset_lane_after_nan_is_fresh, device="cpu")
CASES.add_cpu("pool-attention-empty-slots", check_pool_attention_ignores_empty_slots, device="cpu")
CASES.add_gpu(
    "huge-keys-prototypes-bfloat16", check_huge_keys_give_unit_prototypes, device="cuda", dtype=torch.bfloat16
)
CASES.add_gpu("end-frame-huge-keys", check_end_frame_huge_keys, device="cuda")
CASES.add_gpu("scaled-copies-ties", check_scaled_copies_are_ties_on_both_paths, device="cuda")
CASES.add_gpu("random-lane-independent", check_random_policy_lane_independent, device="cuda")

test_interpreter, test_gpu = CASES.pytest_tests()

if __name__ == "__main__":
    sys.exit(CASES.main())
