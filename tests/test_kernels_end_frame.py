"""The fused Triton end_frame against the torch path: the same selections and the same state, every frame.

A `FrameKVCache` stream with ``backend="triton"`` (interpreter on CPU, compiled on GPU) and one with
``backend="torch"`` get the same inputs; at every frame both must retain exactly the same frames in every
layer, and at the end every integer state tensor must be equal and the float ones (prototypes, distances)
within 1e-5 (the prototype and its distance row are summed in another order).
"""

import sys

import numpy as np
import torch

try:  # under pytest (tests/ is a package)
    from tests.test_kernels_harness import CaseSet
except ImportError:  # run as a script: python tests/test_kernels_end_frame.py
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    from tests.test_kernels_harness import CaseSet

CASES = CaseSet(__file__)


def check_stream_parity(device, L, H, N, D, M, B, frames, dtype="fp32", **opts):
    from fvkv import FrameKVCache, FrameKVConfig
    from tests.streams import random_stats

    torch_dtype = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
    cfg = FrameKVConfig(num_layers=L, num_heads=H, head_dim=D, tokens_per_frame=N, mid_capacity=M, batch_size=B,
                        dtype=torch_dtype, **opts)
    caches = [FrameKVCache(cfg.replace(backend=b), device=device) for b in ("torch", "triton")]
    assert caches[1].backend == "triton"
    rng = np.random.default_rng(0)
    gen = torch.Generator().manual_seed(0)
    for t in range(frames):
        mean = torch.randn(L, B, 1, 1, D, generator=gen)
        keys = (mean + 0.3 * torch.randn(L, B, H, N, D, generator=gen)).to(device, torch_dtype)
        stats = random_stats(rng, B)
        stats = type(stats)(*(x.to(device) for x in (stats.confidence, stats.image, stats.pose_enc)))
        for cache in caches:
            for l in range(L):
                cache.update(keys[l], keys[l], l)
            cache.end_frame(stats)
        for l in range(L):
            a, b = caches[0].frame_ids(l), caches[1].frame_ids(l)
            assert torch.equal(a, b), f"frame {t} layer {l}: torch {a.tolist()} != triton {b.tolist()}"
    sa, sb = caches[0].state_dict(), caches[1].state_dict()
    for key, value in sa.items():
        if key == "config":  # differs in `backend` only
            assert {**value, "backend": None} == {**sb[key], "backend": None}
        elif not isinstance(value, torch.Tensor):
            assert value == sb[key], key
        elif value.dtype == torch.float32:
            torch.testing.assert_close(sb[key], value, rtol=0, atol=1e-5, msg=key)
        else:
            assert torch.equal(sb[key], value), key


def check_launches(device):
    """With no anchors, end_frame is three launches: prototype partials, the selection, the step counter."""
    from torch.profiler import ProfilerActivity, profile

    from fvkv import FrameKVCache, FrameKVConfig

    cache = FrameKVCache(FrameKVConfig(num_layers=24, num_heads=16, head_dim=64, tokens_per_frame=1041,
                                       mid_capacity=24, backend="triton"), device=device)
    k = torch.randn(1, 16, 1041, 64, device=device, dtype=torch.bfloat16)
    for _ in range(30):
        for l in range(24):
            cache.update(k, k, l)
        cache.end_frame()
    for l in range(24):
        cache.update(k, k, l)
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CUDA]) as prof:
        cache.end_frame()
        torch.cuda.synchronize()
    kernels = [e for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA]
    assert len(kernels) <= 4, [e.name for e in kernels]


POLICIES = [dict(policy="kcenter"), dict(policy="kcenter", recent=2), dict(policy="fifo"),
            dict(policy="random", seed=5), dict(policy="temporal"), dict(policy="kcenter", keep_first=False),
            dict(policy="kcenter", num_anchors=2, anchor_gap=3, tau_conf=0.1, tau_novel=0.01)]
for i, opts in enumerate(POLICIES):
    name = "-".join(f"{k}={v}" for k, v in opts.items())
    CASES.add_cpu(f"parity-{name}", check_stream_parity, device="cpu", L=2, H=2, N=5, D=8, M=3, B=2,
                  frames=14 if i else 20, **opts)
CASES.add_cpu("parity-odd-shapes", check_stream_parity, device="cpu", L=3, H=1, N=37, D=48, M=4, B=1, frames=10)
for B in (1, 4):
    for M in (12, 16, 24):
        CASES.add_gpu(f"parity-streamvggt-B{B}-M{M}", check_stream_parity, device="cuda", L=24 if B == 1 else 6,
                      H=16, N=1041, D=64, M=M, B=B, frames=M + 12, dtype="bf16")
for opts in POLICIES[1:]:
    name = "-".join(f"{k}={v}" for k, v in opts.items())
    CASES.add_gpu(f"parity-{name}", check_stream_parity, device="cuda", L=24, H=16, N=1041, D=64, M=12, B=1,
                  frames=30, dtype="bf16", **opts)
CASES.add_gpu("three-launches", check_launches, device="cuda")

test_interpreter, test_gpu = CASES.pytest_tests()

if __name__ == "__main__":
    sys.exit(CASES.main())
