"""Kernel microbenchmarks at StreamVGGT shapes: torch reference (eager), torch.compile'd reference, Triton.

Each op is one function registered with ``@bench("name")`` that builds its inputs and returns an
:class:`OpBench`: one zero-argument callable per provider, the bytes one call must move (for the
bandwidth-bound ops) and whether the outputs can be cross-checked. Adding an op or a provider is one more
such function. Every callable goes through public entry points only: the kernels' launchers, the
references, :class:`fvkv.FrameKVCache`'s ``update`` (with ``restart_frame``), and
:class:`fvkv.cache.FrameSelector`, the selection step ``end_frame`` runs after its host-side checks.

Timing is ``triton.testing.do_bench`` (L2 flushed between runs; median and 20/80 % quantiles). GB/s is
bytes moved / median time; the ceiling is a device-to-device ``copy_`` moving the same number of bytes,
measured in the same run, plus one large copy. Rows go to
``benchmarks/results/kernels_<gpu>_<date>.csv`` tagged with GPU, torch, triton, CUDA and date;
``--plot`` also writes a PNG next to it. Unattended run: ``python benchmarks/bench_kernels.py --plot``
(``--budget-s`` caps the torch.compile warm-ups, which dominate its run time).

``--device cpu --small`` is a smoke test of the script itself (Triton interpreter, wall-clock timer).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_retention_flags, environment, results_path, retention_of, write_csv  # noqa: E402

from fvkv.options import RetentionOptions  # noqa: E402

PROVIDERS = ("torch", "torch.compile", "triton", "torch-graph", "triton-graph")
COLUMNS = (
    "op",
    "provider",
    "shape",
    "dtype",
    "median_us",
    "p20_us",
    "p80_us",
    "bytes_moved",
    "gbps",
    "copy_gbps",
    "frac_of_copy",
    "first_call_s",
    "matches_torch",
    "note",
    "gpu",
    "torch",
    "triton",
    "cuda",
    "python",
    "date",
)


@dataclasses.dataclass(frozen=True)
class Shapes:
    """StreamVGGT's global-attention cache: 24 layers, 16 heads, 1041 tokens per frame, head dim 64."""

    layers: int = 24
    batch: int = 1
    heads: int = 16
    tokens: int = 1041
    head_dim: int = 64
    mid: int = 24  # mid-term bank capacity M
    dtype: torch.dtype = torch.bfloat16

    @property
    def slots(self) -> int:  # P = keep_first + M + 1 (no anchors)
        return self.mid + 2

    @property
    def groups(self) -> int:  # G = layers x batch
        return self.layers * self.batch

    @property
    def frame_bytes(self) -> int:  # one stream's K (or V) of one frame in one layer
        return self.heads * self.tokens * self.head_dim * torch.finfo(self.dtype).bits // 8


@dataclasses.dataclass
class OpBench:
    """One op's benchmark: callables per provider and what one call moves.

    Attributes
    ----------
    shape : str
        Human-readable shape tag for the CSV.
    providers : dict of str to callable
        Zero-argument callables, keyed by provider name (``PROVIDERS`` or new ones).
    bytes_moved : int or None
        Bytes one call must read plus write at minimum (None: not bandwidth-bound, no GB/s).
    comparable : bool
        Whether provider outputs can be checked against the ``torch`` provider's (False for in-place ops).
    """

    shape: str
    providers: dict[str, Callable[[], object]]
    bytes_moved: int | None = None
    comparable: bool = True


class Context:
    """What bench functions get besides the shapes: the device, seeded inputs and the compiler."""

    def __init__(self, shapes: Shapes, device: str, compile_backend: str, seed: int = 0):
        self.shapes, self.device, self.compile_backend = shapes, device, compile_backend
        self.gen = torch.Generator(device=device).manual_seed(seed)

    def randn(self, *shape, dtype=None, offset: bool = False) -> torch.Tensor:
        x = torch.randn(*shape, generator=self.gen, device=self.device, dtype=torch.float32)
        if offset:  # a per-channel mean, like post-norm keys
            x += torch.randn(shape[-1], generator=self.gen, device=self.device)
        return x.to(dtype or self.shapes.dtype)

    def randint(self, high: int, shape) -> torch.Tensor:
        return torch.randint(0, high, shape, generator=self.gen, device=self.device)

    def compiled(self, fn: Callable) -> Callable:
        return torch.compile(fn, backend=self.compile_backend, fullgraph=True, dynamic=False)


BENCHES: dict[str, Callable[[Shapes, Context], OpBench]] = {}


def bench(name: str):
    """Register ``fn(shapes, ctx) -> OpBench`` as the benchmark of op ``name``."""

    def register(fn):
        BENCHES[name] = fn
        return fn

    return register


def _kernels():
    from fvkv.kernels import cosine_distance, kcenter, paged, segment_mean

    return segment_mean, cosine_distance, kcenter, paged


# -- the ops ------------------------------------------------------------------------------------------------
@bench("write_frame")
def _write_frame(s: Shapes, ctx: Context) -> OpBench:
    paged = _kernels()[3]
    B, H, P, N, D = s.batch, s.heads, s.slots, s.tokens, s.head_dim
    kpool, vpool = ctx.randn(B, H, P, N, D), ctx.randn(B, H, P, N, D)
    k_new, v_new = ctx.randn(B, H, N, D), ctx.randn(B, H, N, D)
    slots = ctx.randint(P, (B,))
    rows = torch.arange(B, device=ctx.device)

    def torch_write(kpool, vpool, slots, k_new, v_new):  # the cache's torch path
        kpool[rows, :, slots] = k_new
        vpool[rows, :, slots] = v_new

    compiled = ctx.compiled(torch_write)
    return OpBench(
        shape=f"B{B} H{H} P{P} N{N} D{D}",
        providers={
            "torch": lambda: torch_write(kpool, vpool, slots, k_new, v_new),
            "torch.compile": lambda: compiled(kpool, vpool, slots, k_new, v_new),
            "triton": lambda: paged.write_frame(kpool, vpool, slots, k_new, v_new),
        },
        bytes_moved=2 * 2 * B * s.frame_bytes,
        comparable=False,
    )


@bench("segment_mean")
def _segment_mean(s: Shapes, ctx: Context) -> OpBench:
    from fvkv import reference

    segment_mean = _kernels()[0]
    keys = ctx.randn(s.groups, s.heads, s.tokens, s.head_dim, offset=True)
    compiled = ctx.compiled(reference.segment_mean)
    return OpBench(
        shape=f"G{s.groups} H{s.heads} N{s.tokens} D{s.head_dim}",
        providers={
            "torch": lambda: reference.segment_mean(keys),
            "torch.compile": lambda: compiled(keys),
            "triton": lambda: segment_mean.segment_mean(keys),
        },
        bytes_moved=keys.numel() * keys.element_size(),
    )


@bench("segment_mean_slots")
def _segment_mean_slots(s: Shapes, ctx: Context) -> OpBench:
    from fvkv import reference

    segment_mean = _kernels()[0]
    L, B = s.layers, s.batch
    pool = ctx.randn(L, B, s.heads, s.slots, s.tokens, s.head_dim, offset=True)
    slots = ctx.randint(s.slots, (L, B))
    layer_idx = torch.arange(L, device=ctx.device)[:, None]
    stream_idx = torch.arange(B, device=ctx.device)

    def torch_slots(pool, slots):  # the cache's torch path: gather the new frames, then reduce
        return reference.segment_mean(pool[layer_idx, stream_idx, :, slots].flatten(0, 1)).view(L, B, -1)

    compiled = ctx.compiled(torch_slots)
    return OpBench(
        shape=f"L{L} B{B} H{s.heads} P{s.slots} N{s.tokens} D{s.head_dim}",
        providers={
            "torch": lambda: torch_slots(pool, slots),
            "torch.compile": lambda: compiled(pool, slots),
            "triton": lambda: segment_mean.segment_mean_slots(pool, slots),
        },
        bytes_moved=L * B * s.frame_bytes,
    )


def _prototypes(s: Shapes, ctx: Context) -> torch.Tensor:
    return torch.nn.functional.normalize(ctx.randn(s.groups, s.slots, s.head_dim, dtype=torch.float32), dim=-1)


@bench("cosine_distance_square")
def _cosine_square(s: Shapes, ctx: Context) -> OpBench:
    from fvkv import reference

    cosine = _kernels()[1]
    protos = _prototypes(s, ctx)
    compiled = ctx.compiled(reference.cosine_distance)
    return OpBench(
        shape=f"G{s.groups} C{s.slots} D{s.head_dim}",
        providers={
            "torch": lambda: reference.cosine_distance(protos),
            "torch.compile": lambda: compiled(protos),
            "triton": lambda: cosine.cosine_distance(protos),
        },
    )


@bench("cosine_distance_row")
def _cosine_row(s: Shapes, ctx: Context) -> OpBench:
    from fvkv import reference

    cosine = _kernels()[1]
    protos = _prototypes(s, ctx)
    new = protos[:, :1].contiguous()
    compiled = ctx.compiled(reference.cosine_distance)
    return OpBench(
        shape=f"G{s.groups} C{s.slots} C2=1 D{s.head_dim}",
        providers={
            "torch": lambda: reference.cosine_distance(protos, new),
            "torch.compile": lambda: compiled(protos, new),
            "triton": lambda: cosine.cosine_distance(protos, new),
        },
    )


@bench("greedy_kcenter")
def _kcenter(s: Shapes, ctx: Context) -> OpBench:
    from fvkv import reference

    kcenter = _kernels()[2]
    G, C, k = s.groups, s.slots, s.mid
    protos = _prototypes(s, ctx)
    dist = reference.cosine_distance(protos)
    # Steady state: slot 0 holds the first frame (not a candidate), the other M + 1 compete for M places;
    # the new frame seeds the selection and frame ids break ties.
    valid = torch.ones(G, C, dtype=torch.bool, device=ctx.device)
    valid[:, 0] = False
    start = 1 + ctx.randint(C - 1, (G,))
    tie_key = torch.argsort(torch.rand(G, C, generator=ctx.gen, device=ctx.device), dim=1)
    args = (dist, k, start, valid, tie_key, None)
    compiled = ctx.compiled(reference.greedy_kcenter)
    return OpBench(
        shape=f"G{G} C{C} k{k}",
        providers={
            "torch": lambda: reference.greedy_kcenter(*args),
            "torch.compile": lambda: compiled(*args),
            "triton": lambda: kcenter.greedy_kcenter(*args),
        },
    )


@bench("paged_gather")
def _paged_gather(s: Shapes, ctx: Context) -> OpBench:
    from fvkv import reference

    paged = _kernels()[3]
    P = s.slots
    pool_l = ctx.randn(s.batch, s.heads, P, s.tokens, s.head_dim)  # one layer's K pool
    frames = pool_l[0].transpose(0, 1)  # stream 0 as P frame blocks [H, N, D] (strided heads): a view
    table = torch.argsort(torch.rand(1, P, generator=ctx.gen, device=ctx.device), dim=1)  # temporal order
    compiled = ctx.compiled(reference.paged_gather)
    return OpBench(
        shape=f"S{P} block[H{s.heads} N{s.tokens} D{s.head_dim}] n{P}",
        providers={
            "torch": lambda: reference.paged_gather(frames, table),
            "torch.compile": lambda: compiled(frames, table),
            "triton": lambda: paged.paged_gather(frames, table),
        },
        bytes_moved=2 * P * s.frame_bytes,
    )


@bench("paged_write")
def _paged_write(s: Shapes, ctx: Context) -> OpBench:
    from fvkv import reference

    paged = _kernels()[3]
    G, P = s.groups, s.slots
    pool = ctx.randn(G * P, s.heads, s.tokens, s.head_dim)  # a flat frame pool of all layers
    table = (torch.arange(G, device=ctx.device) * P + ctx.randint(P, (G,)))[:, None]  # one slot per layer
    src = ctx.randn(G, 1, s.heads, s.tokens, s.head_dim)
    compiled = ctx.compiled(reference.paged_write)
    return OpBench(
        shape=f"S{G * P} block[H{s.heads} N{s.tokens} D{s.head_dim}] G{G} n1",
        providers={
            "torch": lambda: reference.paged_write(pool, table, src),
            "torch.compile": lambda: compiled(pool, table, src),
            "triton": lambda: paged.paged_write(pool, table, src),
        },
        bytes_moved=2 * G * s.frame_bytes,
        comparable=False,
    )


def _full_cache(s: Shapes, ctx: Context, backend: str):
    """A ``FrameKVCache`` at ``s`` whose pool is full (steady state), on ``backend``."""
    from fvkv import FrameKVCache, FrameKVConfig

    cache = FrameKVCache(
        FrameKVConfig(
            num_layers=s.layers,
            num_heads=s.heads,
            head_dim=s.head_dim,
            tokens_per_frame=s.tokens,
            mid_capacity=s.mid,
            batch_size=s.batch,
            dtype=s.dtype,
            backend=backend,
        ),
        device=ctx.device,
    )
    keys = [ctx.randn(s.batch, s.heads, s.tokens, s.head_dim, offset=True) for _ in range(4)]
    for t in range(s.slots + 1):
        for layer in range(s.layers):
            cache.update(keys[(t + layer) % 4], keys[(t + layer) % 4], layer)
        cache.end_frame()
    return cache


@bench("update")
def _update(s: Shapes, ctx: Context) -> OpBench:
    """``FrameKVCache.update`` of one layer in steady state: checks, the K/V write, the returned views."""
    k_new, v_new = (ctx.randn(s.batch, s.heads, s.tokens, s.head_dim) for _ in range(2))
    caches = {backend: _full_cache(s, ctx, backend) for backend in ("torch", "triton")}

    def update_layer0(cache):
        cache.restart_frame()  # layer 0 again in the same frame (host-only): update refuses a second call
        return cache.update(k_new, v_new, 0)

    providers = {name: (lambda c=cache: update_layer0(c)) for name, cache in caches.items()}
    if ctx.device == "cuda":  # the write's GPU time without the host's checks and launch gaps
        for backend, cache in caches.items():
            providers[f"{backend}-graph"] = _graph_replay(lambda c=cache: update_layer0(c))
    return OpBench(
        shape=f"B{s.batch} H{s.heads} N{s.tokens} D{s.head_dim} (one layer)",
        providers=providers,
        bytes_moved=2 * 2 * s.batch * s.frame_bytes,
        comparable=False,
    )


@bench("end_frame")
def _end_frame(s: Shapes, ctx: Context) -> OpBench:
    """The whole ``FrameKVCache.end_frame`` selection of every layer (prototypes, distances, policy, slots).

    Each call runs a :class:`fvkv.cache.FrameSelector` (what ``end_frame`` runs between its host-side
    checks) on the K pool of a full cache and a copy of its selection state, closing one more frame: the
    pool is only read, and each provider has its own copy of the state. ``*-graph`` providers replay the
    same call captured in a CUDA graph: the GPU time without launch gaps.
    """
    from fvkv.cache import FrameSelector

    caches = {backend: _full_cache(s, ctx, backend) for backend in ("torch", "triton")}
    promote = torch.zeros(s.batch, dtype=torch.bool, device=ctx.device)  # no anchors: nothing is promoted
    dropped = torch.full((s.batch,), -1, dtype=torch.long, device=ctx.device)

    def step(backend: str, compile: bool = False) -> Callable[[], None]:
        cache = caches[backend]
        select = FrameSelector(cache.cfg, cache.device, backend)
        run = ctx.compiled(select.__call__) if compile else select
        state, k_pool = cache.selection_state.clone(), cache.k_pool
        return lambda: run(k_pool, state, promote, dropped)

    providers = {"torch": step("torch"), "torch.compile": step("torch", compile=True), "triton": step("triton")}
    if ctx.device == "cuda":
        for backend in ("torch", "triton"):
            providers[f"{backend}-graph"] = _graph_replay(step(backend))
    return OpBench(
        shape=f"L{s.layers} B{s.batch} M{s.mid} P{s.slots}",
        providers=providers,
        bytes_moved=s.groups * s.frame_bytes,
        comparable=False,
    )


def _graph_replay(fn: Callable[[], object]) -> Callable[[], None]:
    """``fn`` captured in a CUDA graph (after one eager call, so its kernels are compiled); returns the replay."""
    fn()
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        fn()
    return graph.replay


# -- measurement --------------------------------------------------------------------------------------------
def _synchronize(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def measure(fn: Callable[[], object], device: str) -> tuple[float, float, float]:
    """(median, p20, p80) in microseconds."""
    if device == "cuda":
        import triton.testing

        median, p20, p80 = triton.testing.do_bench(fn, warmup=25, rep=100, quantiles=[0.5, 0.2, 0.8])
        return median * 1e3, p20 * 1e3, p80 * 1e3
    times = []
    for _ in range(3):  # smoke-test timer for --device cpu
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e6)
    times.sort()
    return times[1], times[0], times[-1]


class CopyCeiling:
    """Device-to-device copy bandwidth for a given number of bytes moved (read + write), cached per size."""

    def __init__(self, device: str):
        self.device, self._gbps = device, {}

    def gbps(self, bytes_moved: int) -> float:
        if bytes_moved not in self._gbps:
            n = max(1, bytes_moved // 2)
            src = torch.empty(n, dtype=torch.uint8, device=self.device)
            dst = torch.empty_like(src)
            median_us, _, _ = measure(lambda: dst.copy_(src), self.device)
            self._gbps[bytes_moved] = 2 * n / (median_us * 1e-6) / 1e9
        return self._gbps[bytes_moved]


def _matches(out, ref) -> bool:
    if isinstance(ref, torch.Tensor):
        if not ref.is_floating_point():
            return torch.equal(out, ref)
        return torch.allclose(out.float(), ref.float(), rtol=1e-4, atol=1e-5)
    if isinstance(ref, tuple | list):
        return all(_matches(o, r) for o, r in zip(out, ref))
    return out is None and ref is None


def run(args) -> list[dict]:
    shapes = Shapes(batch=args.batch, mid=retention_of(args).mid_capacity)
    if args.small:
        shapes = dataclasses.replace(shapes, layers=2, heads=2, tokens=37, mid=4)
    env = environment()
    ctx = Context(shapes, args.device, args.compile_backend)
    ceiling = CopyCeiling(args.device)
    started = time.perf_counter()
    rows: list[dict] = []
    big_copy = 2 * (16 << 20 if args.small else 512 << 20)
    rows.append(
        {
            "op": "copy",
            "provider": "torch",
            "shape": f"{big_copy // 2 >> 20} MiB",
            "bytes_moved": big_copy,
            "gbps": round(ceiling.gbps(big_copy), 1),
            **env,
        }
    )
    print(f"copy ceiling: {rows[0]['gbps']} GB/s ({rows[0]['shape']})", flush=True)
    for name in args.ops:
        spec = BENCHES[name](shapes, ctx)
        reference_out = None
        for provider, fn in spec.providers.items():
            if provider not in args.providers:
                continue
            row = {
                "op": name,
                "provider": provider,
                "shape": spec.shape,
                "dtype": str(shapes.dtype).replace("torch.", ""),
            }
            if provider == "torch.compile" and time.perf_counter() - started > args.budget_s:
                row["note"] = f"skipped: past the {args.budget_s:.0f} s budget (compile warm-up)"
                rows.append({**row, **env})
                print(f"{name:24s} {provider:14s} {row['note']}", flush=True)
                continue
            t0 = time.perf_counter()
            out = fn()  # first call: Triton JIT / torch.compile warm-up
            _synchronize(args.device)
            row["first_call_s"] = round(time.perf_counter() - t0, 3)
            if spec.comparable:
                if provider == "torch":
                    reference_out = out
                elif reference_out is not None:
                    row["matches_torch"] = _matches(out, reference_out)
            median, p20, p80 = measure(fn, args.device)
            row.update(median_us=round(median, 2), p20_us=round(p20, 2), p80_us=round(p80, 2))
            if spec.bytes_moved:
                gbps = spec.bytes_moved / (median * 1e-6) / 1e9
                copy = ceiling.gbps(spec.bytes_moved)
                row.update(
                    bytes_moved=spec.bytes_moved,
                    gbps=round(gbps, 1),
                    copy_gbps=round(copy, 1),
                    frac_of_copy=round(gbps / copy, 3),
                )
            rows.append({**row, **env})
            extra = f" {row['gbps']:8.1f} GB/s ({row['frac_of_copy']:.0%} of copy)" if spec.bytes_moved else ""
            print(f"{name:24s} {provider:14s} {median:10.2f} us  [{p20:.2f}, {p80:.2f}]{extra}", flush=True)
    print(f"total {time.perf_counter() - started:.1f} s", flush=True)
    return rows


def plot(rows: list[dict], path: Path) -> Path:
    """Grouped bars of median time per op and provider (log scale), GB/s on the bandwidth-bound bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    timed = [r for r in rows if r.get("median_us", "") != ""]
    ops = list(dict.fromkeys(r["op"] for r in timed))
    providers = list(dict.fromkeys(r["provider"] for r in timed))
    width = 0.8 / max(1, len(providers))
    fig, ax = plt.subplots(figsize=(max(8, 1.6 * len(ops)), 4.8))
    for i, provider in enumerate(providers):
        for j, op in enumerate(ops):
            hit = [r for r in timed if r["op"] == op and r["provider"] == provider]
            if not hit:
                continue
            x = j + (i - (len(providers) - 1) / 2) * width
            ax.bar(x, hit[0]["median_us"], width, color=f"C{i}", label=provider if j == 0 else None)
            if hit[0].get("gbps", "") != "":
                ax.text(x, hit[0]["median_us"], f"{hit[0]['gbps']:.0f}", ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(len(ops)), ops, rotation=20, ha="right")
    ax.set_yscale("log")
    ax.set_ylabel("median time per call (us, log)")
    env = rows[0]  # the large-copy row: its gbps is the ceiling
    ax.set_title(
        f"fvkv kernels on {env['gpu']} (torch {env['torch']}, triton {env['triton']}, {env['date']})"
        f"\nbar labels: GB/s; device copy ceiling {env['gbps']} GB/s",
        fontsize=9,
    )
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ops", default=",".join(BENCHES), help=f"comma list from {','.join(BENCHES)}")
    parser.add_argument("--providers", default=",".join(PROVIDERS), help="comma list of providers")
    parser.add_argument("--batch", type=int, default=1, help="streams (G = 24 layers x batch)")
    # M = 24: the peers' figures (their baseline tool's --M 24).
    add_retention_flags(parser, ("mid_capacity",), defaults=RetentionOptions(mid_capacity=24))
    parser.add_argument("--plot", action="store_true", help="also write a PNG next to the CSV")
    parser.add_argument("--out", type=Path, default=None, help="results directory (default benchmarks/results)")
    parser.add_argument(
        "--budget-s", type=float, default=150.0, help="skip torch.compile providers once this many seconds have passed"
    )
    parser.add_argument("--compile-backend", default="inductor", help="torch.compile backend")
    parser.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    parser.add_argument("--small", action="store_true", help="tiny shapes (smoke test)")
    args = parser.parse_args(argv)
    args.ops = [o for o in args.ops.split(",") if o]
    args.providers = [p for p in args.providers.split(",") if p]
    unknown = set(args.ops) - set(BENCHES)
    if unknown:
        parser.error(f"unknown ops {sorted(unknown)}; known: {list(BENCHES)}")
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda needs a CUDA device (use --device cpu --small for a smoke test)")
    if args.device == "cpu":
        # Before fvkv.kernels is imported: triton decides interpreted vs compiled at @triton.jit time.
        os.environ.setdefault("TRITON_INTERPRET", "1")
    rows = [{key: row.get(key, "") for key in COLUMNS} for row in run(args)]
    path = write_csv(results_path("kernels", rows[0], directory=args.out), rows)
    print(f"wrote {path}")
    if args.plot:
        print(f"wrote {plot(rows, path.with_suffix('.png'))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
