"""Triton paged_gather / paged_write / write_frame against the torch reference: results must be bit-equal.

The copies move raw bits, so every dtype (floats, bool, int64) is compared with ``torch.equal``; NaN
payloads survive too. Layouts cover contiguous pools, permuted views (a per-stream ``[P, H, N, D]``
view of a ``[H, P, N, D]`` pool), strided sources like a ``qkv``-split key, and -1 / out-of-range slots.
"""

import sys

import torch

try:  # under pytest (tests/ is a package)
    from tests.test_kernels_harness import CaseSet
except ImportError:  # run as a script: python tests/test_kernels_paged.py
    from test_kernels_harness import CaseSet

CASES = CaseSet(__file__)
DTYPES = {
    "fp32": torch.float32,
    "fp16": torch.float16,
    "bf16": torch.bfloat16,
    "bool": torch.bool,
    "int64": torch.int64,
}


def _rand(shape, dtype, gen):
    if dtype == torch.bool:
        return torch.rand(shape, generator=gen) < 0.5
    if dtype == torch.int64:
        return torch.randint(-(2**62), 2**62, shape, generator=gen)
    return torch.randn(shape, generator=gen).to(dtype)


def _table(G, n, S, gen, p_missing=0.2, dtype=torch.int64):
    table = torch.randint(0, S, (G, n), generator=gen)
    return torch.where(torch.rand(G, n, generator=gen) < p_missing, -1, table).to(dtype)


def _distinct_table(G, n, S, gen, dtype=torch.int64):
    return torch.randperm(S, generator=gen)[: G * n].view(G, n).to(dtype)


def check_gather(device, S, block, G, n, dtype, seed=0, table_dtype=torch.int64, permuted=False):
    from fvkv import reference
    from fvkv.kernels.paged import paged_gather

    gen = torch.Generator().manual_seed(seed)
    pool = _rand((S, *block), DTYPES[dtype], gen).to(device)
    if permuted:  # blocks [H, N, D] of a [H, S, N, D] pool: strided heads
        pool = _rand((block[0], S, *block[1:]), DTYPES[dtype], gen).to(device).transpose(0, 1)
    table = _table(G, n, S, gen, dtype=table_dtype).to(device)
    out = paged_gather(pool, table)
    assert out.is_contiguous()
    assert torch.equal(out, reference.paged_gather(pool, table.long()))


def check_write(device, S, block, G, n, dtype, seed=0, table_dtype=torch.int64, strided_src=False, permuted=False):
    from fvkv import reference
    from fvkv.kernels.paged import paged_write

    gen = torch.Generator().manual_seed(seed)
    pool = _rand((S, *block), DTYPES[dtype], gen).to(device)
    if permuted:
        pool = _rand((block[0], S, *block[1:]), DTYPES[dtype], gen).to(device).transpose(0, 1)
    table = _distinct_table(G, n, S, gen, dtype=table_dtype).to(device)
    src = _rand((G, n, *block), DTYPES[dtype], gen).to(device)
    if strided_src:  # [n, G, ...] storage viewed as [G, n, ...]
        src = _rand((n, G, *block), DTYPES[dtype], gen).to(device).transpose(0, 1)
    want = reference.paged_write(pool.clone(), table.long(), src)
    got = pool.clone()
    if permuted:  # keep the permuted layout for the kernel (clone() would make it contiguous)
        got = torch.empty_like(pool.transpose(0, 1)).transpose(0, 1)
        got.copy_(pool)
    ret = paged_write(got, table, src)
    assert ret is got, "paged_write must return the pool it wrote"
    assert torch.equal(got, want)


def check_write_out_of_range(device):
    from fvkv.kernels.paged import paged_write

    gen = torch.Generator().manual_seed(1)
    pool = _rand((5, 3, 37, 48), torch.bfloat16, gen).to(device)
    before = pool.clone()
    table = torch.tensor([[1, -1, 5]], device=device)
    src = _rand((1, 3, 3, 37, 48), torch.bfloat16, gen).to(device)
    paged_write(pool, table, src)
    assert torch.equal(pool[1], src[0, 0]), "the in-range slot must be written"
    keep = [0, 2, 3, 4]
    assert torch.equal(pool[keep], before[keep]), "-1 and out-of-range slots must write nothing"


def _write_frame_reference(kpool, vpool, slots, k_new, v_new):
    rows = torch.arange(kpool.shape[0], device=kpool.device)
    kpool[rows, :, slots] = k_new
    vpool[rows, :, slots] = v_new


def check_write_frame(device, B, H, P, N, D, dtype="bf16", seed=0, qkv_layout=False, slot_dtype=torch.int64):
    from fvkv.kernels.paged import write_frame

    gen = torch.Generator().manual_seed(seed)
    dt = DTYPES[dtype]
    kpool = _rand((B, H, P, N, D), dt, gen).to(device)
    vpool = _rand((B, H, P, N, D), dt, gen).to(device)
    slots = torch.randint(0, P, (B,), generator=gen).to(slot_dtype).to(device)
    if qkv_layout:  # k, v = qkv.unbind(2) of a [B, N, 3, H, D] projection, heads moved to dim 1
        qkv = _rand((B, N, 3, H, D), dt, gen).to(device)
        k_new, v_new = qkv[:, :, 1].transpose(1, 2), qkv[:, :, 2].transpose(1, 2)
    else:
        k_new = _rand((B, H, N, D), dt, gen).to(device)
        v_new = _rand((B, H, N, D), dt, gen).to(device)
    want_k, want_v = kpool.clone(), vpool.clone()
    _write_frame_reference(want_k, want_v, slots.long(), k_new, v_new)
    assert write_frame(kpool, vpool, slots, k_new, v_new) is None
    assert torch.equal(kpool, want_k) and torch.equal(vpool, want_v)


def check_write_frame_layer_views(device):
    """The cache's call: write_frame(k_pool[l], v_pool[l], write_slot[l], k, v) on a [L, B, H, P, N, D] pool."""
    from fvkv.kernels.paged import write_frame

    gen = torch.Generator().manual_seed(2)
    L, B, H, P, N, D = 3, 2, 2, 4, 37, 64
    kpool = _rand((L, B, H, P, N, D), torch.bfloat16, gen).to(device)
    vpool = _rand((L, B, H, P, N, D), torch.bfloat16, gen).to(device)
    slots = torch.randint(0, P, (L, B), generator=gen).to(device)
    want_k, want_v = kpool.clone(), vpool.clone()
    for layer in range(L):
        k_new = _rand((B, H, N, D), torch.bfloat16, gen).to(device)
        v_new = _rand((B, H, N, D), torch.bfloat16, gen).to(device)
        write_frame(kpool[layer], vpool[layer], slots[layer], k_new, v_new)
        _write_frame_reference(want_k[layer], want_v[layer], slots[layer], k_new, v_new)
    assert torch.equal(kpool, want_k) and torch.equal(vpool, want_v)


def check_write_frame_out_of_range(device):
    from fvkv.kernels.paged import write_frame

    gen = torch.Generator().manual_seed(3)
    kpool = _rand((2, 2, 3, 37, 48), torch.float16, gen).to(device)
    vpool = _rand((2, 2, 3, 37, 48), torch.float16, gen).to(device)
    before_k, before_v = kpool.clone(), vpool.clone()
    k_new = _rand((2, 2, 37, 48), torch.float16, gen).to(device)
    write_frame(kpool, vpool, torch.tensor([3, 1], device=device), k_new, k_new)
    assert torch.equal(kpool[0], before_k[0]) and torch.equal(vpool[0], before_v[0])
    assert torch.equal(kpool[1, :, 1], k_new[1]) and torch.equal(vpool[1, :, 1], k_new[1])


def check_nan_payload(device):
    from fvkv.kernels.paged import paged_gather

    bits = torch.tensor([0x7FC1, 0xFFC3, 0x7F81, 0x8000], dtype=torch.int32).to(torch.int16)
    pool = bits.view(torch.bfloat16).view(1, 4).to(device)
    out = paged_gather(pool, torch.zeros(1, 1, dtype=torch.long, device=device))
    assert torch.equal(out.view(torch.int16).flatten().cpu(), bits), "bits must be copied exactly"


def check_rejects(device):
    """Bad input raises naming the argument: the launcher for what would leave its tensors, ops for the rest."""
    from fvkv import ops
    from fvkv.kernels.paged import paged_gather, paged_write, write_frame

    pool = torch.zeros(4, 2, 3, device=device)
    table = torch.zeros(1, 2, dtype=torch.long, device=device)
    base = torch.zeros(4, 4, 4, 4, 4, device=device)
    four_strided = base[:, ::2, ::2, ::2, ::2]  # a block no 3-level row layout can describe
    kpool = torch.zeros(1, 2, 3, 5, 8, device=device)
    k_new = torch.zeros(1, 2, 5, 8, device=device)
    slots = torch.zeros(1, dtype=torch.long, device=device)
    cases = (
        (lambda: ops.paged_gather(pool, table.float(), backend="triton"), "dtype"),
        (lambda: paged_gather(pool, table[0]), "2 dimensions"),
        (lambda: paged_gather(four_strided, table), "strided dimensions"),
        (
            lambda: ops.paged_write(pool, table, torch.zeros(1, 2, 2, 3, device=device).half(), backend="triton"),
            "dtype",
        ),
        (lambda: paged_write(pool, table, torch.zeros(1, 3, 2, 3, device=device)), "src must have shape"),
        (lambda: write_frame(kpool, kpool[..., :4], slots, k_new, k_new), "vpool_l must have the shape"),
        (lambda: write_frame(kpool, kpool, slots[:0], k_new, k_new), "slots_l must have shape"),
        (lambda: write_frame(kpool, kpool, slots, k_new[:, :1], k_new), "k_new must have shape"),
        (lambda: write_frame(kpool, kpool, slots, k_new, k_new.half()), "v_new must have dtype"),
    )
    for fn, match in cases:
        try:
            fn()
        except ValueError as err:
            assert match in str(err), f"{err!r} does not mention {match!r}"
        else:
            raise AssertionError(f"expected a ValueError mentioning {match!r}")


def check_ops_dispatch(device, backend):
    from fvkv import ops, reference

    gen = torch.Generator().manual_seed(4)
    pool = _rand((6, 2, 37, 48), torch.bfloat16, gen).to(device)
    table = _table(2, 3, 6, gen).to(device)
    assert torch.equal(ops.paged_gather(pool, table, backend=backend), reference.paged_gather(pool, table))
    dst = _distinct_table(1, 3, 6, gen).to(device)
    src = _rand((1, 3, 2, 37, 48), torch.bfloat16, gen).to(device)
    want = reference.paged_write(pool.clone(), dst, src)
    assert torch.equal(ops.paged_write(pool, dst, src, backend=backend), want)


def check_compile(device, backend):
    """fullgraph compile (a graph break raises) of a layer step that writes through views of the pool."""
    from fvkv.kernels.paged import paged_gather, write_frame

    gen = torch.Generator().manual_seed(5)
    L, B, H, P, N, D = 2, 2, 2, 3, 37, 64
    kpool = _rand((L, B, H, P, N, D), torch.bfloat16, gen).to(device)
    vpool = _rand((L, B, H, P, N, D), torch.bfloat16, gen).to(device)
    slots = torch.randint(0, P, (L, B), generator=gen).to(device)
    k_new = _rand((B, H, N, D), torch.bfloat16, gen).to(device)
    v_new = _rand((B, H, N, D), torch.bfloat16, gen).to(device)
    table = torch.tensor([[2, -1, 0]], device=device)

    def step(kpool, vpool, slots, k_new, v_new, table):
        write_frame(kpool[1], vpool[1], slots[1], k_new, v_new)
        return paged_gather(kpool[1, 0].transpose(0, 1), table)

    want_k, want_v = kpool.clone(), vpool.clone()
    want = step(want_k, want_v, slots, k_new, v_new, table)
    compiled = torch.compile(step, backend=backend, fullgraph=True)
    got = compiled(kpool, vpool, slots, k_new, v_new, table)
    assert torch.equal(got, want) and torch.equal(kpool, want_k) and torch.equal(vpool, want_v)


def check_opcheck(device):
    from fvkv.kernels import paged as mod  # noqa: F401 - registers the custom ops

    gen = torch.Generator().manual_seed(6)
    pool = _rand((5, 2, 37, 48), torch.float32, gen).to(device)
    torch.library.opcheck(torch.ops.fvkv.paged_gather.default, (pool, _table(2, 2, 5, gen).to(device)))
    src = _rand((1, 2, 2, 37, 48), torch.float32, gen).to(device)
    torch.library.opcheck(torch.ops.fvkv.paged_write.default, (pool, _distinct_table(1, 2, 5, gen).to(device), src))
    kpool = _rand((2, 2, 3, 37, 48), torch.float32, gen).to(device)
    k_new = _rand((2, 2, 37, 48), torch.float32, gen).to(device)
    slots = torch.tensor([2, 0], device=device)
    torch.library.opcheck(torch.ops.fvkv.write_frame.default, (kpool, kpool.clone(), slots, k_new, k_new))


def check_meta_only(device):
    from fvkv.kernels.paged import paged_gather, paged_write, write_frame

    m = "meta"
    pool = torch.empty(26, 16, 1041, 64, dtype=torch.bfloat16, device=m)
    table = torch.empty(4, 26, dtype=torch.long, device=m)
    assert paged_gather(pool, table).shape == (4, 26, 16, 1041, 64)
    assert paged_write(pool, table[:, :1], torch.empty(4, 1, 16, 1041, 64, dtype=torch.bfloat16, device=m)) is pool
    kpool = torch.empty(4, 16, 26, 1041, 64, dtype=torch.bfloat16, device=m)
    k_new = torch.empty(4, 16, 1041, 64, dtype=torch.bfloat16, device=m)
    write_frame(kpool, torch.empty_like(kpool), torch.empty(4, dtype=torch.long, device=m), k_new, k_new.clone())


def check_no_sync_and_graph(device, B, P):
    """write_frame under sync-debug 'error' and in a CUDA graph whose replays follow the slot table."""
    from fvkv.kernels.paged import write_frame

    gen = torch.Generator().manual_seed(7)
    H, N, D = 16, 1041, 64
    kpool = torch.zeros(B, H, P, N, D, dtype=torch.bfloat16, device=device)
    vpool = torch.zeros_like(kpool)
    slots = torch.zeros(B, dtype=torch.long, device=device)
    k_new = torch.empty(B, H, N, D, dtype=torch.bfloat16, device=device)
    v_new = torch.empty_like(k_new)
    write_frame(kpool, vpool, slots, k_new, v_new)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            write_frame(kpool, vpool, slots, k_new, v_new)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    want_k, want_v = kpool.clone(), vpool.clone()
    for _ in range(3):
        slots.copy_(torch.randint(0, P, (B,), generator=gen))
        k_new.copy_(_rand((B, H, N, D), torch.bfloat16, gen))
        v_new.copy_(_rand((B, H, N, D), torch.bfloat16, gen))
        graph.replay()
        _write_frame_reference(want_k, want_v, slots, k_new, v_new)
        assert torch.equal(kpool, want_k) and torch.equal(vpool, want_v)


def check_frame_writer(device):
    """FrameWriter (the cache's hot path) equals write_frame as the slot row changes in place and the new
    K/V's layout changes between calls (its launch plan is redone only then)."""
    from fvkv.kernels.paged import FrameWriter

    gen = torch.Generator().manual_seed(3)
    L, B, H, P, N, D = 2, 2, 3, 5, 37, 48
    kpool = _rand((L, B, H, P, N, D), torch.bfloat16, gen).to(device)
    vpool = _rand((L, B, H, P, N, D), torch.bfloat16, gen).to(device)
    slots = torch.zeros(L, B, dtype=torch.long, device=device)
    writers = [FrameWriter(kpool[l], vpool[l], slots[l]) for l in range(L)]
    want_k, want_v = kpool.clone(), vpool.clone()
    for step, qkv_layout in enumerate((False, False, True, True, False)):
        slots.copy_(torch.randint(0, P, (L, B), generator=gen))  # in place, as end_frame does
        for layer in range(L):
            if qkv_layout:
                qkv = _rand((B, N, 3, H, D), torch.bfloat16, gen).to(device)
                k_new, v_new = qkv[:, :, 1].transpose(1, 2), qkv[:, :, 2].transpose(1, 2)
            else:
                k_new, v_new = (_rand((B, H, N, D), torch.bfloat16, gen).to(device) for _ in range(2))
            writers[layer](k_new, v_new)
            _write_frame_reference(want_k[layer], want_v[layer], slots[layer], k_new, v_new)
        assert torch.equal(kpool, want_k) and torch.equal(vpool, want_v), f"step {step}"


# -- CPU cases -------------------------------------------------------------------------------------------
for dt in DTYPES:
    CASES.add_cpu(f"gather-{dt}", check_gather, device="cpu", S=9, block=(3, 37, 48), G=4, n=5, dtype=dt)
    CASES.add_cpu(f"write-{dt}", check_write, device="cpu", S=9, block=(3, 37, 48), G=2, n=3, dtype=dt)
CASES.add_cpu(
    "gather-permuted-int32-table",
    check_gather,
    device="cpu",
    S=7,
    block=(3, 37, 64),
    G=3,
    n=4,
    dtype="bf16",
    permuted=True,
    table_dtype=torch.int32,
)
CASES.add_cpu("gather-1d-blocks", check_gather, device="cpu", S=11, block=(37,), G=3, n=7, dtype="fp16")
CASES.add_cpu(
    "write-permuted-strided-src",
    check_write,
    device="cpu",
    S=7,
    block=(3, 37, 64),
    G=3,
    n=2,
    dtype="bf16",
    permuted=True,
    strided_src=True,
    table_dtype=torch.int32,
)
CASES.add_cpu("write-out-of-range", check_write_out_of_range, device="cpu")
for B, D in ((1, 48), (3, 64)):
    CASES.add_cpu(f"write_frame-B{B}-D{D}", check_write_frame, device="cpu", B=B, H=2, P=4, N=37, D=D)
CASES.add_cpu(
    "write_frame-qkv-layout-int32-slots",
    check_write_frame,
    device="cpu",
    B=2,
    H=3,
    P=4,
    N=37,
    D=48,
    qkv_layout=True,
    slot_dtype=torch.int32,
)
CASES.add_cpu("write_frame-fp32", check_write_frame, device="cpu", B=2, H=2, P=3, N=37, D=64, dtype="fp32")
CASES.add_cpu("write_frame-layer-views", check_write_frame_layer_views, device="cpu")
CASES.add_cpu("write_frame-out-of-range", check_write_frame_out_of_range, device="cpu")
CASES.add_cpu("frame-writer", check_frame_writer, device="cpu")
CASES.add_cpu("nan-payload", check_nan_payload, device="cpu")

# -- GPU cases: StreamVGGT frames (H=16, N=1041, D=64), P = keep_first + M + 1 slots -------------------------
for B in (1, 4):
    for M in (12, 16, 24):
        P = M + 2
        CASES.add_gpu(f"write_frame-B{B}-M{M}", check_write_frame, device="cuda", B=B, H=16, P=P, N=1041, D=64)
        CASES.add_gpu(
            f"gather-stream-view-B{B}-M{M}",
            check_gather,
            device="cuda",
            S=P,
            block=(16, 1041, 64),
            G=B,
            n=P,
            dtype="bf16",
            permuted=True,
        )
    CASES.add_gpu(
        f"write_frame-qkv-layout-B{B}", check_write_frame, device="cuda", B=B, H=16, P=26, N=1041, D=64, qkv_layout=True
    )
    CASES.add_gpu(f"no-sync-cuda-graph-B{B}", check_no_sync_and_graph, device="cuda", B=B, P=26)
for dt in DTYPES:
    CASES.add_gpu(f"gather-{dt}", check_gather, device="cuda", S=64, block=(16, 1041, 64), G=24, n=4, dtype=dt)
    CASES.add_gpu(f"write-{dt}", check_write, device="cuda", S=64, block=(16, 1041, 64), G=24, n=2, dtype=dt)
CASES.add_gpu(
    "write-permuted-strided-src",
    check_write,
    device="cuda",
    S=26,
    block=(16, 1041, 64),
    G=4,
    n=3,
    dtype="bf16",
    permuted=True,
    strided_src=True,
    table_dtype=torch.int32,
)
CASES.add_gpu("write-out-of-range", check_write_out_of_range, device="cuda")
CASES.add_gpu("write_frame-layer-views", check_write_frame_layer_views, device="cuda")
CASES.add_gpu("write_frame-out-of-range", check_write_frame_out_of_range, device="cuda")
CASES.add_gpu("frame-writer", check_frame_writer, device="cuda")
CASES.add_gpu("nan-payload", check_nan_payload, device="cuda")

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
