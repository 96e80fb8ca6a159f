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

from fvkv.policies import FRAME, policy_class, policy_names  # noqa: E402 (after the path set-up)

CASES = CaseSet(__file__)


def check_stream_parity(device, L, H, N, D, M, B, frames, dtype="fp32", **opts):
    from fvkv import FrameKVCache, FrameKVConfig
    from tests.streams import random_stats

    torch_dtype = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
    cfg = FrameKVConfig(
        num_layers=L,
        num_heads=H,
        head_dim=D,
        tokens_per_frame=N,
        mid_capacity=M,
        batch_size=B,
        dtype=torch_dtype,
        **opts,
    )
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

    cache = FrameKVCache(
        FrameKVConfig(
            num_layers=24, num_heads=16, head_dim=64, tokens_per_frame=1041, mid_capacity=24, backend="triton"
        ),
        device=device,
    )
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


def check_launcher_on_a_bare_state(device, L, B, H, N, D, M, frames, **opts):
    """The launcher takes tensors, not a cache: a SelectionState and a K pool, stepped beside the torch path."""
    from fvkv import FrameKVConfig
    from fvkv._selection import SelectionState
    from fvkv.cache import FrameSelector
    from fvkv.kernels.end_frame import end_frame

    cfg = FrameKVConfig(
        num_layers=L,
        num_heads=H,
        head_dim=D,
        tokens_per_frame=N,
        mid_capacity=M,
        batch_size=B,
        dtype=torch.float32,
        **opts,
    )
    P = cfg.num_slots
    torch_step = FrameSelector(cfg, device, "torch")
    states = [SelectionState.empty(L, B, P, D, device) for _ in range(2)]
    k_pool = torch.zeros(L, B, H, P, N, D, device=device)
    promote = torch.zeros(B, dtype=torch.bool, device=device)
    dropped = torch.full((B,), -1, device=device)
    gen = torch.Generator().manual_seed(1)
    rows = torch.arange(B, device=device)
    for t in range(frames):
        keys = (torch.randn(L, B, 1, 1, D, generator=gen) + 0.3 * torch.randn(L, B, H, N, D, generator=gen)).to(device)
        for l in range(L):  # the torch path's write, into the slots both states agree on
            k_pool[l][rows, :, states[0].write_slot[l]] = keys[l]
        torch_step(k_pool, states[0], promote, dropped)
        end_frame(k_pool, states[1], torch_step.rule, promote, dropped)
        for name, want in states[0].tensors().items():
            got = states[1].tensors()[name]
            if want.dtype == torch.float32:
                torch.testing.assert_close(got, want, rtol=0, atol=1e-5, msg=f"frame {t}: {name}")
            else:
                assert torch.equal(got, want), f"frame {t}: {name} {got.tolist()} != {want.tolist()}"


def check_launcher_rejects(device):
    """The launcher checks what keeps it inside its tensors, and refuses a policy it has no branch for."""
    import dataclasses

    from fvkv import FrameKVConfig
    from fvkv._selection import SelectionRule, SelectionState
    from fvkv.kernels.end_frame import end_frame

    cfg = FrameKVConfig(num_layers=2, num_heads=1, head_dim=8, tokens_per_frame=3, mid_capacity=2, batch_size=2)
    rule = SelectionRule.for_config(cfg, 0)
    state = SelectionState.empty(2, 2, cfg.num_slots, 8, device)
    k_pool = torch.zeros(2, 2, 1, cfg.num_slots, 3, 8, device=device)
    promote = torch.zeros(2, dtype=torch.bool, device=device)
    dropped = torch.full((2,), -1, device=device)
    cases = (
        (lambda: end_frame(k_pool[:, :1], state, rule, promote[:1], dropped[:1]), "state must have shape"),
        (
            lambda: end_frame(k_pool, state, dataclasses.replace(rule, policy_code=None), promote, dropped),
            "policy_code",
        ),
        (lambda: end_frame(k_pool, state, dataclasses.replace(rule, policy_code=99), promote, dropped), "policy_code"),
        (lambda: end_frame(k_pool, state, rule, promote.long(), dropped), "promote"),
        (lambda: end_frame(k_pool, state, rule, promote, dropped[:1]), "dropped"),
        (lambda: end_frame(k_pool[0], state, rule, promote, dropped), "k_pool"),
    )
    for fn, match in cases:
        try:
            fn()
        except ValueError as err:
            assert match in str(err), f"{err!r} does not mention {match!r}"
        else:
            raise AssertionError(f"expected a ValueError mentioning {match!r}")
    assert int(state.step.max()) == 0 and int(state.slot_frame.max()) == -1  # nothing ran


#: Every registered frame policy with a branch of the fused kernel (k-center first: its case runs longest), then
#: the tiers that change k-center's step.
POLICIES = [
    *(dict(policy=p, seed=5) for p in policy_names(FRAME) if policy_class(p).kernel_code is not None),
    dict(policy="kcenter", recent=2),
    dict(policy="kcenter", keep_first=False),
    dict(policy="kcenter", num_anchors=2, anchor_gap=3, tau_conf=0.1, tau_novel=0.01),
]
for i, opts in enumerate(POLICIES):
    name = "-".join(f"{k}={v}" for k, v in opts.items())
    CASES.add_cpu(
        f"parity-{name}",
        check_stream_parity,
        device="cpu",
        L=2,
        H=2,
        N=5,
        D=8,
        M=3,
        B=2,
        frames=14 if i else 20,
        **opts,
    )
CASES.add_cpu(
    "launcher-bare-state",
    check_launcher_on_a_bare_state,
    device="cpu",
    L=2,
    H=2,
    N=5,
    D=8,
    M=3,
    B=2,
    frames=12,
    recent=1,
)
CASES.add_cpu(
    "launcher-bare-state-temporal",
    check_launcher_on_a_bare_state,
    device="cpu",
    L=1,
    H=1,
    N=3,
    D=8,
    M=3,
    B=3,
    frames=10,
    policy="temporal",
    keep_first=False,
)
CASES.add_cpu("launcher-rejects", check_launcher_rejects, device="cpu")
CASES.add_gpu("launcher-rejects", check_launcher_rejects, device="cuda")
CASES.add_cpu("parity-odd-shapes", check_stream_parity, device="cpu", L=3, H=1, N=37, D=48, M=4, B=1, frames=10)
for B in (1, 4):
    for M in (12, 16, 24):
        CASES.add_gpu(
            f"parity-streamvggt-B{B}-M{M}",
            check_stream_parity,
            device="cuda",
            L=24 if B == 1 else 6,
            H=16,
            N=1041,
            D=64,
            M=M,
            B=B,
            frames=M + 12,
            dtype="bf16",
        )
for opts in POLICIES[1:]:
    name = "-".join(f"{k}={v}" for k, v in opts.items())
    CASES.add_gpu(
        f"parity-{name}",
        check_stream_parity,
        device="cuda",
        L=24,
        H=16,
        N=1041,
        D=64,
        M=12,
        B=1,
        frames=30,
        dtype="bf16",
        **opts,
    )
CASES.add_gpu("three-launches", check_launches, device="cuda")

test_interpreter, test_gpu = CASES.pytest_tests()

if __name__ == "__main__":
    sys.exit(CASES.main())
