"""``fvkv diagnose``: measure what frame-level and token-level retention do to attention, under one budget.

Runs the same stream through one cache per policy (default ``kcenter``, ``fifo`` and ``token_diversity``),
all holding the same number of tokens per layer (first frame + M frames + the current frame), and at every
frame and global layer measures, over the keys the new frame attends to:

- the directional contrast ``Delta_k = A_R - A_N`` (R = keys of the last ``--window`` frames) and the
  paper's bound ``1 - (1/2) sum_t w_t sigma_t^2 - A_N``;
- the attention entropy and effective memory size ``s_eff = exp(H)`` of a sample of the new frame's queries;
- the mean per-frame directional dispersion of the retained keys;
- the k-center covering radius of the retained frames over every frame seen;
- which frames (or which share of each frame's tokens) the cache holds, and its memory.

By default the stream is the demo's simulated camera route (its keys stand in for its queries); with
``--checkpoint`` it is StreamVGGT's global attention on ``--input`` frames, with the real post-RoPE queries
(see :mod:`fvkv.diagnostics.runners`).

Writes ``diagnose.csv`` (one row per frame, policy and layer), ``summary.txt`` and ``summary.json``, and
PNG plots: ``delta_k.png``, ``s_eff.png`` (with each policy's difference to FIFO below, where equal budgets
otherwise draw one line), ``memory.png`` and ``retention_<policy>.png`` per policy. A stream too short for
the caches to fill is summarised over every frame, with a line saying so; a measure no frame defines (the
contrast of a stream no longer than the window) reads ``n/a``.

The simulated-stream flags and the one-line usage errors (exit status 2) are shared with ``fvkv drift``.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from fvkv.cli._errors import usage_error
from fvkv.cli.options import add_device_argument, add_retention_arguments, resolve_device, retention_from_args


# ---------------------------------------------------------------------------------------------- shared helpers
def add_simulation_arguments(p) -> None:
    """The flags of the simulated camera-route stream (:class:`fvkv.synthetic.SyntheticStreamSpec`)."""
    p.add_argument("--layers", type=int, default=2, help="layers of the simulated model")
    p.add_argument("--heads", type=int, default=4, help="attention heads of the simulated model")
    p.add_argument("--tokens", type=int, default=32, help="tokens per frame of the simulated model")
    p.add_argument("--head-dim", type=int, default=32, help="head dimension of the simulated model")
    p.add_argument("--places", type=int, default=12, help="distinct places on the simulated route")
    p.add_argument(
        "--noise", type=float, default=0.6, help="token noise of the simulated keys relative to their place direction"
    )


def check_simulation_arguments(args: argparse.Namespace, command: str) -> None:
    for option in ("layers", "heads", "tokens", "head_dim", "places"):
        if getattr(args, option) < 1:
            usage_error(command, f"--{option.replace('_', '-')} must be >= 1, got {getattr(args, option)}")
    if not (math.isfinite(args.noise) and args.noise >= 0):
        usage_error(command, f"--noise must be a finite number >= 0, got {args.noise}")


def simulation_spec(args: argparse.Namespace, frames: int, seed: int):
    from fvkv.synthetic import SyntheticStreamSpec

    return SyntheticStreamSpec(
        frames=frames,
        num_layers=args.layers,
        num_heads=args.heads,
        tokens_per_frame=args.tokens,
        head_dim=args.head_dim,
        num_places=args.places,
        noise=args.noise,
        seed=seed,
    )


# ---------------------------------------------------------------------------------------------- fvkv diagnose
def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fvkv diagnose``."""
    from fvkv.diagnostics.runners import DEFAULT_POLICIES
    from fvkv.policies import POLICIES

    p = subparsers.add_parser(
        "diagnose",
        help="directional contrast, attention entropy, coverage and memory of several policies "
        "under one budget (CSV + PNG)",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--frames", type=int, default=300, help="stream length (simulated stream), or the most frames read from --input"
    )
    add_retention_arguments(
        p,
        which=("mid_capacity", "seed", "backend"),
        helps={
            "mid_capacity": "M: each cache holds first frame + M frames + the current frame, in tokens",
            "seed": "seed of the simulated stream, of the query sample and of the random policy",
            "backend": "op backend of the frame-level caches (token_diversity runs on torch)",
        },
    )
    p.add_argument(
        "--policies",
        nargs="+",
        default=list(DEFAULT_POLICIES),
        choices=list(POLICIES),
        help="policies to compare under the same budget",
    )
    p.add_argument(
        "--window",
        type=int,
        default=4,
        help="w: R = keys of the last w frames (the query's own frame included), N = the rest",
    )
    p.add_argument(
        "--queries",
        type=int,
        default=16,
        help="queries sampled from the new frame's tokens per frame (the same for every policy)",
    )
    p.add_argument(
        "--probe-layers", type=int, nargs="+", default=None, help="global layers to measure (omitted: every layer)"
    )
    p.add_argument("--heatmap-layer", type=int, default=0, help="layer whose retention the heatmaps show")
    add_simulation_arguments(p)
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="StreamVGGT checkpoint: diagnose StreamVGGT's global attention instead of the simulation",
    )
    p.add_argument(
        "--input", type=Path, default=None, help="with --checkpoint: folder of images, a video file, or one image"
    )
    p.add_argument("--stride", type=int, default=1, help="with --checkpoint: keep every n-th input frame")
    add_device_argument(p)
    p.add_argument("--out", type=Path, default=Path("fvkv-diagnose"), help="output folder")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plots")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=run)
    return p


def _check_args(args: argparse.Namespace) -> None:
    for option, minimum in (("frames", 1), ("window", 1), ("queries", 1), ("stride", 1), ("heatmap_layer", 0)):
        if getattr(args, option) < minimum:
            usage_error("diagnose", f"--{option.replace('_', '-')} must be >= {minimum}, got {getattr(args, option)}")
    check_simulation_arguments(args, "diagnose")
    if len(set(args.policies)) != len(args.policies):
        usage_error("diagnose", f"--policies lists a policy twice: {args.policies}")
    if args.checkpoint is None and args.input is not None:
        usage_error("diagnose", "--input needs --checkpoint (without it the stream is simulated)")
    if args.checkpoint is not None:
        if args.input is None:
            usage_error("diagnose", "--checkpoint needs --input (a folder of images, a video or an image)")
        if not args.checkpoint.is_file():
            usage_error("diagnose", f"checkpoint not found: {args.checkpoint}")
        if not args.input.exists():
            usage_error("diagnose", f"input not found: {args.input}")


def run(args: argparse.Namespace) -> int:
    """Run ``fvkv diagnose`` for parsed arguments; returns the exit status (user errors: see fvkv.cli.main)."""
    import torch

    from fvkv.diagnostics.runners import diagnose_simulated, diagnose_streamvggt, write_outputs

    _check_args(args)
    retention = retention_from_args(args, command="diagnose")
    device = resolve_device(args.device, command="diagnose")
    if device.type == "cpu":
        # The per-frame work is many tiny ops; intra-op threads only add wake-up latency (see fvkv demo).
        torch.set_num_threads(1)
    common = dict(
        policies=args.policies,
        retention=retention,
        window=args.window,
        queries=args.queries,
        probe_layers=args.probe_layers,
        heatmap_layer=args.heatmap_layer,
        progress=not args.no_progress,
    )
    # Bad input the library rejects (ValueError, a missing StreamVGGT) becomes fvkv.cli.main's one-line error.
    if args.checkpoint is None:
        result = diagnose_simulated(simulation_spec(args, args.frames, retention.seed), device=device, **common)
    else:
        # The module, not the names, so a test can stand in a small model for load_streamvggt.
        import fvkv.integrations.streamvggt as adapter

        model = adapter.load_streamvggt(args.checkpoint, device=device)
        result = diagnose_streamvggt(
            model, args.input, device=device, stride=args.stride, max_frames=args.frames, **common
        )
    written = write_outputs(result, args.out, plot=not args.no_plot)
    print(result.summary_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
