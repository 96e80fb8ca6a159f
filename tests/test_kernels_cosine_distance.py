"""Triton cosine_distance against the torch reference (interpreter on CPU, compiled on GPU).

Tolerance (every input dtype: inputs convert exactly to fp32, the products and sums are fp32): within
``(D + 2) * 2**-24 * max_ij sum_k |a_ik b_jk|`` absolute of an fp64 evaluation of the same inputs (3.9e-6
at D = 64 for unit vectors): the worst case of any fp32 summation order of D products, plus the
rounding of each product and of ``1 - x``. Beyond closeness: the square form is exactly symmetric and
duplicate prototypes give exactly equal rows (k-center's ties depend on both).
"""

import sys

import torch

try:  # under pytest (tests/ is a package)
    from tests.test_kernels_harness import CaseSet
except ImportError:  # run as a script: python tests/test_kernels_cosine_distance.py
    from test_kernels_harness import CaseSet

CASES = CaseSet(__file__)
DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}


def _protos(G, C, D, dtype, device, seed):
    gen = torch.Generator().manual_seed(seed)
    x = torch.nn.functional.normalize(torch.randn(G, C, D, generator=gen) + torch.randn(D, generator=gen), dim=-1)
    return x.to(DTYPES[dtype]).to(device)


def _assert_distance(out, a, b):
    from fvkv import reference

    expected = reference.cosine_distance(a, b)
    assert out.dtype == torch.float32 and out.shape == expected.shape
    b64 = a.double() if b is None else b.double()
    exact = 1.0 - torch.bmm(a.double(), b64.transpose(1, 2))
    magnitude = torch.bmm(a.double().abs(), b64.abs().transpose(1, 2)).max().item()
    atol = (a.shape[2] + 2) * 2.0**-24 * max(1.0, magnitude)
    err = (out.double() - exact).abs().max().item()
    assert err <= atol, f"max error {err:.3g} vs fp64 exceeds {atol:.3g}"
    torch.testing.assert_close(out, expected, rtol=0, atol=2 * atol)


def check_square(device, G, C, D, dtype, seed=0):
    from fvkv.kernels.cosine_distance import cosine_distance

    a = _protos(G, C, D, dtype, device, seed)
    out = cosine_distance(a)
    _assert_distance(out, a, None)
    assert torch.equal(out, out.transpose(1, 2)), "the square form must be exactly symmetric"


def check_rows(device, G, C, C2, D, dtype, seed=0):
    from fvkv.kernels.cosine_distance import cosine_distance

    a = _protos(G, C, D, dtype, device, seed)
    b = _protos(G, C2, D, dtype, device, seed + 1)
    _assert_distance(cosine_distance(a, b), a, b)


def check_duplicates(device, G, C, D):
    """Duplicate prototypes have bit-equal distance rows and columns (k-center ties stay ties)."""
    from fvkv.kernels.cosine_distance import cosine_distance

    a = _protos(G, C, D, "fp32", device, 3)
    a[:, C - 3 :] = a[:, :3]
    out = cosine_distance(a)
    assert torch.equal(out[:, :3], out[:, C - 3 :]) and torch.equal(out[:, :, :3], out[:, :, C - 3 :])
    row = cosine_distance(a, a[:, :1])
    assert torch.equal(row[:, 0, 0], row[:, C - 3, 0])


def check_strided(device):
    from fvkv.kernels.cosine_distance import cosine_distance

    base = _protos(7, 66, 64, "fp32", device, 4)
    a = base[:, ::2]  # row stride 128
    b = base.transpose(0, 1).contiguous().transpose(0, 1)[:, 1:2]  # group stride 64
    _assert_distance(cosine_distance(a), a, None)
    _assert_distance(cosine_distance(a, b), a, b)


def check_ops_dispatch(device, backend):
    from fvkv import ops

    a = _protos(3, 9, 48, "bf16", device, 5)
    _assert_distance(ops.cosine_distance(a, a[:, 2:3], backend=backend), a, a[:, 2:3])


def check_compile(device, backend):
    from fvkv.kernels.cosine_distance import cosine_distance

    a = _protos(4, 17, 64, "fp32", device, 6)

    def step(a):
        return cosine_distance(a), cosine_distance(a, a[:, -1:])

    got = torch.compile(step, backend=backend, fullgraph=True)(a)
    want = step(a)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


def check_opcheck(device):
    from fvkv.kernels import cosine_distance as mod  # noqa: F401 - registers the custom op

    a = _protos(2, 5, 48, "fp32", device, 7)
    torch.library.opcheck(torch.ops.fvkv.cosine_distance.default, (a, None))
    torch.library.opcheck(torch.ops.fvkv.cosine_distance.default, (a, a[:, :1]))


def check_meta_only(device):
    from fvkv.kernels.cosine_distance import cosine_distance

    a = torch.empty(96, 25, 64, device="meta")
    assert cosine_distance(a).shape == (96, 25, 25)
    assert cosine_distance(a, a[:, :1]).shape == (96, 25, 1)


def check_rejects(device):
    """Bad input raises naming the argument: the launcher for what would leave its tensors, ops for the rest."""
    from functools import partial

    from fvkv import ops
    from fvkv.kernels.cosine_distance import cosine_distance

    via_ops = partial(ops.cosine_distance, backend="triton")  # ops validates dtypes before it dispatches
    a = torch.zeros(2, 3, 8, device=device)
    for fn, args, match in (
        (cosine_distance, (torch.zeros(3, 8, device=device),), "3 dimensions"),
        (cosine_distance, (a, torch.zeros(2, 3, 4, device=device)), "b must have shape"),
        (via_ops, (a.long(),), "dtype"),
    ):
        try:
            fn(*args)
        except ValueError as err:
            assert match in str(err)
        else:
            raise AssertionError(f"expected a ValueError mentioning {match!r}")


def check_no_sync_and_graph(device, G, C):
    from fvkv.kernels.cosine_distance import cosine_distance

    a = _protos(G, C, 64, "fp32", device, 8)
    cosine_distance(a), cosine_distance(a, a[:, :1])
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            square, row = cosine_distance(a), cosine_distance(a, a[:, :1])
    finally:
        torch.cuda.set_sync_debug_mode("default")
    a.copy_(_protos(G, C, 64, "fp32", device, 9))
    graph.replay()
    _assert_distance(square, a, None)
    _assert_distance(row, a, a[:, :1])


# -- CPU cases ---------------------------------------------------------------------------------------------
for dt in DTYPES:
    for G, C, D in ((7, 33, 48), (3, 17, 64), (1, 1, 64)):
        CASES.add_cpu(f"square-G{G}-C{C}-D{D}-{dt}", check_square, device="cpu", G=G, C=C, D=D, dtype=dt)
    CASES.add_cpu(f"row-C2=1-{dt}", check_rows, device="cpu", G=7, C=33, C2=1, D=48, dtype=dt)
CASES.add_cpu("rect-C2=20-D200", check_rows, device="cpu", G=2, C=33, C2=20, D=200, dtype="fp32")
CASES.add_cpu("duplicates-bit-equal", check_duplicates, device="cpu", G=3, C=33, D=64)
CASES.add_cpu("strided", check_strided, device="cpu")

# -- GPU cases: G = 24 layers x batch, C = M + 1 candidates ------------------------------------------------
for B in (1, 4):
    for M in (12, 16, 24):
        for dt in DTYPES:
            CASES.add_gpu(f"square-B{B}-M{M}-{dt}", check_square, device="cuda", G=24 * B, C=M + 1, D=64, dtype=dt)
        CASES.add_gpu(f"row-B{B}-M{M}", check_rows, device="cuda", G=24 * B, C=M + 2, C2=1, D=64, dtype="fp32")
    CASES.add_gpu(f"no-sync-cuda-graph-B{B}", check_no_sync_and_graph, device="cuda", G=24 * B, C=26)
CASES.add_gpu("square-C128-D256", check_square, device="cuda", G=8, C=128, D=256, dtype="fp32")
CASES.add_gpu("duplicates-bit-equal", check_duplicates, device="cuda", G=24, C=25, D=64)
CASES.add_gpu("strided", check_strided, device="cuda")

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
