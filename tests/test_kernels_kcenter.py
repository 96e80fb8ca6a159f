"""Triton greedy_kcenter against the torch reference: selections must be bit-identical.

Instances are built to exercise the tie rules: duplicate prototypes (equal distance rows) and distances
quantised to a few levels (many equal coverages), random distinct tie keys (negative ones included),
``valid`` masks that leave fewer than ``k`` candidates (the ``-1`` fill), and ``forced`` reserves.
Besides equality with the reference, each selection is checked for the k-center invariants.
"""

import sys

import torch

try:  # under pytest (tests/ is a package)
    from tests.test_kernels_harness import CaseSet
except ImportError:  # run as a script: python tests/test_kernels_kcenter.py
    from test_kernels_harness import CaseSet

CASES = CaseSet(__file__)


def make_instance(
    G, C, seed, *, kind="dup", p_valid=0.75, p_forced=0.0, tie="perm", device="cpu", dist_dtype=torch.float32
):
    """A random k-center instance: ``(dist, start, valid, tie_key, forced)`` (optional parts None)."""
    gen = torch.Generator().manual_seed(seed)
    if kind == "dup":  # cosine distances of prototypes, a third of them duplicated
        protos = torch.nn.functional.normalize(torch.randn(G, C, 8, generator=gen), dim=-1)
        n_dup = C // 3
        if n_dup:
            src = torch.randint(0, C, (G, n_dup), generator=gen)
            dst = torch.randint(0, C, (G, n_dup), generator=gen)
            protos[torch.arange(G)[:, None], dst] = protos[torch.arange(G)[:, None], src]
        dist = 1.0 - protos @ protos.transpose(1, 2)
    elif kind == "levels":  # four distance levels: ties everywhere
        q = torch.randint(0, 4, (G, C, C), generator=gen).float() / 4
        dist = torch.minimum(q, q.transpose(1, 2))
    else:
        raise ValueError(kind)
    valid = torch.rand(G, C, generator=gen) < p_valid if p_valid < 1 else None
    start = torch.randint(0, C, (G,), generator=gen)
    if valid is not None:
        valid[torch.arange(G), start] = True
    if tie == "perm":
        tie_key = torch.stack([torch.randperm(C, generator=gen) for _ in range(G)]) * 3 - C
    elif tie == "perm32":
        tie_key = (torch.stack([torch.randperm(C, generator=gen) for _ in range(G)]) * 3 - C).int()
    elif tie == "expanded":  # the reference's default, as a stride-0 view
        tie_key = torch.arange(C - 1, -1, -1).expand(G, C)
    else:
        tie_key = None
    forced = None
    if p_forced:
        forced = torch.rand(G, C, generator=gen) < p_forced
        if valid is not None:
            forced &= valid
    dist = dist.to(dist_dtype)

    def dev(t):
        return None if t is None else t.to(device)

    return dev(dist), dev(start), dev(valid), dev(tie_key), dev(forced)


def assert_kcenter_invariants(sel, k, start, valid, C):
    G = sel.shape[0]
    assert sel.shape == (G, k) and sel.dtype == torch.long
    assert torch.equal(sel[:, 0], start.long())
    n_valid = torch.full((G,), C) if valid is None else valid.sum(dim=1).cpu()
    for g, row in enumerate(sel.cpu().tolist()):
        expect = min(k, int(n_valid[g]))
        chosen, fill = row[:expect], row[expect:]
        assert all(0 <= c < C for c in chosen) and len(set(chosen)) == expect, f"group {g}: {row}"
        assert all(c == -1 for c in fill), f"group {g}: -1 fill expected after {expect} picks: {row}"
        if valid is not None:
            assert all(bool(valid[g, c]) for c in chosen), f"group {g} picked an invalid candidate: {row}"


def check_parity(device, G, C, ks, seeds, **instance):
    from fvkv import reference
    from fvkv.kernels.kcenter import greedy_kcenter

    for seed in seeds:
        dist, start, valid, tie_key, forced = make_instance(G, C, seed, device=device, **instance)
        for k in ks:
            got = greedy_kcenter(dist, k, start, valid, tie_key, forced)
            want = reference.greedy_kcenter(dist, k, start, valid, tie_key, forced)
            assert torch.equal(got, want), (
                f"seed {seed} k {k}: selections differ\nkernel    {got.tolist()}\nreference {want.tolist()}"
            )
            assert_kcenter_invariants(got, k, start, valid, C)


def check_forced_first(device):
    """Forced candidates come right after start, in ascending key order, then farthest-first."""
    from fvkv.kernels.kcenter import greedy_kcenter

    C = 9
    dist = torch.rand(1, C, C, generator=torch.Generator().manual_seed(1))
    dist = (dist + dist.transpose(1, 2)).to(device)
    forced = torch.zeros(1, C, dtype=torch.bool)
    forced[0, [2, 7, 5]] = True
    tie_key = torch.tensor([[8, 7, 6, 5, 4, 3, 2, 1, 0]])
    sel = greedy_kcenter(dist, 6, torch.tensor([4], device=device), None, tie_key.to(device), forced.to(device))
    assert sel[0, :4].tolist() == [4, 7, 5, 2], sel.tolist()


def check_ties_to_smallest_key(device):
    """All coverages equal: picks follow ascending tie key (here the reverse index)."""
    from fvkv.kernels.kcenter import greedy_kcenter

    C = 7
    dist = torch.ones(2, C, C, device=device)
    tie_key = torch.arange(C - 1, -1, -1, device=device).expand(2, C)
    sel = greedy_kcenter(dist, C, torch.tensor([3, 0], device=device), None, tie_key)
    assert sel.tolist() == [[3, 6, 5, 4, 2, 1, 0], [0, 6, 5, 4, 3, 2, 1]]
    sel = greedy_kcenter(dist, 4, torch.tensor([3, 0], device=device))  # default key: the index
    assert sel.tolist() == [[3, 0, 1, 2], [0, 1, 2, 3]]


def check_ops_dispatch(device, backend):
    from fvkv import ops, reference

    dist, start, valid, tie_key, forced = make_instance(3, 11, 2, p_forced=0.2, device=device)
    got = ops.greedy_kcenter(dist, 6, start, valid, tie_key, forced, backend=backend)
    assert torch.equal(got, reference.greedy_kcenter(dist, 6, start, valid, tie_key, forced))


def check_compile(device, backend):
    from fvkv.kernels.kcenter import greedy_kcenter

    dist, start, valid, tie_key, forced = make_instance(4, 13, 3, p_forced=0.2, device=device)

    def step(dist, start, valid, tie_key, forced):
        return greedy_kcenter(dist, 12, start, valid, tie_key, forced)

    got = torch.compile(step, backend=backend, fullgraph=True)(dist, start, valid, tie_key, forced)
    assert torch.equal(got, step(dist, start, valid, tie_key, forced))


def check_opcheck(device):
    from fvkv.kernels import kcenter as mod  # noqa: F401 - registers the custom op

    dist, start, valid, tie_key, forced = make_instance(2, 6, 4, p_forced=0.3, device=device)
    torch.library.opcheck(torch.ops.fvkv.greedy_kcenter.default, (dist, 4, start, valid, tie_key, forced))
    torch.library.opcheck(torch.ops.fvkv.greedy_kcenter.default, (dist, 3, start, None, None, None))


def check_meta_only(device):
    from fvkv.kernels.kcenter import greedy_kcenter

    m = "meta"
    sel = greedy_kcenter(
        torch.empty(96, 25, 25, device=m),
        24,
        torch.empty(96, dtype=torch.long, device=m),
        torch.empty(96, 25, dtype=torch.bool, device=m),
        torch.empty(96, 25, dtype=torch.long, device=m),
    )
    assert sel.shape == (96, 24) and sel.dtype == torch.long


def check_rejects(device):
    """Bad input raises naming the argument: the launcher for what would leave its tensors, ops for the rest."""
    from functools import partial

    from fvkv import ops
    from fvkv.kernels.kcenter import greedy_kcenter

    via_ops = partial(ops.greedy_kcenter, backend="triton")  # ops validates dtypes before it dispatches
    dist = torch.zeros(2, 4, 4, device=device)
    start = torch.zeros(2, dtype=torch.long, device=device)
    cases = (
        (greedy_kcenter, (torch.zeros(2, 4, 3, device=device), 2, start), ValueError, "square"),
        (greedy_kcenter, (torch.zeros(2, 1025, 1025, device=device), 2, start), ValueError, "candidates"),
        (greedy_kcenter, (dist, 0, start), ValueError, "k must be >= 1"),
        (greedy_kcenter, (dist, 2.0, start), TypeError, "k must be an int"),
        (greedy_kcenter, (dist, 2, start[:1]), ValueError, "start must have shape"),
        (via_ops, (dist, 2, start.float()), ValueError, "dtype"),
        (greedy_kcenter, (dist, 2, start, torch.ones(2, 3, dtype=torch.bool, device=device)), ValueError, "valid must"),
        (via_ops, (dist, 2, start, None, torch.zeros(2, 4, device=device)), ValueError, "tie_key"),
    )
    for fn, args, error, match in cases:
        try:
            fn(*args)
        except error as err:
            assert match in str(err), f"{err!r} does not mention {match!r}"
        else:
            raise AssertionError(f"expected {error.__name__} mentioning {match!r}")


def check_no_sync_and_graph(device, B, M):
    from fvkv import reference
    from fvkv.kernels.kcenter import greedy_kcenter

    G, C = 24 * B, M + 1
    dist, start, valid, tie_key, forced = make_instance(G, C, 5, p_forced=0.1, device=device)
    greedy_kcenter(dist, M, start, valid, tie_key, forced)
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            sel = greedy_kcenter(dist, M, start, valid, tie_key, forced)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    for seed in range(6, 9):
        new = make_instance(G, C, seed, p_forced=0.1, device=device)
        for static, fresh in zip((dist, start, valid, tie_key, forced), new):
            static.copy_(fresh)
        graph.replay()
        assert torch.equal(sel, reference.greedy_kcenter(dist, M, start, valid, tie_key, forced))


# -- CPU cases: G <= 7, C <= 33 (plus one C = 128), deliberate ties ------------------------------------------
CASES.add_cpu("dup-valid-perm", check_parity, device="cpu", G=7, C=33, ks=(1, 5, 24, 33, 36), seeds=(0, 1))
CASES.add_cpu("levels-valid-perm", check_parity, device="cpu", G=7, C=33, ks=(5, 24), seeds=(2, 3), kind="levels")
CASES.add_cpu(
    "levels-forced-perm32",
    check_parity,
    device="cpu",
    G=7,
    C=33,
    ks=(4, 24, 34),
    seeds=(4, 5),
    kind="levels",
    p_forced=0.25,
    tie="perm32",
)
CASES.add_cpu(
    "dup-forced-allvalid", check_parity, device="cpu", G=5, C=17, ks=(16,), seeds=(6, 7), p_valid=1.0, p_forced=0.3
)
CASES.add_cpu(
    "levels-default-key",
    check_parity,
    device="cpu",
    G=6,
    C=25,
    ks=(24,),
    seeds=(8,),
    kind="levels",
    p_valid=0.9,
    tie=None,
)
CASES.add_cpu(
    "levels-expanded-key-fp16",
    check_parity,
    device="cpu",
    G=6,
    C=25,
    ks=(24,),
    seeds=(9,),
    kind="levels",
    tie="expanded",
    dist_dtype=torch.float16,
)
CASES.add_cpu(
    "sparse-valid-fewer-than-k",
    check_parity,
    device="cpu",
    G=7,
    C=33,
    ks=(24,),
    seeds=(10, 11),
    p_valid=0.3,
    p_forced=0.2,
)
CASES.add_cpu("tiny-C1-C2", check_parity, device="cpu", G=3, C=1, ks=(1, 3), seeds=(12,))
CASES.add_cpu("tiny-C2", check_parity, device="cpu", G=3, C=2, ks=(1, 2, 3), seeds=(13,), kind="levels", p_forced=0.5)
CASES.add_cpu("C128", check_parity, device="cpu", G=2, C=128, ks=(20,), seeds=(14,), kind="levels", p_forced=0.05)
CASES.add_cpu("forced-first", check_forced_first, device="cpu")
CASES.add_cpu("ties-to-smallest-key", check_ties_to_smallest_key, device="cpu")

# -- GPU cases: G = 24 layers x batch, C = M + 1 candidates, k = M; recent-K reserve as forced ----------------
for B in (1, 4):
    for M in (12, 16, 24):
        seeds = tuple(range(100 * M + B, 100 * M + B + 20))
        CASES.add_gpu(f"dup-B{B}-M{M}", check_parity, device="cuda", G=24 * B, C=M + 1, ks=(M,), seeds=seeds)
        CASES.add_gpu(
            f"levels-forced-B{B}-M{M}",
            check_parity,
            device="cuda",
            G=24 * B,
            C=M + 1,
            ks=(M, M - 4),
            seeds=seeds,
            kind="levels",
            p_forced=0.2,
        )
        CASES.add_gpu(
            f"warmup-valid-B{B}-M{M}",
            check_parity,
            device="cuda",
            G=24 * B,
            C=M + 1,
            ks=(M,),
            seeds=seeds,
            p_valid=0.5,
            tie=None,
        )
    CASES.add_gpu(f"no-sync-cuda-graph-B{B}", check_no_sync_and_graph, device="cuda", B=B, M=24)
CASES.add_gpu(
    "C64-C128", check_parity, device="cuda", G=24, C=128, ks=(64, 127), seeds=(1, 2), kind="levels", p_forced=0.05
)
CASES.add_gpu("C1024", check_parity, device="cuda", G=4, C=1024, ks=(40,), seeds=(3,), kind="levels")
CASES.add_gpu("forced-first", check_forced_first, device="cuda")
CASES.add_gpu("ties-to-smallest-key", check_ties_to_smallest_key, device="cuda")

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
