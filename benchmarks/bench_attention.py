"""Attention over the cache pool at StreamVGGT shapes: every SDPA backend against the Triton pool_attention.

One layer's global attention: ``q [B, H, Nq, D]`` of the new frame over ``k, v [B, H, P*N, D]``, a view of
the pool (P = 26 slots of N = 1041 tokens, H = 16, D = 64, bf16), at B in (1, 2, 4, 8). Providers:

- ``sdpa``: the full pool (every slot valid, no mask), once per SDPA backend that runs (cuDNN, flash,
  efficient, math; chosen with ``torch.nn.attention.sdpa_kernel``; math only where its score matrix fits
  ``--math-max-gb``);
- ``sdpa-masked``: the warm-up case, half the slots empty (the first ``P // 2`` valid, as while the pool
  fills), with a bool key mask ``[B, 1, 1, P*N]``, per backend (flash takes no mask: its row says so);
- ``triton``: ``fvkv.ops.pool_attention`` on the full pool and on the half-empty one.

Every call is captured in a CUDA graph and timed as ``graph.replay`` by ``triton.testing.do_bench`` (L2
flushed between replays): the GPU time of one layer, without launch gaps; ``ms_24_layers`` is that x24
(StreamVGGT's 24 global layers). TFLOP/s counts the attended keys only: ``4 * B * H * Nq * T * D`` with
``T`` the valid keys (``P * N`` for the full pool). Each row records the largest difference from the
reference output (the first SDPA backend that ran on the same inputs). Rows go to
``benchmarks/results/attention_<gpu>_<date>.csv`` and ``.json``, tagged with GPU, torch, triton, CUDA and
date. ``--sweep`` then times the Triton kernel over tile configurations and split counts (for retuning
``tile_config`` / ``num_splits`` on a new card) into ``attention-sweep_<gpu>_<date>.csv`` / ``.json``.
Unattended: ``python benchmarks/bench_attention.py`` (about a minute on an H100). Without CUDA it refuses
at once.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import environment, results_path, write_csv  # noqa: E402

PROVIDERS = ("sdpa", "sdpa-masked", "triton")
SDPA_BACKENDS = ("cudnn", "flash", "efficient", "math")
COLUMNS = (
    "op",
    "provider",
    "backend",
    "batch",
    "heads",
    "queries",
    "slots",
    "valid_slots",
    "tokens",
    "head_dim",
    "dtype",
    "median_ms",
    "p20_ms",
    "p80_ms",
    "ms_24_layers",
    "tflops",
    "max_abs_diff",
    "splits",
    "config",
    "note",
    "gpu",
    "torch",
    "triton",
    "cuda",
    "python",
    "date",
)
NO_CUDA = "bench_attention.py needs a CUDA device (torch.cuda.is_available() is False); nothing was run"


def flops(batch: int, heads: int, queries: int, keys: int, head_dim: int) -> int:
    """FLOPs of one attention forward: ``Q K^T`` and ``P V``, 2 multiply-adds each, over the attended keys."""
    return 4 * batch * heads * queries * keys * head_dim


def half_valid(batch: int, slots: int, device="cpu") -> torch.Tensor:
    """Warm-up slot mask ``[B, P]``: the first ``P // 2`` slots hold frames, the rest are empty."""
    return (torch.arange(slots, device=device) < slots // 2).expand(batch, slots).contiguous()


def _csv_ints(text: str) -> list[int]:
    try:
        values = [int(x) for x in text.split(",") if x]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected a comma list of ints, got {text!r}") from err
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive ints, got {text!r}")
    return values


def _csv_choices(choices):
    def parse(text: str) -> list[str]:
        values = [x for x in text.split(",") if x]
        unknown = sorted(set(values) - set(choices))
        if unknown or not values:
            raise argparse.ArgumentTypeError(f"unknown {unknown} in {text!r}; choose from {','.join(choices)}")
        return values

    return parse


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=_csv_ints, default=[1, 2, 4, 8], help="comma list of batch sizes")
    parser.add_argument("--slots", type=int, default=26, help="P: slots of the pool")
    parser.add_argument("--tokens", type=int, default=1041, help="N: tokens per slot (and queries per frame)")
    parser.add_argument("--heads", type=int, default=16)
    parser.add_argument("--head-dim", type=int, default=64)
    parser.add_argument("--layers", type=int, default=24, help="layers per frame, for the ms_24_layers column")
    parser.add_argument("--dtype", default="bf16", choices=("bf16", "fp16"))
    parser.add_argument("--providers", type=_csv_choices(PROVIDERS), default=list(PROVIDERS))
    parser.add_argument(
        "--backends", type=_csv_choices(SDPA_BACKENDS), default=list(SDPA_BACKENDS), help="SDPA backends to try"
    )
    parser.add_argument(
        "--math-max-gb",
        type=float,
        default=8.0,
        help="skip the math backend where its fp32 score matrix would exceed this",
    )
    parser.add_argument("--rep-ms", type=float, default=100.0, help="do_bench repetition time per row")
    parser.add_argument("--sweep", action="store_true", help="also time Triton tile configs x split counts")
    parser.add_argument(
        "--sweep-tiles",
        type=int,
        default=None,
        help="sweep only the first N tile configs (the first is tile_config's choice at bf16, D = 64)",
    )
    parser.add_argument(
        "--sweep-grid",
        choices=("short", "wide"),
        default="short",
        help="short: the few configs tile_config was fitted among; wide: the whole Hopper tile grid",
    )
    parser.add_argument(
        "--sweep-splits",
        choices=("list", "auto"),
        default="list",
        help="list: the split counts of SWEEP_SPLITS per batch; auto: num_splits' choice for each tile config only",
    )
    parser.add_argument("--out", type=Path, default=None, help="results directory (default benchmarks/results)")
    args = parser.parse_args(argv)
    grid = sweep_configs(args.sweep_grid)
    if args.sweep_tiles is not None and not 1 <= args.sweep_tiles <= len(grid):
        parser.error(f"--sweep-tiles must be in [1, {len(grid)}]")
    for name in ("slots", "tokens", "heads", "head_dim", "layers"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    return args


def _graph(fn):
    """``fn`` captured in a CUDA graph after one eager call (Triton JIT, cuDNN plans); returns (replay, output)."""
    fn()
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        out = fn()
    graph.replay()
    torch.cuda.synchronize()
    return graph.replay, out


def _time(replay, rep_ms: float) -> tuple[float, float, float]:
    import triton.testing

    median, p20, p80 = triton.testing.do_bench(replay, warmup=25, rep=rep_ms, quantiles=[0.5, 0.2, 0.8])
    return median, p20, p80


def _sdpa_backend(name: str):
    from torch.nn.attention import SDPBackend

    return {
        "cudnn": SDPBackend.CUDNN_ATTENTION,
        "flash": SDPBackend.FLASH_ATTENTION,
        "efficient": SDPBackend.EFFICIENT_ATTENTION,
        "math": SDPBackend.MATH,
    }[name]


def _inputs(args, batch: int):
    gen = torch.Generator(device="cuda").manual_seed(batch)
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}[args.dtype]
    H, P, N, D = args.heads, args.slots, args.tokens, args.head_dim
    q = torch.randn(batch, H, N, D, generator=gen, device="cuda").to(dtype)
    pool = torch.randn(2, batch, H, P, N, D, generator=gen, device="cuda").to(dtype)  # [K|V, B, H, P, N, D]
    k, v = (pool[i].view(batch, H, P * N, D) for i in range(2))  # views of the pool, as the cache returns
    return q, k, v


def run(args, sweep: bool = False) -> list[dict]:
    """The provider rows at every batch size (``sweep``: the Triton sweep rows instead)."""
    env = environment()
    started = time.perf_counter()
    rows: list[dict] = []
    for B in args.batch:
        rows += (_sweep_batch if sweep else _bench_batch)(args, B, env)
        torch.cuda.empty_cache()
    print(f"{'sweep' if sweep else 'providers'}: {time.perf_counter() - started:.1f} s", flush=True)
    return rows


def _calls(args, q, k, v, patterns):
    """(provider, backend, pattern, zero-argument call) for every provider and backend asked for."""
    import torch.nn.functional as F
    from torch.nn.attention import sdpa_kernel

    from fvkv import ops

    N = args.tokens

    def triton_call(valid):
        return lambda: ops.pool_attention(q, k, v, valid, N, backend="triton")

    def sdpa_call(backend, mask):
        def call():
            with sdpa_kernel([_sdpa_backend(backend)]):
                return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)

        return call

    calls = []
    for provider in args.providers:
        if provider == "triton":
            calls += [(provider, "triton", pattern, triton_call(valid)) for pattern, valid in patterns.items()]
            continue
        pattern = "full" if provider == "sdpa" else "half"
        mask = None if pattern == "full" else patterns["half"].repeat_interleave(N, dim=1)[:, None, None, :]
        calls += [(provider, backend, pattern, sdpa_call(backend, mask)) for backend in args.backends]
    return calls


def _bench_batch(args, B: int, env) -> list[dict]:
    from fvkv.kernels.pool_attention import num_splits, sm_count, tile_config

    H, P, N, D = args.heads, args.slots, args.tokens, args.head_dim
    q, k, v = _inputs(args, B)
    patterns = {"full": torch.ones(B, P, dtype=torch.bool, device="cuda"), "half": half_valid(B, P, "cuda")}
    reference: dict[str, torch.Tensor] = {}  # per pattern: the first output, to which the others are compared
    rows = []
    for provider, backend, pattern, fn in _calls(args, q, k, v, patterns):
        valid_slots = int(patterns[pattern][0].sum())
        row = {
            "op": "pool_attention",
            "provider": provider,
            "backend": backend,
            "batch": B,
            "heads": H,
            "queries": N,
            "slots": P,
            "valid_slots": valid_slots,
            "tokens": N,
            "head_dim": D,
            "dtype": args.dtype,
        }
        out = None
        if backend == "math" and B * H * N * P * N * 4 > args.math_max_gb * 2**30:
            row["note"] = f"skipped: the math backend's scores exceed --math-max-gb {args.math_max_gb:g}"
        else:
            try:
                replay, out = _graph(fn)
            except RuntimeError as err:  # a backend that cannot take these inputs (e.g. flash with a mask)
                torch.cuda.synchronize()
                row["note"] = "unsupported: " + " ".join(str(err).split())[:160]
        if out is not None:
            median, p20, p80 = _time(replay, args.rep_ms)
            ref = reference.setdefault(pattern, out.float())
            row.update(
                median_ms=round(median, 4),
                p20_ms=round(p20, 4),
                p80_ms=round(p80, 4),
                ms_24_layers=round(median * args.layers, 3),
                tflops=round(flops(B, H, N, valid_slots * N, D) / (median * 1e-3) / 1e12, 1),
                max_abs_diff=float(f"{(out.float() - ref).abs().max().item():.3g}"),
            )
            if provider == "triton":
                cfg = tile_config(D, q.dtype, False)
                row["splits"] = num_splits(-(-N // cfg["BLOCK_M"]) * B * H, P, sm_count(q.device))
                row["config"] = "{BLOCK_M}x{BLOCK_N} w{num_warps} s{num_stages}".format(**cfg)
            del out, replay
        rows.append({**row, **env})
        _print_row(row)
    return rows


#: Tile configs the sweep tries: (BLOCK_M, BLOCK_N, num_warps, num_stages, TAIL_IN_LOOP).
SWEEP_CONFIGS = (
    (128, 64, 4, 3, False),
    (128, 64, 4, 3, True),
    (128, 64, 8, 3, False),
    (64, 64, 4, 3, False),
    (128, 128, 8, 2, False),
)
#: ``--sweep-grid wide``: every BLOCK_M x BLOCK_N x num_warps x num_stages of Hopper-sized tiles (tail block apart),
#: and the tail-in-loop variant of each 128-query config, for retuning ``tile_config`` on a new card or triton.
WIDE_SWEEP_CONFIGS = tuple(
    (bm, bn, warps, stages, tail_in_loop)
    for tail_in_loop in (False, True)
    for bm in (64, 128)
    for bn in (32, 64, 128)
    for warps in (4, 8)
    for stages in (2, 3, 4)
    if not (tail_in_loop and bm == 64)
)
#: Split counts the sweep tries, by batch size: where a grid of a few waves ends in a nearly empty one
#: (B = 2: 288 programs of 128 queries on 132 SMs), more splits may pay for their merge.
SWEEP_SPLITS = {1: (1, 2, 3, 4, 7, 9, 13), 2: (1, 2, 3, 4, 7, 9, 13), 4: (1, 2, 3, 4, 7), 8: (1, 2, 3, 4)}


def sweep_configs(grid: str) -> tuple:
    """The tile configs of ``--sweep-grid`` (``"short"`` or ``"wide"``)."""
    return WIDE_SWEEP_CONFIGS if grid == "wide" else SWEEP_CONFIGS


def _sweep_batch(args, B: int, env) -> list[dict]:
    """Triton kernel over tile configs x split counts, full pool: the data behind tile_config / num_splits."""
    from fvkv.kernels.pool_attention import launch, num_splits, sm_count

    H, P, N, D = args.heads, args.slots, args.tokens, args.head_dim
    q, k, v = _inputs(args, B)
    valid = torch.ones(B, P, dtype=torch.bool, device="cuda")

    def call(cfg, splits):
        return lambda: launch(q, k, v, valid, N, D**-0.5, splits, cfg)

    rows = []
    for bm, bn, warps, stages, tail_in_loop in sweep_configs(args.sweep_grid)[: args.sweep_tiles]:
        cfg = {
            "BLOCK_M": bm,
            "BLOCK_N": bn,
            "BLOCK_D": max(16, 1 << (D - 1).bit_length()),
            "num_warps": warps,
            "num_stages": stages,
            "TAIL_IN_LOOP": tail_in_loop,
        }
        name = f"{bm}x{bn} w{warps} s{stages}" + (" tail-in-loop" if tail_in_loop else "")
        if args.sweep_splits == "auto":
            split_counts = (num_splits(-(-N // bm) * B * H, P, sm_count(q.device)),)
        else:
            split_counts = SWEEP_SPLITS.get(B, (1, 2))
        for splits in split_counts:
            row = {
                "op": "pool_attention-sweep",
                "provider": "triton",
                "backend": "triton",
                "batch": B,
                "heads": H,
                "queries": N,
                "slots": P,
                "valid_slots": P,
                "tokens": N,
                "head_dim": D,
                "dtype": args.dtype,
                "splits": splits,
                "config": name,
            }
            try:
                replay, _ = _graph(call(cfg, splits))
                median, p20, p80 = _time(replay, min(args.rep_ms, 40.0))
                row.update(
                    median_ms=round(median, 4),
                    p20_ms=round(p20, 4),
                    p80_ms=round(p80, 4),
                    ms_24_layers=round(median * args.layers, 3),
                    tflops=round(flops(B, H, N, P * N, D) / (median * 1e-3) / 1e12, 1),
                )
            except Exception as err:  # noqa: BLE001 - e.g. out of shared memory for a config
                torch.cuda.synchronize()
                row["note"] = "failed: " + " ".join(str(err).split())[:160]
            rows.append({**row, **env})
            _print_row(row)
    return rows


def _print_row(row: dict) -> None:
    what = (
        f"{row['op']:20s} {row['provider']:11s} {row['backend']:9s} B{row['batch']} valid {row['valid_slots']:>2}/"
        f"{row['slots']}"
    )
    extra = f" splits {row['splits']} {row['config']}" if row.get("config") else ""
    if "median_ms" not in row:
        print(f"{what}  {row.get('note', '')}{extra}", flush=True)
        return
    diff = f"  diff {row['max_abs_diff']:.2g}" if "max_abs_diff" in row else ""
    print(
        f"{what}  {row['median_ms']:8.3f} ms  x24 {row['ms_24_layers']:8.2f} ms  {row['tflops']:6.1f} TFLOP/s"
        f"{diff}{extra}",
        flush=True,
    )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not torch.cuda.is_available():
        print(NO_CUDA, file=sys.stderr)
        return 2
    for prefix, sweep in (("attention", False), ("attention-sweep", True)):
        if sweep and not args.sweep:
            break
        rows = [{key: row.get(key, "") for key in COLUMNS} for row in run(args, sweep)]
        path = write_csv(results_path(prefix, rows[0], directory=args.out), rows)  # each part as soon as it is done
        path.with_suffix(".json").write_text(json.dumps(rows, indent=1))
        print(f"wrote {path} and {path.with_suffix('.json').name}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
