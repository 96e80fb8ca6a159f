"""Dense layers of StreamVGGT: 48 ViT-L blocks under bf16 autocast, eager vs torch.compile, each as a CUDA graph.

The blocks are StreamVGGT's own ``Block`` (from the installed source, ``STREAMVGGT_SRC``), built as the
aggregator builds its 24 frame and 24 global blocks: dim 1024, 16 heads, MLP ratio 4 (GELU), qkv/proj/ffn biases,
qk-norm, layer scale (init 0.01) and its 2D RoPE (frequency 100), fp32 weights run under bf16 autocast. One
frame's tokens at 518x392: N = 1 camera + 4 register + 28 x 37 patch tokens = 1041. Attention is SDPA of each
block over its own frame's tokens (what a frame block does; a global block attends over the cache's pool, which
``bench_stream --mode sdpa`` and the pool kernel measure): the measurement is of the dense work around it.
StreamVGGT's RoPE reads ``int(positions.max())`` back at every call; here, as in fvkv's frame step, its table
size is fixed once, so that the blocks can be captured and compiled.

Variants (``VARIANTS``; each in its own process with a fresh inductor cache, so compile times are cold):
  eager                  the blocks as they are
  eager-bf16w            the Linear weights and biases stored in bf16 (autocast casts them per call otherwise;
                         the products are bit-identical)
  default                torch.compile (inductor, default mode) of one block's forward, reused by all 48
  max-autotune           the same with mode="max-autotune-no-cudagraphs"
  default-bf16w          default, over the bf16 Linear weights
  default-stack          torch.compile of the whole 48-block stack (fusions across block boundaries)
Each is then captured in a CUDA graph and replayed (``triton.testing.do_bench``), for 1 stream and 8 streams
(tokens [B, N, 1024]). Reported: ms per 48 blocks, TFLOP/s (dense: the Linear layers, 24 d^2 per token and
block; and with attention, 4 N^2 d per block and stream), compile seconds (first call), the error against the
eager blocks, and the profiler's top kernels of each graph (``dense_profile_<variant>_b<B>.txt``).

``--tiny`` runs 4 blocks of width 64 on 25 tokens, on the CPU when there is no GPU (no graph there; compile
with ``--backend aot_eager`` traces without inductor's C++ build): the smoke test, not a timing.

Usage: STREAMVGGT_SRC=.third_party/src python benchmarks/bench_dense.py --all --out-dir OUT
Writes OUT/dense_<gpu>_<date>.csv, .json and _dense.md (a table); profiles as above.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, dynamo_stats, environment, results_path, write_csv  # noqa: E402
from _common import streamvggt_on_path as _src_on_path
from _common import sync as _sync

#: name -> (torch.compile mode or None for eager, compile scope "block" or "stack", Linear weights in bf16).
VARIANTS = {
    "eager": (None, "block", False),
    "eager-bf16w": (None, "block", True),
    "default": ("default", "block", False),
    "max-autotune": ("max-autotune-no-cudagraphs", "block", False),
    "default-bf16w": ("default", "block", True),
    "default-stack": ("default", "stack", False),
}
#: (dim, heads, blocks, patch rows, patch cols) of StreamVGGT at 518x392, and of the tiny CPU configuration.
SIZES = {"full": (1024, 16, 48, 28, 37), "tiny": (64, 4, 4, 4, 5)}
SPECIAL_TOKENS = 5  # the camera token and 4 register tokens, at position 0


class StaticRope(torch.nn.Module):
    """StreamVGGT's 2D RoPE with the table size fixed at set-up instead of ``int(positions.max()) + 1`` per call.

    ``tokens`` [B, H, N, D], ``positions`` [B, N, 2] (long); the same result as ``rope(tokens, positions)``
    when ``table_size`` is ``positions.max() + 1``.
    """

    def __init__(self, rope, table_size: int):
        super().__init__()
        self.rope, self.table_size = rope, int(table_size)

    def forward(self, tokens: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        rope = self.rope
        cos, sin = rope._compute_frequency_components(
            tokens.size(-1) // 2, self.table_size, tokens.device, tokens.dtype
        )
        vertical, horizontal = tokens.chunk(2, dim=-1)
        vertical = rope._apply_1d_rope(vertical, positions[..., 0], cos, sin)
        horizontal = rope._apply_1d_rope(horizontal, positions[..., 1], cos, sin)
        return torch.cat((vertical, horizontal), dim=-1)


def build_blocks(size: str, device: torch.device, seed: int = 0) -> tuple[torch.nn.ModuleList, torch.Tensor]:
    """StreamVGGT's blocks as the aggregator makes them, and the positions of one frame's tokens [1, N, 2].

    Returns
    -------
    blocks : ModuleList of ``streamvggt.layers.block.Block`` (eval, fp32 weights, on ``device``)
    pos : LongTensor[1, N, 2]
    """
    _src_on_path()
    try:
        from streamvggt.layers.block import Block
        from streamvggt.layers.rope import PositionGetter, RotaryPositionEmbedding2D
    except ImportError as err:
        raise ImportError(
            "StreamVGGT is not installed: put its public source (github.com/wzzheng/StreamVGGT, src/) on "
            "PYTHONPATH or STREAMVGGT_SRC; fvkv does not ship it"
        ) from err
    dim, heads, depth, rows, cols = SIZES[size]
    grid = PositionGetter()(1, rows, cols, device=device) + 1
    pos = torch.cat([torch.zeros(1, SPECIAL_TOKENS, 2, dtype=grid.dtype, device=device), grid], dim=1)
    rope = StaticRope(RotaryPositionEmbedding2D(frequency=100), int(pos.max()) + 1)
    torch.manual_seed(seed)
    with torch.device(device):
        blocks = torch.nn.ModuleList(
            Block(
                dim=dim,
                num_heads=heads,
                mlp_ratio=4.0,
                qkv_bias=True,
                proj_bias=True,
                ffn_bias=True,
                init_values=0.01,
                qk_norm=True,
                rope=rope,
            )
            for _ in range(depth)
        )
    return blocks.eval(), pos


def bf16_linears(blocks: torch.nn.Module) -> None:
    """Store every Linear's weight and bias in bf16 (norms and layer scales stay fp32), in place."""
    for module in blocks.modules():
        if isinstance(module, torch.nn.Linear):
            module.to(torch.bfloat16)


def flops(size: str, streams: int) -> tuple[float, float]:
    """(dense, attention) FLOPs of one pass of the blocks over ``streams`` frames."""
    dim, _, depth, rows, cols = SIZES[size]
    n = SPECIAL_TOKENS + rows * cols
    return 24.0 * dim * dim * n * depth * streams, 4.0 * n * n * dim * depth * streams


def _block_forward(block, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    with torch.autocast(x.device.type, dtype=torch.bfloat16, cache_enabled=False):
        return block(x, pos=pos)


def _stack_forward(blocks, x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    with torch.autocast(x.device.type, dtype=torch.bfloat16, cache_enabled=False):
        for block in blocks:
            x = block(x, pos=pos)
    return x


def make_forward(blocks, variant: str, backend: str):
    """``forward(x [B, N, dim], pos [B, N, 2]) -> [B, N, dim]`` of the blocks in ``variant``'s form."""
    mode, scope, _ = VARIANTS[variant]
    if mode is None:
        return lambda x, pos: _stack_forward(blocks, x, pos)
    options = {"backend": backend, "fullgraph": True, "dynamic": False}
    if backend == "inductor":
        options["mode"] = mode
    if scope == "stack":
        compiled = torch.compile(_stack_forward, **options)
        return lambda x, pos: compiled(blocks, x, pos)
    compiled = torch.compile(_block_forward, **options)

    def forward(x, pos):
        for block in blocks:
            x = compiled(block, x, pos)
        return x

    return forward


def _profile(fn, path: Path, rows: int = 30) -> list[dict]:
    """Profile three calls of ``fn`` (CUDA kernels); write the table to ``path``; return the top kernels."""
    from torch.profiler import ProfilerActivity, profile

    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(3):
            fn()
        torch.cuda.synchronize()
    averages = prof.key_averages()
    table = None
    for key in ("self_device_time_total", "self_cuda_time_total"):
        try:
            table = averages.table(sort_by=key, row_limit=rows, max_name_column_width=90)
            break
        except (AttributeError, KeyError, ValueError):
            continue
    path.write_text(table or "no profiler table\n")
    events = []
    for event in averages:
        us = getattr(event, "self_device_time_total", getattr(event, "self_cuda_time_total", 0.0))
        if us > 0 and getattr(getattr(event, "device_type", None), "name", "") == "CUDA":
            events.append({"kernel": event.key[:120], "ms_per_call": round(us / 3e3, 4), "calls": event.count // 3})
    events.sort(key=lambda e: -e["ms_per_call"])
    return events[:12]


def _time_ms(fn, device: torch.device) -> tuple[float, float, float]:
    """Median, p20 and p80 ms of ``fn()``: ``triton.testing.do_bench`` on CUDA, wall time on the CPU."""
    if device.type == "cuda":
        import triton

        return tuple(triton.testing.do_bench(fn, quantiles=[0.5, 0.2, 0.8]))
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return statistics.median(times), times[1], times[-2]


def run_variant(
    variant: str,
    size: str,
    streams: list[int],
    backend: str,
    out_dir: Path,
    out: Path | None = None,
    device: str | None = None,
) -> dict:
    """Time one variant for each stream count; see the module docstring for what is reported.

    ``out``: where the result is written after each stream count (a run cut later keeps the counts done).
    ``device``: default CUDA when present.
    """
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    cuda = device.type == "cuda"
    blocks, pos1 = build_blocks(size, device)
    dim = SIZES[size][0]
    results = []
    with torch.no_grad():
        for B in streams:
            gen = torch.Generator(device=device).manual_seed(B)
            x = torch.randn(B, pos1.shape[1], dim, device=device, generator=gen)
            pos = pos1.expand(B, -1, -1).contiguous()
            reference = _stack_forward(blocks, x, pos).float()  # fp32 weights, eager: every variant's reference
            if VARIANTS[variant][2]:
                bf16_linears(blocks)
            if VARIANTS[variant][0]:
                torch._dynamo.reset()  # each stream count compiles from scratch (and counts its own graphs)
            counters = dynamo_stats()["graphs"] if VARIANTS[variant][0] else 0
            forward = make_forward(blocks, variant, backend)
            _sync(device)
            t0 = time.perf_counter()
            y = forward(x, pos)  # the first call compiles
            _sync(device)
            first_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            forward(x, pos)
            _sync(device)
            second_s = time.perf_counter() - t0
            error = float((y.float() - reference).norm() / reference.norm())
            row = {
                "variant": variant,
                "streams": B,
                "tokens": pos1.shape[1],
                "blocks": len(blocks),
                "first_call_s": round(first_s, 3),
                "compile_s": round(first_s - second_s, 3) if VARIANTS[variant][0] else None,
                "graphs_compiled": dynamo_stats()["graphs"] - counters if VARIANTS[variant][0] else None,
                "rel_l2_vs_eager_fp32w": error,
                "cuda_graph": cuda,
            }
            if cuda:
                static_x = x.clone()
                graph = torch.cuda.CUDAGraph()
                with torch.cuda.graph(graph):
                    static_y = forward(static_x, pos)
                graph.replay()
                torch.cuda.synchronize()
                row["graph_equals_call"] = bool(torch.equal(static_y, y))
                timed = graph.replay
                row["top_kernels"] = _profile(timed, out_dir / f"dense_profile_{variant}_b{B}.txt")
                if variant == "eager":  # the same kernels launched one by one: the profile names their ops
                    launched = out_dir / f"dense_profile_{variant}_b{B}_launched.txt"
                    _profile(lambda f=forward, x=x, pos=pos: f(x, pos), launched)
            else:
                timed = lambda f=forward, x=x, pos=pos: f(x, pos)  # noqa: E731
            ms, p20, p80 = _time_ms(timed, device)
            dense, attention = flops(size, B)
            row.update(
                {
                    "ms": round(ms, 4),
                    "ms_p20": round(p20, 4),
                    "ms_p80": round(p80, 4),
                    "ms_per_stream": round(ms / B, 4),
                    "dense_tflop": round(dense / 1e12, 4),
                    "tflops_dense": round(dense / ms / 1e9, 1),
                    "tflops_with_attention": round((dense + attention) / ms / 1e9, 1),
                }
            )
            results.append(row)
            if out is not None:
                out.write_text(json.dumps(_header(variant, size, backend) | {"rows": results}))
            print(json.dumps({k: v for k, v in row.items() if k != "top_kernels"}), flush=True)
            if VARIANTS[variant][2]:  # the next stream count starts from the fp32 weights again
                blocks, pos1 = build_blocks(size, device)
    return _header(variant, size, backend) | {"rows": results}


def _header(variant: str, size: str, backend: str) -> dict:
    return {"variant": variant, "size": size, "backend": backend, **environment()}


def write_results(parts: list[dict], out_dir: Path) -> list[str]:
    """CSV (one row per variant and stream count), JSON and a Markdown table; returns the table's lines."""
    env = next((p for p in parts if "gpu" in p), environment())
    results_path("dense", env, ".json", out_dir).write_text(json.dumps(parts, indent=1))
    rows = [
        {**{k: v for k, v in row.items() if k != "top_kernels"}, **{k: p.get(k) for k in ("gpu", "torch", "date")}}
        for p in parts
        for row in p.get("rows", [])
    ]
    write_csv(results_path("dense", env, directory=out_dir), rows)
    eager = {r["streams"]: r["ms"] for r in rows if r["variant"] == "eager"}
    table = [
        f"{rows[0]['blocks'] if rows else '?'} StreamVGGT blocks ({rows[0]['tokens'] if rows else '?'} tokens), bf16 "
        f"autocast, CUDA graph replays, {env.get('gpu')}, torch {env.get('torch')}",
        "",
        "| variant | streams | ms per pass (p20-p80) | ms per stream | of eager | dense TFLOP/s | with attention "
        "| compile s | rel err vs eager |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        base = eager.get(r["streams"])
        ratio = "-" if not base else f"{r['ms'] / base:.2f}x"
        compile_s = "-" if r.get("compile_s") is None else f"{r['compile_s']:.1f}"
        table.append(
            f"| {r['variant']} | {r['streams']} | {r['ms']:.2f} ({r['ms_p20']:.2f}-{r['ms_p80']:.2f}) "
            f"| {r['ms_per_stream']:.2f} | {ratio} | {r['tflops_dense']} | {r['tflops_with_attention']} "
            f"| {compile_s} | {r['rel_l2_vs_eager_fp32w']:.1e} |"
        )
    for p in parts:
        if "error" in p:
            table.append(f"| {p['variant']} | - | {p['error']} | | | | | | |")
    one = [r for r in rows if r["streams"] == 1]
    if one and 1 in eager:
        best = min(one, key=lambda r: r["ms"])
        table += [
            "",
            f"Best for 1 stream: {best['variant']}, {best['ms']:.2f} ms = {best['ms'] / eager[1]:.2f}x eager "
            f"({eager[1]:.2f} ms); the issue's target on an H100: <= 6.0 ms (0.6x of 10.0 ms)",
        ]
    for p in parts:  # what limits each graph: its costliest kernels (full tables in dense_profile_*.txt)
        for row in p.get("rows", []):
            if row.get("top_kernels"):
                table += ["", f"Top kernels, {row['variant']}, {row['streams']} stream(s) (ms per pass, calls):"]
                table += [f"- {k['ms_per_call']:.3f} ms x{k['calls']}: {k['kernel']}" for k in row["top_kernels"][:6]]
    results_path("dense", env, "_dense.md", out_dir).write_text("\n".join(table) + "\n")
    return table


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variant", choices=list(VARIANTS))
    p.add_argument("--all", action="store_true", help="run every variant of --variants, each in a subprocess")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--streams", default="1,8", help="stream counts (batched frames), comma-separated")
    p.add_argument("--tiny", action="store_true", help="4 blocks of width 64 on 25 tokens (runs on a CPU)")
    p.add_argument("--device", choices=("cuda", "cpu"), default=None, help="default: cuda if present")
    # Not --backend: that is the caches' op backend in every fvkv command (as bench_kernels names it too).
    p.add_argument("--compile-backend", default="inductor", help="torch.compile backend (aot_eager: trace only)")
    p.add_argument("--variant-timeout", type=float, default=None, help="with --all: seconds per variant")
    p.add_argument("--out", type=Path, default=None, help="JSON of one variant (with --variant)")
    p.add_argument("--out-dir", type=Path, default=RESULTS_DIR)
    p.add_argument("--combine", action="store_true", help="only merge the dense_*.part.json left in --out-dir")
    args = p.parse_args(argv)
    variants = args.variants.split(",")
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        p.error(f"--variants: unknown {unknown}; choose from {list(VARIANTS)}")
    try:
        streams = [int(s) for s in args.streams.split(",")]
    except ValueError:
        p.error(f"--streams must be comma-separated ints, got {args.streams!r}")
    if not streams or min(streams) < 1:
        p.error(f"--streams must be >= 1 each, got {args.streams!r}")
    if args.device == "cpu" and not args.tiny:
        p.error("--device cpu runs the tiny configuration only (--tiny)")
    if not args.combine and not args.tiny and not torch.cuda.is_available():
        p.error("the dense benchmark needs a CUDA device at full size (torch.cuda.is_available() is False); use --tiny")
    if not args.all and not args.combine and args.variant is None:
        p.error("give --variant NAME, or --all")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    if args.combine:
        parts = [json.loads(f.read_text()) for f in sorted(args.out_dir.glob("dense_*.part.json"))]
        print("\n".join(write_results(parts, args.out_dir)))
        return 0
    if not args.all:
        size = "tiny" if args.tiny else "full"
        run_variant(args.variant, size, streams, args.compile_backend, args.out_dir, args.out, args.device)
        return 0
    parts = []
    for variant in variants:
        part = args.out_dir / f"dense_{variant}.part.json"
        part.unlink(missing_ok=True)
        cmd = [sys.executable, __file__, "--variant", variant, "--out", str(part), "--out-dir", str(args.out_dir)]
        cmd += ["--streams", args.streams, "--compile-backend", args.compile_backend]
        cmd += ["--tiny"] if args.tiny else []
        cmd += ["--device", args.device] if args.device else []
        with tempfile.TemporaryDirectory(prefix="fvkv-inductor-") as cache:
            env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache, "TRITON_CACHE_DIR": os.path.join(cache, "triton")}
            try:
                done = subprocess.run(cmd, check=False, env=env, timeout=args.variant_timeout)
                error = None if done.returncode == 0 else f"exit {done.returncode}"
            except subprocess.TimeoutExpired:
                error = f"cut at --variant-timeout {args.variant_timeout:g} s"
        if part.exists():  # a cut variant keeps the stream counts it finished
            parts.append({**json.loads(part.read_text()), **({"error": error} if error else {})})
        else:
            parts.append({"variant": variant, "error": error or "no result written"})
    print("\n".join(write_results(parts, args.out_dir)))
    # The part files stay until the results are written: a run killed before then keeps them for --combine.
    for part in args.out_dir.glob("dense_*.part.json"):
        part.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
