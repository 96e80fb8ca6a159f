"""Triton pool_attention against the fp32 torch reference (SDPA with the slot mask).

Tolerance as in flash-attention's tests: the kernel's error against the fp32 reference is at most twice
the error of the same-dtype torch implementation (``reference.pool_attention`` in the input dtype) plus
twice the output's own rounding error in that dtype, plus 1e-5 (fp32 inputs: the reference is exact up
to summation order). Every check fills the empty slots of k and v with NaN and huge values: the output
must not notice. Layouts cover contiguous pools, a layer's slice of a bigger ``[L, B, H, P', N, D]``
pool viewed as ``[B, H, P*N, D]``, a token-major ``[B, P*N, H, D]`` storage, a strided head dim and a
``qkv``-split query. The split count (flash-decoding) is forced on and off through the private
``_splits`` argument.
"""

import sys

import pytest
import torch

try:  # under pytest (tests/ is a package)
    from tests.test_kernels_harness import CaseSet
except ImportError:  # run as a script: python tests/test_kernels_pool_attention.py
    from test_kernels_harness import CaseSet

CASES = CaseSet(__file__)
DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}


def _slot_valid(B, P, gen, mode):
    if mode == "all":
        return torch.ones(B, P, dtype=torch.bool)
    if mode == "prefix":  # warm-up: the pool fills in slot order
        return torch.arange(P)[None, :] < torch.randint(1, P + 1, (B, 1), generator=gen)
    valid = torch.rand(B, P, generator=gen) < 0.5
    valid[torch.arange(B), torch.randint(0, P, (B,), generator=gen)] = True  # at least one per row
    return valid


def _kv_storage(B, H, P, N, D, dtype, gen, device, layout):
    """k or v [B, H, P*N, D] in ``layout``, filled with N(0, 1) values (a view where the layout says so)."""

    def randn(*shape):
        return torch.randn(*shape, generator=gen).to(dtype).to(device)

    if layout == "contiguous":
        return randn(B, H, P * N, D)
    if layout == "pool-slice":  # layer 1 of a [L, B, H, P + 2, N, D] pool, its first P slots
        return randn(2, B, H, P + 2, N, D)[1, :, :, :P].view(B, H, P * N, D)
    if layout == "token-major":  # [B, P*N, H, D] storage: heads inside the token stride
        return randn(B, P * N, H, D).transpose(1, 2)
    if layout == "strided-d":  # every other element of the head dim
        return randn(B, H, P * N, 2 * D)[..., ::2]
    raise ValueError(layout)


def _poison(t, valid, N, value):
    """Fill the empty slots of the pool view t [B, H, P*N, D] in place (through the view)."""
    B, H, T, D = t.shape
    slots = t.unflatten(2, (T // N, N)).transpose(1, 2)  # [B, P, H, N, D], a view
    slots[~valid.to(t.device)] = value


def make_inputs(
    B, H, Nq, P, N, D, dtype, device="cpu", seed=0, valid="random", layout="contiguous", q_layout="contiguous"
):
    """(q, k, v, slot_valid, clean): k, v poisoned in empty slots; ``clean`` = (q, k, v) before poisoning."""
    gen = torch.Generator().manual_seed(seed)
    dt = DTYPES[dtype]
    if q_layout == "qkv":  # q = qkv[:, :, 0] of a [B, Nq, 3, H, D] projection, heads moved to dim 1
        q = torch.randn(B, Nq, 3, H, D, generator=gen).to(dt).to(device)[:, :, 0].transpose(1, 2)
    else:
        q = torch.randn(B, H, Nq, D, generator=gen).to(dt).to(device)
    k = _kv_storage(B, H, P, N, D, dt, gen, device, layout)
    v = _kv_storage(B, H, P, N, D, dt, gen, device, layout)
    slot_valid = _slot_valid(B, P, gen, valid).to(device)
    clean = (q.clone(), k.clone(), v.clone())
    _poison(k, slot_valid, N, float("nan"))
    _poison(v, slot_valid, N, torch.finfo(dt).max)
    return q, k, v, slot_valid, clean


def assert_close_to_reference(out, clean, slot_valid, N, scale=None, what=""):
    """Flash-attention's criterion against the fp32 reference (see the module docstring)."""
    from fvkv import reference

    q, k, v = clean
    ref32 = reference.pool_attention(q.float(), k.float(), v.float(), slot_valid, N, scale)
    same = reference.pool_attention(q, k, v, slot_valid, N, scale).float()
    assert out.dtype == q.dtype and out.shape == q.shape, (out.dtype, out.shape)
    assert torch.isfinite(out).all(), f"{what}: non-finite output (an empty slot leaked in?)"
    err = (out.float() - ref32).abs().max().item()
    base = (same - ref32).abs().max().item()
    rounding = (ref32.to(q.dtype).float() - ref32).abs().max().item()
    bound = 2 * base + 2 * rounding + 1e-5
    assert err <= bound, f"{what}: max error {err:.3g} > {bound:.3g} (same-dtype torch {base:.3g})"
    return err


def check_against_reference(
    device,
    B,
    H,
    Nq,
    P,
    N,
    D,
    dtype,
    splits=(0, 1, 2),
    valid="random",
    layout="contiguous",
    q_layout="contiguous",
    scale=None,
    seed=0,
):
    from fvkv.kernels.pool_attention import pool_attention

    q, k, v, slot_valid, clean = make_inputs(B, H, Nq, P, N, D, dtype, device, seed, valid, layout, q_layout)
    outs = {}
    for s in splits:
        outs[s] = pool_attention(q, k, v, slot_valid, N, scale, _splits=s)
        assert outs[s].is_contiguous()
        assert_close_to_reference(outs[s], clean, slot_valid, N, scale, what=f"splits={s}")
    first = outs[splits[0]].float()
    for s, out in outs.items():  # split or not, the same softmax: agreement well inside the bound
        bound = 4 * torch.finfo(DTYPES[dtype]).eps * max(1.0, first.abs().max().item()) + 1e-6
        assert (out.float() - first).abs().max().item() <= bound, f"splits={s} disagrees with splits={splits[0]}"


def check_tail_in_loop(device):
    """The variant that folds a slot's tail block into its pipelined loop (every block masked) agrees too."""
    from fvkv.kernels.pool_attention import launch, tile_config

    N = 37
    q, k, v, slot_valid, clean = make_inputs(2, 2, 19, 4, N, 32, "bf16", device, seed=13)
    cfg = dict(tile_config(32, q.dtype, q.device.type != "cuda"), TAIL_IN_LOOP=True)
    for splits in (1, 3):
        out = launch(q, k, v, slot_valid, N, 32**-0.5, splits, cfg)
        assert_close_to_reference(out, clean, slot_valid, N, what=f"tail in loop, splits={splits}")


def check_empty_row(device):
    """The kernel itself never syncs: a batch row without a valid slot gives zeros, split or not."""
    from fvkv.kernels.pool_attention import pool_attention

    q, k, v, slot_valid, clean = make_inputs(3, 2, 9, 4, 11, 32, "fp32", device, seed=3)
    slot_valid[1] = False
    _poison(k, slot_valid, 11, float("nan"))
    for s in (1, 3):
        out = pool_attention(q, k, v, slot_valid, 11, _splits=s)
        assert torch.equal(out[1], torch.zeros_like(out[1])), f"splits={s}"
        keep = [0, 2]
        assert_close_to_reference(out[keep], tuple(t[keep] for t in clean), slot_valid[keep], 11)


def check_lse(device, dtype, B=2, H=3, Nq=19, P=5, N=13, D=32, scale=None, seed=5):
    """``return_lse``: the output is unchanged, and the log-sum-exp equals the fp32 reference's on the same
    inputs. The kernel's scores are fp32 sums of exact products of the same values (IEEE dots for fp32, fp32
    accumulation otherwise), so the two differ by fp32 summation error only: 1e-4 absolute at these sizes. A
    row without a valid slot gives -inf, split or not."""
    from fvkv import reference
    from fvkv.kernels.pool_attention import pool_attention

    q, k, v, slot_valid, clean = make_inputs(B, H, Nq, P, N, D, dtype, device, seed)
    slot_valid[0] = False  # an empty row
    _poison(k, slot_valid, N, float("nan"))
    _, want = reference.pool_attention(*(t.float() for t in clean), slot_valid, N, scale, return_lse=True)
    for s in (1, 3):
        plain = pool_attention(q, k, v, slot_valid, N, scale, _splits=s)
        out, lse = pool_attention(q, k, v, slot_valid, N, scale, return_lse=True, _splits=s)
        assert torch.equal(out, plain), f"splits={s}: return_lse changed the output"
        assert lse.dtype == torch.float32 and lse.shape == (B, H, Nq), (lse.dtype, lse.shape)
        assert torch.equal(lse[0].cpu(), torch.full((H, Nq), float("-inf"))), f"splits={s}: empty row"
        err = (lse[1:].cpu() - want[1:].cpu()).abs().max().item()
        assert err <= 1e-4, f"splits={s}: lse error {err:.3g}"


def check_lse_merge(device, dtype="bf16", seed=6):
    """Attention over two pools merged by their log-sum-exps equals attention over both (what LingBot-Map's
    tiers do): within the same bound as one call, against the fp32 reference over the concatenated keys."""
    from fvkv.kernels.pool_attention import pool_attention

    B, H, Nq, D = 2, 2, 11, 32
    qa, ka, va, valid_a, clean_a = make_inputs(B, H, Nq, 3, 9, D, dtype, device, seed)
    _, kb, vb, valid_b, clean_b = make_inputs(B, H, Nq, 1, 23, D, dtype, device, seed + 1, valid="all")
    outs, lses = zip(
        pool_attention(qa, ka, va, valid_a, 9, return_lse=True),
        pool_attention(qa, kb, vb, valid_b, 23, return_lse=True),
    )
    top = torch.maximum(*lses)
    weights = [torch.exp(lse - top)[..., None] for lse in lses]
    merged = (sum(w * o.float() for w, o in zip(weights, outs)) / sum(weights)).to(qa.dtype)
    # the same keys as one pool of slots of 1 token: slots valid where their token is
    keys = torch.cat([clean_a[1], clean_b[1]], dim=2)
    values = torch.cat([clean_a[2], clean_b[2]], dim=2)
    token_valid = torch.cat([valid_a.repeat_interleave(9, dim=1), valid_b.repeat_interleave(23, dim=1)], dim=1)
    assert_close_to_reference(merged, (clean_a[0], keys, values), token_valid, 1, what="lse merge")


def check_split_heuristic(device):
    """Auto splits on the interpreter's nominal 8 SMs: a small grid is split, a big one is not."""
    from fvkv.kernels.pool_attention import num_splits, pool_attention, sm_count

    assert sm_count(torch.device(device)) == 8
    assert num_splits(2, 6, 8) > 1 and num_splits(256, 6, 8) == 1
    q, k, v, slot_valid, clean = make_inputs(1, 1, 7, 6, 9, 16, "bf16", device, seed=4)  # 1 program: splits
    out = pool_attention(q, k, v, slot_valid, 9)
    assert_close_to_reference(out, clean, slot_valid, 9, what="auto splits")


def check_rejects(device):
    from fvkv.kernels.pool_attention import pool_attention

    q = torch.zeros(2, 3, 5, 16, device=device)
    k = torch.zeros(2, 3, 12, 16, device=device)
    sv = torch.ones(2, 3, dtype=torch.bool, device=device)
    cases = (
        (lambda: pool_attention(q[0], k, k, sv, 4), "q must have 4 dimensions"),
        (lambda: pool_attention(q.long(), k, k, sv, 4), "q must have dtype"),
        (lambda: pool_attention(q, k.half(), k, sv, 4), "k must have dtype"),
        (lambda: pool_attention(q, k, k[:, :, :8], sv, 4), "v must have the shape of k"),
        (lambda: pool_attention(q, k[:, :2], k[:, :2], sv, 4), "k must have shape"),
        (lambda: pool_attention(q, k, k, sv, 5), "tokens_per_slot=5"),
        (lambda: pool_attention(q, k, k, sv, 0), "tokens_per_slot must be >= 1, got 0"),
        (lambda: pool_attention(q, k, k, sv.int(), 4), "slot_valid must have dtype"),
        (lambda: pool_attention(q, k, k, sv[:, :2], 4), "slot_valid must have shape"),
        (
            lambda: pool_attention(
                torch.zeros(1, 1, 2, 512, device=device),
                torch.zeros(1, 1, 4, 512, device=device),
                torch.zeros(1, 1, 4, 512, device=device),
                sv[:1, :1],
                4,
            ),
            "head dim",
        ),
    )
    for fn, match in cases:
        try:
            fn()
        except ValueError as err:
            assert match in str(err), f"{err!r} does not mention {match!r}"
        else:
            raise AssertionError(f"expected a ValueError mentioning {match!r}")


def check_ops_dispatch(device, backend):
    from fvkv import ops

    q, k, v, slot_valid, clean = make_inputs(2, 2, 13, 4, 19, 64, "bf16", device, seed=5, layout="pool-slice")
    out = ops.pool_attention(q, k, v, slot_valid, 19, backend=backend)
    assert_close_to_reference(out, clean, slot_valid, 19, what=f"ops backend={backend}")
    slot_valid[0] = False
    try:
        ops.pool_attention(q, k, v, slot_valid, 19, backend=backend)
    except ValueError as err:
        assert "slot_valid" in str(err) and "[0]" in str(err), err
    else:
        raise AssertionError("a batch row without a valid slot must raise (eager call, no capture)")


def check_compile(device, backend):
    """fullgraph compile (a graph break raises) of ops.pool_attention on a strided pool view."""
    from fvkv import ops

    q, k, v, slot_valid, clean = make_inputs(2, 2, 13, 3, 17, 32, "bf16", device, seed=6, layout="pool-slice")

    def layer(q, k, v, slot_valid):
        return ops.pool_attention(q * 1.0, k, v, slot_valid, 17, backend="triton") + 0.0

    compiled = torch.compile(layer, backend=backend, fullgraph=True)
    got = compiled(q, k, v, slot_valid)
    want = layer(q, k, v, slot_valid)
    assert torch.equal(got, want)
    assert_close_to_reference(got, clean, slot_valid, 17, what="compiled")


def check_opcheck(device):
    from fvkv.kernels import pool_attention as mod  # noqa: F401 - registers the custom op

    q, k, v, slot_valid, _ = make_inputs(1, 2, 5, 3, 7, 16, "fp32", device, seed=7)
    for splits in (1, 2):
        torch.library.opcheck(torch.ops.fvkv.pool_attention.default, (q, k, v, slot_valid, 7, 0.25, splits))


def check_meta_only(device):
    from fvkv.kernels.pool_attention import pool_attention

    m = "meta"
    q = torch.empty(1, 16, 1041, 64, dtype=torch.bfloat16, device=m)
    k = torch.empty(1, 16, 26 * 1041, 64, dtype=torch.bfloat16, device=m)
    out = pool_attention(q, k, k, torch.empty(1, 26, dtype=torch.bool, device=m), 1041)
    assert out.shape == q.shape and out.dtype == q.dtype and out.device.type == "meta"


# -- GPU-only checks ------------------------------------------------------------------------------------------
def check_cuda_graph(device, B, valid):
    """ops.pool_attention captured in a CUDA graph with sync-debug 'error': replays follow new q and slot_valid."""
    from fvkv import ops

    H, Nq, P, N, D = 16, 1041, 26, 1041, 64
    q, k, v, slot_valid, _ = make_inputs(B, H, Nq, P, N, D, "bf16", device, seed=8, valid="all")
    ops.pool_attention(q, k, v, slot_valid, N)  # compile the kernels outside the capture
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    torch.cuda.set_sync_debug_mode("error")
    try:
        with torch.cuda.graph(graph):
            out = ops.pool_attention(q, k, v, slot_valid, N)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    gen = torch.Generator().manual_seed(9)
    for trial in range(3):
        q.copy_(torch.randn(q.shape, generator=gen).to(q.dtype))
        slot_valid.copy_(_slot_valid(B, P, gen, valid if trial else "all"))
        graph.replay()
        want = ops.pool_attention(q, k, v, slot_valid, N, backend="triton")
        assert torch.equal(out, want), f"trial {trial}: the replay differs from the eager call"
        assert_close_to_reference(out, (q, k, v), slot_valid, N, what=f"replay {trial}")


def check_compile_reduce_overhead(device):
    """torch.compile(mode='reduce-overhead') (CUDA graphs by inductor) equals the eager op."""
    from fvkv import ops

    N = 1041
    q, k, v, slot_valid, _ = make_inputs(1, 16, 1041, 26, N, 64, "bf16", device, seed=10, valid="prefix")

    def layer(q, k, v, slot_valid):
        return ops.pool_attention(q, k, v, slot_valid, N)

    compiled = torch.compile(layer, mode="reduce-overhead", fullgraph=True)
    for _ in range(3):  # warm-up, record, replay
        got = compiled(q, k, v, slot_valid).clone()
    assert torch.equal(got, ops.pool_attention(q, k, v, slot_valid, N, backend="triton"))


def check_empty_slots_cost_nothing(device, B):
    """Half the slots empty takes at most 0.75x the time of a full pool (ideal 0.5x), in CUDA-graph replays."""
    from fvkv.kernels.pool_attention import pool_attention

    H, Nq, P, N, D = 16, 1041, 26, 1041, 64
    q, k, v, full, _ = make_inputs(B, H, Nq, P, N, D, "bf16", device, seed=11, valid="all")
    half = full.clone()
    half[:, 1::2] = False

    def replay_ms(slot_valid):
        pool_attention(q, k, v, slot_valid, N)
        torch.cuda.synchronize()
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            for _ in range(10):
                pool_attention(q, k, v, slot_valid, N)
        times = []
        for _ in range(5):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            graph.replay()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 10)
        return sorted(times)[2]

    t_full, t_half = replay_ms(full), replay_ms(half)
    assert t_half <= 0.75 * t_full, f"half-empty {t_half:.3f} ms vs full {t_full:.3f} ms"


# -- CPU cases (interpreter, 16 x 16 tiles) ------------------------------------------------------------------
SMALL = {  # (B, H, Nq, P, N, D): odd query counts and slot sizes; N < 16, N = 32 (no tail), N = 37 (2 + tail)
    "Nq5-N7-D16": (2, 3, 5, 3, 7, 16),
    "Nq37-N13-D32": (2, 3, 37, 5, 13, 32),
    "Nq21-N37-D64": (2, 3, 21, 4, 37, 64),
    "Nq17-N32-D48": (1, 2, 17, 3, 32, 48),
}
for dt in DTYPES:
    for name, (B, H, Nq, P, N, D) in SMALL.items():
        CASES.add_cpu(
            f"{dt}-{name}",
            check_against_reference,
            device="cpu",
            B=B,
            H=H,
            Nq=Nq,
            P=P,
            N=N,
            D=D,
            dtype=dt,
            splits=(0, 1, 2, P),
        )
CASES.add_cpu(
    "bf16-all-valid",
    check_against_reference,
    device="cpu",
    B=2,
    H=3,
    Nq=19,
    P=3,
    N=11,
    D=32,
    dtype="bf16",
    valid="all",
    splits=(1, 3),
)
CASES.add_cpu(
    "bf16-prefix-valid",
    check_against_reference,
    device="cpu",
    B=2,
    H=2,
    Nq=9,
    P=5,
    N=9,
    D=32,
    dtype="bf16",
    valid="prefix",
    splits=(1, 2),
)
for layout in ("pool-slice", "token-major", "strided-d"):
    CASES.add_cpu(
        f"bf16-{layout}",
        check_against_reference,
        device="cpu",
        B=2,
        H=3,
        Nq=11,
        P=4,
        N=13,
        D=32,
        dtype="bf16",
        layout=layout,
        splits=(1, 2),
    )
CASES.add_cpu(
    "fp32-qkv-query-scale",
    check_against_reference,
    device="cpu",
    B=2,
    H=2,
    Nq=10,
    P=3,
    N=21,
    D=32,
    dtype="fp32",
    q_layout="qkv",
    scale=0.3,
    splits=(1, 3),
)
for scale in (-0.4, 0.0):  # a negative scale negates q in the kernel; zero: a uniform average
    CASES.add_cpu(
        f"fp32-scale{scale}",
        check_against_reference,
        device="cpu",
        B=2,
        H=2,
        Nq=7,
        P=3,
        N=19,
        D=16,
        dtype="fp32",
        scale=scale,
        splits=(1, 2),
    )
CASES.add_cpu("tail-in-loop", check_tail_in_loop, device="cpu")
CASES.add_cpu("empty-row-zeros", check_empty_row, device="cpu")
CASES.add_cpu("split-heuristic", check_split_heuristic, device="cpu")
for dt in DTYPES:
    CASES.add_cpu(f"lse-{dt}", check_lse, device="cpu", dtype=dt)
CASES.add_cpu("lse-negative-scale", check_lse, device="cpu", dtype="fp32", scale=-0.3)
CASES.add_cpu("lse-merge", check_lse_merge, device="cpu")

# -- GPU cases: StreamVGGT's global attention (H=16, N=Nq=1041, D=64, P=26 slots), bf16 --------------------
SVGGT = {"H": 16, "Nq": 1041, "P": 26, "N": 1041, "D": 64}
for B in (1, 4):
    for valid in ("all", "random", "prefix"):
        CASES.add_gpu(
            f"streamvggt-B{B}-{valid}",
            check_against_reference,
            device="cuda",
            B=B,
            **SVGGT,
            dtype="bf16",
            valid=valid,
            splits=(0, 1, 4),
        )
for layout in ("pool-slice", "token-major"):
    CASES.add_gpu(
        f"streamvggt-{layout}",
        check_against_reference,
        device="cuda",
        B=2,
        **SVGGT,
        dtype="bf16",
        layout=layout,
        splits=(0, 3),
    )
for dt in DTYPES:
    for D in (32, 64, 128):
        CASES.add_gpu(
            f"{dt}-D{D}",
            check_against_reference,
            device="cuda",
            B=2,
            H=4,
            Nq=300,
            P=6,
            N=257,
            D=D,
            dtype=dt,
            splits=(0, 1, 3),
        )
CASES.add_gpu(
    "bf16-D256",
    check_against_reference,
    device="cuda",
    B=1,
    H=2,
    Nq=200,
    P=5,
    N=129,
    D=256,
    dtype="bf16",
    splits=(0, 2),
)
CASES.add_gpu(
    "fp16-D48-strided-d",
    check_against_reference,
    device="cuda",
    B=2,
    H=3,
    Nq=77,
    P=4,
    N=61,
    D=48,
    dtype="fp16",
    layout="strided-d",
    splits=(1, 2),
)
CASES.add_gpu(
    "fp32-qkv-query-scale",
    check_against_reference,
    device="cuda",
    B=2,
    H=2,
    Nq=100,
    P=3,
    N=121,
    D=64,
    dtype="fp32",
    q_layout="qkv",
    scale=0.3,
    splits=(1, 3),
)
CASES.add_gpu(
    "bf16-scale-0.4",
    check_against_reference,
    device="cuda",
    B=1,
    H=2,
    Nq=100,
    P=3,
    N=121,
    D=64,
    dtype="bf16",
    scale=-0.4,
    splits=(1, 2),
)
CASES.add_gpu("tail-in-loop", check_tail_in_loop, device="cuda")
CASES.add_gpu("empty-row-zeros", check_empty_row, device="cuda")
for dt in DTYPES:
    CASES.add_gpu(f"lse-{dt}", check_lse, device="cuda", dtype=dt)
CASES.add_gpu("lse-merge", check_lse_merge, device="cuda")
CASES.add_gpu("lse-streamvggt-shape", check_lse, device="cuda", dtype="bf16", B=1, H=16, Nq=1041, P=26, N=1041, D=64)
for B in (1, 2):
    CASES.add_gpu(f"cuda-graph-B{B}", check_cuda_graph, device="cuda", B=B, valid="random")
CASES.add_gpu("cuda-graph-prefix", check_cuda_graph, device="cuda", B=1, valid="prefix")
CASES.add_gpu("compile-reduce-overhead", check_compile_reduce_overhead, device="cuda")
for B in (1, 4):
    CASES.add_gpu(f"empty-slots-cost-nothing-B{B}", check_empty_slots_cost_nothing, device="cuda", B=B)

CASES.add_op_contract(
    ops_dispatch=check_ops_dispatch,
    compile=check_compile,
    opcheck=check_opcheck,
    meta_only=check_meta_only,
    rejects=check_rejects,
)

test_interpreter, test_gpu = CASES.pytest_tests()


# -- plain tests (no Triton needed): the torch backend and the ops boundary --------------------------------------
def _key_mask_by_hand(slot_valid: torch.Tensor, tokens_per_slot: int) -> torch.Tensor:
    """[B, 1, 1, P*N] key mask built token by token: key j belongs to slot j // N (no repeat_interleave)."""
    B, P = slot_valid.shape
    mask = torch.zeros(B, 1, 1, P * tokens_per_slot, dtype=torch.bool)
    for b in range(B):
        for j in range(P * tokens_per_slot):
            mask[b, 0, 0, j] = bool(slot_valid[b, j // tokens_per_slot])
    return mask


def _attention_over_valid_keys(q, k, v, slot_valid, tokens_per_slot, scale=None):
    """Softmax attention in float64 over the keys of valid slots only, gathered by index: no mask at all."""
    B, H, Nq, D = q.shape
    scale = D**-0.5 if scale is None else scale
    out = torch.empty(B, H, Nq, D, dtype=torch.float64)
    for b in range(B):
        keep = [j for j in range(k.shape[2]) if bool(slot_valid[b, j // tokens_per_slot])]
        kb, vb = k[b][:, keep].double(), v[b][:, keep].double()
        weights = torch.softmax(q[b].double() @ kb.transpose(-1, -2) * scale, dim=-1)
        out[b] = weights @ vb
    return out


def test_torch_backend_equals_sdpa_with_the_mask():
    import torch.nn.functional as F

    from fvkv import ops

    for dtype in ("fp32", "bf16"):
        q, k, v, slot_valid, (q0, k0, v0) = make_inputs(2, 3, 9, 4, 7, 16, dtype, seed=12)
        assert not slot_valid.all() and slot_valid.any(dim=1).all()  # some slots empty, none of the rows
        mask = _key_mask_by_hand(slot_valid, 7)
        want = F.scaled_dot_product_attention(q0, k0, v0, attn_mask=mask)
        got = ops.pool_attention(q0, k0, v0, slot_valid, 7, backend="torch")
        assert torch.equal(got, want), dtype
        want = F.scaled_dot_product_attention(q0, k0, v0, attn_mask=mask, scale=0.2)
        assert torch.equal(ops.pool_attention(q0, k0, v0, slot_valid, 7, 0.2, backend="torch"), want)
        # An oracle that shares nothing with the code under test: the valid keys gathered, a float64 softmax.
        tol = {"fp32": 1e-5, "bf16": 2e-2}[dtype]
        for scale in (None, 0.2):
            ref = _attention_over_valid_keys(q0, k0, v0, slot_valid, 7, scale)
            got = ops.pool_attention(q0, k0, v0, slot_valid, 7, scale, backend="torch").double()
            torch.testing.assert_close(got, ref, rtol=0, atol=tol, msg=f"{dtype} scale={scale}")


def test_torch_path_gives_zeros_for_a_row_without_a_valid_slot_whatever_sdpa_returns(monkeypatch):
    """The CPU SDPA happens to return 0 for a fully masked row, other backends NaN: the reference gives 0 either way."""
    import torch.nn.functional as F

    from fvkv import reference

    q, _, _, _, (q0, k0, v0) = make_inputs(2, 3, 5, 4, 7, 16, "fp32", seed=3)
    slot_valid = torch.tensor([[True, False, True, False], [False, False, False, False]])
    real = F.scaled_dot_product_attention

    def nan_where_nothing_is_valid(q, k, v, attn_mask=None, **kwargs):
        out = real(q, k, v, attn_mask=attn_mask, **kwargs)
        return torch.where(attn_mask.any(dim=-1, keepdim=True), out, float("nan"))

    monkeypatch.setattr(F, "scaled_dot_product_attention", nan_where_nothing_is_valid)
    out = reference.pool_attention(q0, k0, v0, slot_valid, 7)
    assert torch.equal(out[1], torch.zeros_like(out[1]))
    ref = _attention_over_valid_keys(q0[:1], k0[:1], v0[:1], slot_valid[:1], 7)
    torch.testing.assert_close(out[:1].double(), ref, rtol=0, atol=1e-5)


def test_ops_rejects_naming_the_argument():
    from fvkv import ops

    q = torch.zeros(2, 3, 5, 16)
    k = torch.zeros(2, 3, 12, 16)
    sv = torch.ones(2, 3, dtype=torch.bool)
    cases = (
        ((q[0], k, k, sv, 4), {}, ValueError, "q must have 4 dimensions"),
        ((q.int(), k, k, sv, 4), {}, ValueError, "q must have dtype"),
        ((q, k.double(), k, sv, 4), {}, ValueError, "k must have dtype"),
        ((q, k, k.half(), sv, 4), {}, ValueError, "v must have dtype"),
        ((q, k[:, :, :, :8], k, sv, 4), {}, ValueError, "k must have shape [2, 3, *, 16]"),
        ((q, k, k[:, :, :8], sv, 4), {}, ValueError, "v must have the shape of k"),
        ((q, k, k, sv, 5), {}, ValueError, "tokens_per_slot=5"),
        ((q, k, k, sv, 0), {}, ValueError, "tokens_per_slot must be >= 1"),
        ((q, k, k, sv, 4.0), {}, TypeError, "tokens_per_slot must be an int"),
        ((q, k, k, sv.float(), 4), {}, ValueError, "slot_valid must have dtype"),
        ((q, k, k, sv[:, :2], 4), {}, ValueError, "slot_valid must have shape [2, 3]"),
        ((q, k, k, sv, 4, "x"), {}, TypeError, "scale must be a float"),
        ((q, k, k, sv, 4, float("nan")), {}, ValueError, "scale must be finite"),
        ((q, k, k, sv, 4), {"backend": "cuda"}, ValueError, "backend must be one of"),
        (
            (q, k, k, torch.tensor([[True, False, False], [False, False, False]]), 4),
            {},
            ValueError,
            "slot_valid: batch rows [1] have no valid slot",
        ),
    )
    for args, kwargs, err, match in cases:
        with pytest.raises(err) as info:
            ops.pool_attention(*args, **kwargs)
        assert match in str(info.value), (match, str(info.value))
    # Meta tensors: the no-valid-slot check would need data, so it is skipped.
    m = [t.to("meta") for t in (q, k, k)]
    out = ops.pool_attention(*m, torch.zeros(2, 3, dtype=torch.bool, device="meta"), 4, backend="torch")
    assert out.shape == q.shape


def test_ops_pool_attention_is_exported():
    from fvkv import ops

    assert "pool_attention" in ops.__all__


def test_split_heuristic_at_streamvggt_shapes():
    """Shapes only: at StreamVGGT's shapes on 132 SMs the rule picks the 2026-12-21 H200 sweep's best split counts
    (7 at 2 streams, 4 at 4, 2 at 8; at 1 stream 7 and 9 were level, 8 lies between), and never more splits than
    the pool's slots allow (three slots a split) or MAX_SPLITS."""
    pytest.importorskip("triton")
    from fvkv.kernels.pool_attention import MAX_SPLITS, num_splits

    tiles = -(-1041 // 128)
    assert [num_splits(tiles * 16 * B, 26, 132) for B in (1, 2, 4, 8)] == [8, 7, 4, 2]
    assert num_splits(tiles * 16 * 32, 26, 132) == 1  # a grid of many waves is not split
    assert num_splits(1, 26, 132) == 8 and num_splits(1, 1, 132) == 1 and num_splits(1, 5, 132) == 1
    for programs in range(1, 300, 7):
        for slots in (1, 3, 26, 40, 100):
            assert 1 <= num_splits(programs, slots, 132) <= max(1, min(slots // 3, MAX_SPLITS))


if __name__ == "__main__":
    sys.exit(CASES.main())
