"""``fvkv eval recon|depth|pose``: the paper's evaluation tables from the command line.

Only argparse is imported here; the evaluation code (numpy, torch, open3d, opencv, the model) is
imported when a command runs. The protocol is summarised in ``docs/eval.md``.
"""

from __future__ import annotations

import argparse

from fvkv.cli._errors import usage_error
from fvkv.cli.options import (
    DEFAULT_WHICH,
    add_device_argument,
    add_retention_arguments,
    int_at_least,
    resolve_device,
    retention_from_args,
    retention_label,
)

_TASK_HELP = {
    "recon": "multi-view reconstruction on 7-Scenes and NRGBD (Acc, Comp, NC)",
    "depth": "video depth on Bonn (Abs Rel, delta < 1.25)",
    "pose": "camera pose on TUM-dynamics (ATE, RPE trans, RPE rot)",
}
_TASK_DATASETS = {"recon": ("7scenes", "nrgbd"), "depth": ("bonn",), "pose": ("tum",)}


_positive_int = int_at_least(1)
_non_negative_int = int_at_least(0)


def _common(parser: argparse.ArgumentParser, task: str) -> None:
    data = parser.add_argument_group("data")
    data.add_argument(
        "--data",
        required=True,
        metavar="ROOT",
        help="folder holding the datasets (7scenes/, neural_rgbd/, bonn/, tum/) or, with one "
        "--dataset, that dataset's own folder",
    )
    data.add_argument(
        "--dataset",
        action="append",
        choices=_TASK_DATASETS[task],
        help="evaluate only this dataset (repeatable; default: every one present)",
    )
    data.add_argument(
        "--sequences", nargs="+", metavar="NAME", help="only these sequences or scenes (needs a single --dataset)"
    )
    data.add_argument("--start", type=_non_negative_int, help="first frame (default: the protocol's)")
    data.add_argument("--stride", type=_positive_int, help="frame stride (default: the protocol's)")
    data.add_argument("--max-frames", type=_positive_int, help="frame cap after the stride (default: the protocol's)")
    data.add_argument(
        "--strict",
        action="store_true",
        help="fail, listing them, when any dataset, scene or sequence of the protocol is missing "
        "(default: evaluate what is there, warn and record what is missing)",
    )

    model = parser.add_argument_group("model")
    model.add_argument("--checkpoint", metavar="PATH", help="StreamVGGT checkpoint")
    model.add_argument(
        "--predictor",
        metavar="MODULE:NAME",
        help="instead of --checkpoint: a callable predictor(frames) -> per-frame dicts",
    )
    add_device_argument(model)
    # The camera head's cache follows frame slots: token-level policies do not apply to StreamVGGT.
    add_retention_arguments(
        model,
        which=(*DEFAULT_WHICH, "unbounded"),
        frame_policies_only=True,
        show_defaults=True,
        helps={
            "mid_capacity": "M, frames in each layer's mid-term bank (the paper reports 12, 16, 24)",
            "unbounded": "no eviction: each sequence runs with M = its length, i.e. StreamVGGT's full KV "
            "cache (short sequences only)",
        },
    )
    model.add_argument("--cuda-graph", action="store_true", help="replay the frame step as a CUDA graph")

    out = parser.add_argument_group("output")
    out.add_argument("--out", metavar="DIR", help=f"result folder (default: fvkv_eval/{task})")
    out.add_argument("--label", help="name of this run's row in the tables")
    out.add_argument("--no-progress", action="store_true", help="no per-sequence progress bars")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fvkv eval`` with its ``recon``, ``depth`` and ``pose`` sub-commands."""
    parser = subparsers.add_parser(
        "eval",
        help="the FrameVGGT paper's evaluation protocol (recon | depth | pose)",
        description="Stream each sequence through StreamVGGT with fvkv's bounded cache and write the paper's "
        "tables (CSV + markdown) with the paper's numbers beside. Under torchrun, sequences are "
        "sharded over ranks.",
    )
    tasks = parser.add_subparsers(dest="eval_task", metavar="TASK")
    parser.set_defaults(func=lambda args: usage_error("eval", "a task is needed: recon, depth or pose (see --help)"))

    recon = tasks.add_parser("recon", help=_TASK_HELP["recon"], description=_TASK_HELP["recon"])
    _common(recon, "recon")
    group = recon.add_argument_group("protocol variant")
    group.add_argument(
        "--depth-source",
        choices=("proj", "raw"),
        default="proj",
        help="7-Scenes GT depth: frame-*.depth.proj.png (default; made by SimpleRecon's "
        "data_scripts/7scenes_preprocessing.py) or the raw frame-*.depth.png, registered to "
        "the RGB camera on load the same way",
    )
    group.add_argument(
        "--nrgbd-nan-poses",
        choices=("drop", "identity"),
        default="drop",
        help="NRGBD frames with a nan pose: drop them before the stride (default) or keep them with "
        "an identity pose as StreamVGGT/CUT3R do",
    )
    group.add_argument(
        "--align",
        choices=("median", "umeyama"),
        default="median",
        help="median z + sigma scale (default, StreamVGGT/CUT3R) or Umeyama Sim(3) first",
    )
    group.add_argument("--no-icp", action="store_true", help="skip the point-to-point ICP refinement")
    group.add_argument("--crop", type=_positive_int, default=224, help="central crop evaluated (default 224)")
    group.add_argument(
        "--points",
        choices=("head", "depth"),
        default="head",
        help="point head (default) or depth head unprojected with the predicted cameras",
    )
    group.add_argument(
        "--variant", choices=("standard", "long3d"), default="standard", help="standard protocol or the Long3D variant"
    )
    group.add_argument("--long3d-every", type=_positive_int, default=10, help="Long3D: every n-th frame")
    group.add_argument(
        "--long3d-pred-fraction",
        type=float,
        help="Long3D: keep this random fraction of predicted points first (paper: 0.02)",
    )
    recon.set_defaults(func=run_cli, eval_task="recon")

    depth = tasks.add_parser("depth", help=_TASK_HELP["depth"], description=_TASK_HELP["depth"])
    _common(depth, "depth")
    group = depth.add_argument_group("protocol variant")
    group.add_argument(
        "--align",
        choices=("scale", "scale&shift", "scale&shift-l1", "scale&shift-adam"),
        default="scale",
        help="one scale per sequence by an L1 fit (default); scale and shift by least squares, by "
        "the exact L1 minimum, or by StreamVGGT's Adam L1 fit (lr 1e-4, 1000 steps; slow)",
    )
    group.add_argument("--max-depth", type=float, default=70.0, help="GT depth cap in metres (default 70)")
    group.add_argument(
        "--height-rounding",
        choices=("floor", "round"),
        default="floor",
        help="model height for 640x480: floor -> 518x378 (default, the depth loader), round -> 518x392",
    )
    group.add_argument(
        "--pairing",
        choices=("index", "timestamp"),
        default="index",
        help="RGB-depth pairing: by list index (default, the common preparation) or timestamp",
    )
    depth.set_defaults(func=run_cli, eval_task="depth")

    pose = tasks.add_parser("pose", help=_TASK_HELP["pose"], description=_TASK_HELP["pose"])
    _common(pose, "pose")
    group = pose.add_argument_group("protocol variant")
    group.add_argument(
        "--height-rounding",
        choices=("floor", "round"),
        default="round",
        help="model height for 640x480: round -> 518x392 (default, the pose loader), floor -> 518x378",
    )
    group.add_argument("--max-diff", type=float, default=0.02, help="RGB-GT timestamp association limit (s)")
    pose.set_defaults(func=run_cli, eval_task="pose")
    return parser


def options_from_args(args):
    """The :class:`~fvkv.eval.tasks.EvalOptions` named by parsed arguments."""
    from fvkv.eval.tasks import EvalOptions

    task = args.eval_task
    common = {"task": task, "start": args.start, "stride": args.stride, "max_frames": args.max_frames}
    if task == "recon":
        return EvalOptions(
            **common,
            depth_source=args.depth_source,
            nan_poses=args.nrgbd_nan_poses,
            align=args.align,
            icp=not args.no_icp,
            crop=args.crop,
            points=args.points,
            variant=args.variant,
            long3d_every=args.long3d_every,
            long3d_pred_fraction=args.long3d_pred_fraction,
        )
    if task == "depth":
        return EvalOptions(
            **common,
            depth_align=args.align,
            max_depth=args.max_depth,
            height_rounding=args.height_rounding,
            pairing=args.pairing,
        )
    return EvalOptions(**common, height_rounding=args.height_rounding, max_diff=args.max_diff)


def run_cli(args) -> int:
    """Run ``fvkv eval <task>`` for parsed arguments; returns the exit status."""
    from fvkv.cli._predictors import load_callable, streamvggt_predictor
    from fvkv.eval.runner import run_evaluation

    task = args.eval_task
    if (args.checkpoint is None) == (args.predictor is None):
        raise SystemExit("fvkv eval: give exactly one of --checkpoint PATH or --predictor MODULE:NAME")
    retention = retention_from_args(args, command=f"eval {task}")
    options = options_from_args(args)
    try:
        # Missing or malformed dataset files are the user's to fix: say which, without a traceback.
        datasets, missing = find_data(args, task, options)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"fvkv eval {task}: {err}") from err
    if args.predictor is not None:
        try:
            predictor = load_callable(args.predictor)
        except (ImportError, ValueError) as err:
            raise SystemExit(f"fvkv eval {task}: {err}") from err
        label = args.label or args.predictor
    else:
        device = resolve_device(args.device, command=f"eval {task}")
        predictor = streamvggt_predictor(
            args.checkpoint,
            device=device,
            outputs=options.outputs(),
            retention=retention,
            stream_options={"cuda_graph": True} if args.cuda_graph else None,
        )
        default_label = "StreamVGGT (unbounded)" if retention.is_unbounded else f"fvkv {retention_label(retention)}"
        label = args.label or default_label
    run_evaluation(
        options,
        datasets,
        predictor,
        args.out or f"fvkv_eval/{task}",
        label=label,
        retention=retention,
        progress=not args.no_progress,
        run_info={
            "data": str(args.data),
            "checkpoint": args.checkpoint,
            "predictor": args.predictor,
            "strict": args.strict,
            "retention": retention.to_dict() if args.predictor is None else None,
        },
        missing=missing,
    )
    return 0


def find_data(args, task: str, options):
    """The sequences to evaluate per dataset, and what of the protocol is missing under ``--data``.

    A partial download evaluates what is there (the runner warns and records the rest) unless ``--strict``;
    when nothing at all is found, or with ``--strict`` when anything is missing, FileNotFoundError lists every
    missing dataset, scene or sequence with the paths looked for.
    """
    from pathlib import Path

    from fvkv.eval.datasets import DATASETS, folder_candidates, load_dataset, resolve_roots

    missing: list = []
    roots = resolve_roots(args.data, task, args.dataset, missing=missing)
    if args.sequences and len(roots) != 1:
        raise ValueError(f"--sequences needs a single --dataset (found {', '.join(roots)})")
    datasets = {
        name: load_dataset(
            name,
            root,
            sequences=args.sequences,
            start=args.start,
            stride=args.stride,
            max_frames=args.max_frames,
            missing=missing,
            **options.reader_options(name),
        )
        for name, root in roots.items()
    }
    datasets = {name: seqs for name, seqs in datasets.items() if seqs}
    listing = "\n".join(f"  {item}" for item in missing)
    if not datasets:
        # A task of one dataset also reads --data as that dataset's own folder: name the folders looked for in it.
        looked = [
            f"no folder {' or '.join(map(str, folder_candidates(args.data, name)))}, so {args.data} was read as "
            f"the {DATASETS[name].title} folder itself"
            for name, root in roots.items()
            if Path(root) == Path(args.data)
        ]
        head = f"nothing to evaluate under {args.data}: " + "".join(f"{text}; " for text in looked)
        raise FileNotFoundError(f"{head}{len(missing)} missing:\n{listing}")
    if missing and args.strict:
        raise FileNotFoundError(f"--strict: {len(missing)} missing under {args.data}:\n{listing}")
    return datasets, missing
