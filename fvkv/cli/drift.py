"""``fvkv drift``: how far each bounded policy drifts from the unbounded model, with no ground truth.

Runs the same frames through the unbounded model (every frame kept) and through one cache per policy variant
under one budget (first frame + M frames + the current frame per layer; with ``--anchors-from-mid B`` each
frame-level policy also as ``<policy>+anchors``, B anchors taken out of M: B anchors + M - B mid-term frames,
the same pool), and
reports, per variant, global layer and frame:

- the relative error ``||o - o_full|| / ||o_full||`` of the new frame's attention output against
  full-history attention, **teacher-forced**: every cache is fed the unbounded run's own keys, values and
  queries, so errors do not compound;
- with StreamVGGT, **free-running** (each variant's own stream through ``stream()``): the same attention
  error, and the outputs against the unbounded model's: depth AbsRel after median scaling, the point-map
  error ``mean |p - p_ref| / mean |p_ref|``, and ATE / RPE of the camera trajectory after Sim(3) alignment.

Without a model the stream is the simulated camera route of ``fvkv demo`` (teacher-forced only; its keys act
as queries and as values). With ``--checkpoint PATH --input FRAMES`` it is StreamVGGT on your frames; with
``--random-weights`` a StreamVGGT with random weights (``--model-size full``, or ``tiny`` for a quick CPU
run) on ``--input`` or, without it, a synthetic video (a pan over a texture and back). GPU when present.

Writes ``drift_attention.csv`` (one row per frame, variant and layer), ``drift_outputs.csv`` (free runs: one
row per frame and variant), ``drift_summary.json`` and ``drift_summary.txt`` (variants ranked by the
teacher-forced error at the last frame), and the plots ``drift_attention.png``, ``drift_layers.png`` and
``drift_outputs.png`` (log scale, one line per variant). ``--replot DIR`` runs nothing and makes the text and
plots of a finished run in DIR again from its CSVs and JSON (a run cut off before plotting, or ``--no-plot``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from fvkv.cli._errors import usage_error
from fvkv.cli.diagnose import (
    add_simulation_arguments,
    check_simulation_arguments,
    simulation_spec,
)
from fvkv.cli.options import add_device_argument, add_retention_arguments, resolve_device, retention_from_args

SIMULATED_FRAMES, STREAMVGGT_FRAMES = 300, 100


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fvkv drift``."""
    from fvkv.diagnostics.drift import DRIFT_POLICIES
    from fvkv.policies import POLICIES

    p = subparsers.add_parser(
        "drift",
        help="drift of each bounded policy from the unbounded model: attention, depth, points, poses "
        "(no ground truth; CSV + PNG)",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help=f"stream length (default {SIMULATED_FRAMES} simulated, {STREAMVGGT_FRAMES} for StreamVGGT: "
        "the unbounded reference keeps every frame, about 102 MB each at 518x392 in bf16); the most "
        "frames read from --input",
    )
    add_retention_arguments(
        p,
        which=("mid_capacity", "anchor_gap", "tau_conf", "tau_novel", "anchor_window", "seed", "backend"),
        helps={
            "mid_capacity": "M: every cache holds first frame + M frames + the current frame",
            "seed": "seed of the simulated stream or the random weights, of the query sample and of the random policy",
            "backend": "op backend of the frame-level caches (token_diversity runs on torch)",
        },
    )
    p.add_argument(
        "--policies",
        nargs="+",
        default=list(DRIFT_POLICIES),
        choices=list(POLICIES),
        help="policies to compare under the same budget",
    )
    p.add_argument(
        "--anchors-from-mid",
        type=int,
        default=4,
        metavar="B",
        help="StreamVGGT also runs each frame-level policy as '<policy>+anchors': B anchors taken out of M "
        "(B anchors + M - B mid-term frames, the same pool; fed by the depth confidence, image and pose); 0: no "
        "anchor variants. The simulated stream has no such statistics and runs none",
    )
    # Elsewhere --anchors B adds B slots to the pool; here the variants take them out of M. The old spelling
    # is refused by name rather than read with either meaning (argparse would take it as an abbreviation).
    p.add_argument("--anchors", dest="anchors_old_spelling", default=None, help=argparse.SUPPRESS)
    p.add_argument(
        "--queries",
        type=int,
        default=256,
        help="query tokens sampled per frame for the attention errors (the same for every variant)",
    )
    add_simulation_arguments(p)
    p.add_argument(
        "--values",
        choices=("keys", "stream"),
        default="keys",
        help="simulated stream: the attention values (the keys, which carry the route's places, or the "
        "stream's white-noise values)",
    )
    source = p.add_mutually_exclusive_group()
    source.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="StreamVGGT checkpoint: measure StreamVGGT (needs --input) instead of the simulation",
    )
    source.add_argument(
        "--random-weights",
        action="store_true",
        help="measure a StreamVGGT with random weights (built from the installed streamvggt package's classes)",
    )
    p.add_argument(
        "--model-size",
        choices=("full", "tiny"),
        default="full",
        help="with --random-weights: StreamVGGT's architecture (frames 518x392), or a 2-block model "
        "for a quick CPU run (frames 70x56)",
    )
    p.add_argument(
        "--input",
        type=Path,
        default=None,
        help="frames (a folder of images, a video or an image); needed with --checkpoint, optional with "
        "--random-weights (default: a synthetic pan over a texture and back)",
    )
    p.add_argument("--stride", type=int, default=1, help="keep every n-th input frame")
    p.add_argument(
        "--no-free-running",
        action="store_true",
        help="StreamVGGT: teacher-forced only (skip each variant's own stream)",
    )
    add_device_argument(p)
    p.add_argument("--out", type=Path, default=Path("fvkv-drift"), help="output folder")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--replot",
        type=Path,
        default=None,
        metavar="DIR",
        help="run nothing: write drift_summary.txt and the plots of the finished run in DIR again, from its "
        "CSVs and JSON (e.g. a GPU run cut off before plotting)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=run)
    return p


def _check_args(args: argparse.Namespace) -> None:
    if args.anchors_old_spelling is not None:
        usage_error(
            "drift",
            "--anchors is not a drift flag: the '+anchors' variants take B anchors out of M, "
            f"--anchors-from-mid {args.anchors_old_spelling}",
        )
    for option, minimum in (("frames", 1), ("queries", 1), ("stride", 1), ("anchors_from_mid", 0)):
        value = getattr(args, option)
        if value is not None and value < minimum:
            usage_error("drift", f"--{option.replace('_', '-')} must be >= {minimum}, got {value}")
    check_simulation_arguments(args, "drift")
    if len(set(args.policies)) != len(args.policies):
        usage_error("drift", f"--policies lists a policy twice: {args.policies}")
    model = args.checkpoint is not None or args.random_weights
    if not model:
        for flag, given in (
            ("--input", args.input is not None),
            ("--no-free-running", args.no_free_running),
            ("--model-size", args.model_size != "full"),
        ):
            if given:
                usage_error(
                    "drift", f"{flag} needs --checkpoint or --random-weights (without them the stream is simulated)"
                )
    if args.checkpoint is not None:
        if args.input is None:
            usage_error("drift", "--checkpoint needs --input (a folder of images, a video or an image)")
        if not args.checkpoint.is_file():
            usage_error("drift", f"checkpoint not found: {args.checkpoint}")
        if args.model_size != "full":
            usage_error("drift", "--model-size applies to --random-weights only (a checkpoint fixes the model)")
    if args.input is not None and not args.input.exists():
        usage_error("drift", f"input not found: {args.input}")


def _replot(args: argparse.Namespace) -> int:
    from fvkv.diagnostics.drift_files import replot_drift

    for flag, given in (
        ("--checkpoint", args.checkpoint is not None),
        ("--random-weights", args.random_weights),
        ("--input", args.input is not None),
        ("--no-plot", args.no_plot),
    ):
        if given:
            usage_error("drift", f"--replot runs nothing: {flag} does not apply")
    try:
        result, written = replot_drift(args.replot)
    except (FileNotFoundError, ValueError) as err:
        usage_error("drift", f"--replot: {err}")
    print(result.summary_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``fvkv drift`` for parsed arguments; returns the exit status (user errors: see fvkv.cli.main)."""
    import torch

    from fvkv.diagnostics.drift import drift_simulated
    from fvkv.diagnostics.drift_files import write_drift_outputs

    if args.replot is not None:
        return _replot(args)
    _check_args(args)
    retention = retention_from_args(args, command="drift")
    device = resolve_device(args.device, command="drift")
    if device.type == "cpu":
        # Many small ops per frame: intra-op threads only add wake-up latency on the simulated stream.
        torch.set_num_threads(1 if args.checkpoint is None and not args.random_weights else torch.get_num_threads())
    common = dict(policies=args.policies, retention=retention, queries=args.queries, progress=not args.no_progress)
    try:
        if args.checkpoint is None and not args.random_weights:
            spec = simulation_spec(args, args.frames or SIMULATED_FRAMES, retention.seed)
            result = drift_simulated(spec, values=args.values, device=device, **common)
        else:
            result = _run_streamvggt(args, retention, device, common)
    except torch.cuda.OutOfMemoryError:  # other bad input: fvkv.cli.main's one-line error
        usage_error(
            "drift",
            f"out of GPU memory on {device}: the unbounded reference keeps all "
            f"{args.frames or STREAMVGGT_FRAMES} frames; lower --frames (or --queries)",
        )
    written = write_drift_outputs(result, args.out, plot=not args.no_plot)
    print(result.summary_text())
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _run_streamvggt(args, retention, device, common):
    from fvkv.diagnostics.drift import drift_variants
    from fvkv.diagnostics.drift_model import drift_streamvggt
    from fvkv.diagnostics.stand_ins import VIDEO_SIZES, random_streamvggt, synthetic_video

    frames_cap = args.frames or STREAMVGGT_FRAMES
    # The budget is checked before a model is built (a full-size one takes a while).
    drift_variants(retention, args.policies, anchors_from_mid=args.anchors_from_mid)
    try:
        if args.random_weights:
            model = random_streamvggt(args.model_size, device=device, seed=retention.seed)
        else:
            # The module, not the names, so a test can stand in a small model for load_streamvggt.
            import fvkv.integrations.streamvggt as adapter

            model = adapter.load_streamvggt(args.checkpoint, device=device)
    except ImportError as err:
        usage_error("drift", err)
    if args.input is not None:
        frames = args.input
    else:
        frames = synthetic_video(frames_cap, *VIDEO_SIZES[args.model_size], seed=retention.seed)
    return drift_streamvggt(
        model,
        frames,
        anchors_from_mid=args.anchors_from_mid,
        free_running=not args.no_free_running,
        device=device,
        stride=args.stride,
        max_frames=frames_cap,
        **common,
    )
