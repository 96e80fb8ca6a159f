"""Triton segment_mean / segment_mean_slots against the torch reference (interpreter on CPU, compiled on GPU).

Tolerance (every input dtype, since inputs convert exactly to fp32 and all accumulation is fp32): the
kernel's max error against an fp64 evaluation of the same inputs is at most twice the fp32 torch
reference's own error plus 1e-6, and it is allclose to the fp32 reference at rtol 1e-5, atol 1e-6
(prototype entries are O(1/sqrt(D)), fp32 sums of O(1e4) terms with a non-zero mean carry ~1e-7 error).
Keys get a per-channel offset, like real post-norm keys, so the mean is not pure cancellation noise.
"""

import sys

import torch

try:  # under pytest (tests/ is a package)
    from tests.test_kernels_harness import CaseSet
except ImportError:  # run as a script: python tests/test_kernels_segment_mean.py
    from test_kernels_harness import CaseSet

CASES = CaseSet(__file__)
DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}


def _keys(shape, dtype, device, seed):
    # Drawn on the device itself: the GPU cases' pools hold up to 2.7 G values, which a host takes minutes to draw.
    gen = torch.Generator(device=device).manual_seed(seed)
    offset = torch.randn(shape[-1], generator=gen, device=device)
    return (torch.randn(shape, generator=gen, device=device) + offset).to(dtype)


def _slot_pool(L, B, H, P, N, D, dtype, device, seed):
    gen = torch.Generator().manual_seed(seed)
    pool = _keys((L, B, H, P, N, D), dtype, device, seed)
    slots = torch.randint(0, P, (L, B), generator=gen).to(device)
    return pool, slots


def _slots_reference(pool, slots):
    from fvkv import reference

    L, B = slots.shape
    dev = pool.device
    frames = pool[torch.arange(L, device=dev)[:, None], torch.arange(B, device=dev), :, slots]
    return reference.segment_mean(frames.flatten(0, 1)).view(L, B, -1)


def assert_prototypes(out, keys_fp, expected_fp32):
    """``out`` vs the fp32 reference and an fp64 evaluation (see the module docstring)."""
    assert out.dtype == torch.float32 and out.shape == expected_fp32.shape
    flat = keys_fp.double()
    mean = flat.mean(dim=(-3, -2))
    exact = mean / mean.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    exact = exact.reshape(expected_fp32.shape)
    kernel_err = (out.double() - exact).abs().max().item()
    torch_err = (expected_fp32.double() - exact).abs().max().item()
    assert kernel_err <= 2 * torch_err + 1e-6, f"kernel error {kernel_err:.3g} vs torch error {torch_err:.3g}"
    torch.testing.assert_close(out, expected_fp32, rtol=1e-5, atol=1e-6)


# -- checks (each runs on CPU in the interpreter and on CUDA compiled) ----------------------------------
def check_parity(device, G, H, N, D, dtype, seed=0, transposed=False):
    from fvkv import reference
    from fvkv.kernels.segment_mean import segment_mean

    keys = _keys((G, H, N, D), DTYPES[dtype], device, seed)
    if transposed:  # a [G, N, H, D] tensor viewed as [G, H, N, D]: strided heads
        keys = _keys((G, N, H, D), DTYPES[dtype], device, seed).transpose(1, 2)
    assert_prototypes(segment_mean(keys), keys, reference.segment_mean(keys))


def check_zero_segment(device, D):
    from fvkv.kernels.segment_mean import segment_mean

    keys = _keys((3, 2, 37, D), torch.bfloat16, device, 1)
    keys[1] = 0
    out = segment_mean(keys)
    assert torch.equal(out[1], torch.zeros(D, device=device)), "an all-zero segment must have prototype 0"
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[[0, 2]].norm(dim=-1), torch.ones(2, device=device), rtol=1e-5, atol=1e-6)


def check_deterministic(device, G, H, N, D):
    from fvkv.kernels.segment_mean import segment_mean

    keys = _keys((G, H, N, D), torch.bfloat16, device, 2)
    first = segment_mean(keys)
    for _ in range(3):
        assert torch.equal(segment_mean(keys), first), "segment_mean is not bit-reproducible"


def check_slots(device, L, B, H, P, N, D, dtype, slot_dtype=torch.int64, seed=0):
    from fvkv.kernels.segment_mean import segment_mean_slots

    pool, slots = _slot_pool(L, B, H, P, N, D, DTYPES[dtype], device, seed)
    slots = slots.to(slot_dtype)
    out = segment_mean_slots(pool, slots)
    frames = pool[torch.arange(L, device=device)[:, None], torch.arange(B, device=device), :, slots.long()]
    assert_prototypes(out, frames, _slots_reference(pool, slots.long()))


def check_slots_out_of_range(device):
    from fvkv.kernels.segment_mean import segment_mean_slots

    pool, slots = _slot_pool(2, 2, 2, 3, 37, 48, torch.bfloat16, device, 3)
    slots[0, 1] = 3  # == P
    slots[1, 0] = -1
    out = segment_mean_slots(pool, slots)
    assert torch.isnan(out[0, 1]).all() and torch.isnan(out[1, 0]).all()
    ok = [(0, 0), (1, 1)]
    expected = _slots_reference(pool, slots.clamp(0, 2))
    for l, b in ok:
        torch.testing.assert_close(out[l, b], expected[l, b], rtol=1e-5, atol=1e-6)


def check_ops_dispatch(device, backend):
    from fvkv import ops, reference

    keys = _keys((2, 3, 37, 64), torch.float16, device, 4)
    assert_prototypes(ops.segment_mean(keys, backend=backend), keys, reference.segment_mean(keys))


def check_compile(device, backend):
    from fvkv.kernels.segment_mean import segment_mean, segment_mean_slots

    pool, slots = _slot_pool(2, 2, 2, 3, 37, 64, torch.bfloat16, device, 5)

    def step(pool, slots):
        return segment_mean_slots(pool, slots), segment_mean(pool[:, 0, :, 0])

    compiled = torch.compile(step, backend=backend, fullgraph=True)  # fullgraph: a graph break raises
    got = compiled(pool, slots)
    want = step(pool, slots)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


def check_opcheck(device):
    from fvkv.kernels import segment_mean as mod  # noqa: F401 - registers the custom ops

    pool, slots = _slot_pool(2, 1, 2, 3, 37, 48, torch.float32, device, 6)
    torch.library.opcheck(torch.ops.fvkv.segment_mean.default, (pool[:, 0, :, 0],))
    torch.library.opcheck(torch.ops.fvkv.segment_mean_slots.default, (pool, slots))


def check_meta_only(device):
    """The launchers validate and allocate from metadata alone: they run on meta tensors (no data, no sync)."""
    from fvkv.kernels.segment_mean import segment_mean, segment_mean_slots

    out = segment_mean(torch.empty(24, 16, 1041, 64, dtype=torch.bfloat16, device="meta"))
    assert out.shape == (24, 64) and out.dtype == torch.float32 and out.device.type == "meta"
    pool = torch.empty(24, 4, 16, 26, 1041, 64, dtype=torch.bfloat16, device="meta")
    out = segment_mean_slots(pool, torch.empty(24, 4, dtype=torch.long, device="meta"))
    assert out.shape == (24, 4, 64)


def check_rejects(device):
    """Bad input raises naming the argument: the launcher for what would leave its tensors, ops for the rest."""
    from functools import partial

    from fvkv import ops
    from fvkv.kernels.segment_mean import segment_mean, segment_mean_slots

    via_ops = partial(ops.segment_mean, backend="triton")  # ops validates dtypes before it dispatches
    for fn, bad, match in (
        (segment_mean, torch.zeros(2, 3, 4, device=device), "4 dimensions"),
        (via_ops, torch.zeros(2, 1, 3, 4, dtype=torch.int32, device=device), "dtype"),
        (segment_mean, torch.zeros(2, 1, 3, 300, device=device), "head dim"),
        (segment_mean, torch.zeros(2, 0, 3, 4, device=device), "empty"),
    ):
        _expect_value_error(lambda f=fn, b=bad: f(b), match)
    pool = torch.zeros(2, 1, 1, 3, 4, 8, device=device)
    _expect_value_error(
        lambda: segment_mean_slots(pool, torch.zeros(2, 2, dtype=torch.long, device=device)), "slots must have shape"
    )
    _expect_value_error(lambda: segment_mean_slots(pool, torch.zeros(2, 1, device=device)), "dtype")


def _expect_value_error(fn, match):
    try:
        fn()
    except ValueError as err:
        assert match in str(err), f"ValueError {err!r} does not mention {match!r}"
    else:
        raise AssertionError(f"expected a ValueError mentioning {match!r}")


# -- GPU-only checks --------------------------------------------------------------------------------------
def check_no_sync_and_graph(device, L, B, P):
    """Inside sync-debug mode 'error' and a CUDA graph: no host sync, replay follows the slot table."""
    from fvkv.kernels.segment_mean import segment_mean_slots

    pool, slots = _slot_pool(L, B, 16, P, 1041, 64, torch.bfloat16, device, 7)
    segment_mean_slots(pool, slots)  # compile outside the capture
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        segment_mean_slots(pool, slots)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            captured = segment_mean_slots(pool, slots)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    for seed in range(3):
        slots.copy_(torch.randint(0, P, (L, B), generator=torch.Generator().manual_seed(seed)))
        graph.replay()
        torch.testing.assert_close(captured, _slots_reference(pool, slots), rtol=1e-5, atol=1e-6)


# -- CPU cases: small odd shapes in the interpreter ---------------------------------------------------------
for dt in DTYPES:
    for G, H, N, D in ((7, 3, 37, 48), (4, 2, 37, 64), (1, 1, 1, 64), (2, 2, 37, 200)):
        CASES.add_cpu(f"parity-G{G}-H{H}-N{N}-D{D}-{dt}", check_parity, device="cpu", G=G, H=H, N=N, D=D, dtype=dt)
    CASES.add_cpu(f"slots-L3-B2-P4-N37-D48-{dt}", check_slots, device="cpu", L=3, B=2, H=2, P=4, N=37, D=48, dtype=dt)
# More tokens than one program sums (256 rows at D <= 64, 64 rows at D = 256): several partials per head,
# the last one partial.
CASES.add_cpu("parity-multichunk-N300-D64", check_parity, device="cpu", G=2, H=2, N=300, D=64, dtype="bf16")
CASES.add_cpu("parity-multichunk-N137-D256", check_parity, device="cpu", G=2, H=2, N=137, D=256, dtype="fp16")
CASES.add_cpu("slots-multichunk-N300", check_slots, device="cpu", L=2, B=2, H=2, P=3, N=300, D=48, dtype="bf16")
CASES.add_cpu("parity-transposed-D64", check_parity, device="cpu", G=3, H=3, N=37, D=64, dtype="bf16", transposed=True)
CASES.add_cpu(
    "slots-int32-D64", check_slots, device="cpu", L=2, B=3, H=2, P=5, N=37, D=64, dtype="bf16", slot_dtype=torch.int32
)
CASES.add_cpu("zero-segment", check_zero_segment, device="cpu", D=48)
CASES.add_cpu("deterministic", check_deterministic, device="cpu", G=3, H=2, N=37, D=64)
CASES.add_cpu("slots-out-of-range-nan", check_slots_out_of_range, device="cpu")

# -- GPU cases: StreamVGGT shapes (24 layers x batch, H=16, N=1041, D=64; P = keep_first + M + 1) -----------
for B in (1, 4):
    for dt in DTYPES:
        CASES.add_gpu(f"parity-G{24 * B}-{dt}", check_parity, device="cuda", G=24 * B, H=16, N=1041, D=64, dtype=dt)
    for M in (12, 16, 24):
        CASES.add_gpu(
            f"slots-B{B}-M{M}", check_slots, device="cuda", L=24, B=B, H=16, P=M + 2, N=1041, D=64, dtype="bf16"
        )
    CASES.add_gpu(f"no-sync-cuda-graph-B{B}", check_no_sync_and_graph, device="cuda", L=24, B=B, P=26)
CASES.add_gpu("parity-transposed", check_parity, device="cuda", G=24, H=16, N=1041, D=64, dtype="bf16", transposed=True)
CASES.add_gpu("parity-D256-fp32", check_parity, device="cuda", G=8, H=16, N=1041, D=256, dtype="fp32")
CASES.add_gpu("zero-segment", check_zero_segment, device="cuda", D=64)
CASES.add_gpu("deterministic", check_deterministic, device="cuda", G=24, H=16, N=1041, D=64)
CASES.add_gpu("slots-out-of-range-nan", check_slots_out_of_range, device="cuda")

CASES.add_op_contract(
    ops_dispatch=check_ops_dispatch,
    compile=check_compile,
    opcheck=check_opcheck,
    meta_only=check_meta_only,
    rejects=check_rejects,
)

test_interpreter, test_gpu = CASES.pytest_tests()

if __name__ == "__main__":
    sys.exit(CASES.main())
