"""``fvkv stream INPUT... --checkpoint PATH --out DIR``: run an installed StreamVGGT on folders or videos.

Writes per-frame depth and confidence (``depth/NNNNNN.npy``, ``conf/NNNNNN.npy``, float32 [H, W]), the
camera trajectory in TUM format (``poses_tum.txt``: ``t tx ty tz qx qy qz qw``, camera-to-world), a fused
point cloud (``points.ply``, the most confident points of every ``--cloud-every``-th frame) and a JSON log
of per-frame latency and memory (``log.json``); ``--export glb,colmap`` adds ``points.glb`` and a COLMAP scene
(``colmap/``, see :mod:`fvkv.cli._colmap`). ``--memory 8GiB`` picks ``--mid-capacity`` from a budget before the
model is built (:mod:`fvkv.cli._memory`).

Every file is written under a temporary name and renamed when whole. ``log.json`` says whether the run
finished: ``"complete": true`` once every file is written; a run that failed or was interrupted leaves
``"complete": false``, its ``"status"`` and ``"error"``, and ``"frames"``: how many frames' files it wrote
(with the trajectory and cloud of those frames); a killed process leaves the running marker, whose ``"frames"``
is refreshed every second. An ``--out`` that holds files is refused unless
``--overwrite``, which deletes the earlier run there first (and refuses a folder holding anything else).
Inputs, the checkpoint and ``--out`` are checked before the model is built.

One INPUT writes these into ``--out``. Several (or ``--lanes B``) run the inputs as independent streams,
B at a time in one batched step (lanes that inputs join and leave), and write each input's files into its
own folder ``--out/<name>`` (the input's file or folder name), with ``summary.json`` and the aggregate
frames/s over all inputs. Inputs whose frames differ in size cannot share a batch: they are grouped by frame
size and each group runs through the lanes in turn. An input that fails mid-stream (a corrupt image, a refused
frame) ends alone: the others run to their end, each input's ``log.json`` says how it ended, and the command
exits with status 1 naming the inputs that failed. Under ``torchrun --nproc_per_node G -m fvkv stream ...``
the inputs are dealt round-robin over the G processes (one GPU each, each with its own lanes).

``--checkpoint-every K`` keeps a checkpoint of the stream in ``--out/resume/`` (every K frames and at a Ctrl-C, which
lets the frame in flight finish first; a second Ctrl-C stops at once); ``--resume DIR``, with the command the run
was started with, goes on from that checkpoint into DIR, and the completed folder equals an uninterrupted run's.
It refuses a complete run, and a folder of another input or other options. One INPUT only.

``--random-weights`` runs a StreamVGGT with random weights instead of a checkpoint (``--model-size tiny``: a
2-block model whose frames are resized to 70 pixels wide, for a whole run on a CPU in seconds; without INPUT
it streams a synthetic pan). It exercises the pipeline, not the model's quality.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fvkv.cli._out import check_fresh, check_writable, clear
from fvkv.cli.options import (
    DEFAULT_WHICH,
    add_device_argument,
    add_retention_arguments,
    fraction,
    int_at_least,
    resolve_device,
    retention_from_args,
)
from fvkv.view.cli import add_view_arguments

#: What the stream writes: every output StreamVGGT's heads give.
_OUTPUTS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")
#: What one input's run writes into its folder (``--overwrite`` deletes only these).
RUN_FILES = ("depth", "conf", "poses_tum.txt", "points.ply", "points.glb", "colmap", "log.json", "resume")
#: Seconds between two refreshes of a running stream's marker (``log.json``, ``"frames"`` so far): what a killed
#: process (no chance to write its own end) leaves.
MARKER_EVERY_S = 1.0
#: Frames of the synthetic pan that ``--random-weights`` streams without INPUT (unless ``--max-frames``).
SYNTHETIC_FRAMES = 16


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fvkv stream``."""
    p = subparsers.add_parser(
        "stream",
        help="run StreamVGGT with fvkv's bounded cache on folders or videos",
        description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "input",
        type=Path,
        nargs="*",
        help="folder of images, video file, image, camera index (0) or stream URL (rtsp://...); several: lanes "
        "(optional with --random-weights: a synthetic pan)",
    )
    model = p.add_mutually_exclusive_group()
    model.add_argument("--checkpoint", type=Path, default=None, help="StreamVGGT checkpoint (torch state dict)")
    model.add_argument(
        "--random-weights",
        action="store_true",
        help="a StreamVGGT with random weights instead of a checkpoint (built from the installed streamvggt "
        "package's classes): try the pipeline without weights",
    )
    p.add_argument(
        "--model-size",
        choices=("full", "tiny"),
        default="full",
        help="with --random-weights: StreamVGGT's architecture, or a 2-block model with frames resized to 70 "
        "pixels wide (a CPU run in seconds)",
    )
    # None until run() resolves it, so that an --out beside --resume is seen; "%(default).0s" prints nothing, in
    # place of the help formatter's "(default: None)".
    p.add_argument("--out", type=Path, default=None, help="output folder (default: fvkv-stream)%(default).0s")
    p.add_argument(
        "--overwrite", action="store_true", help="replace the earlier run in --out (deleted first) instead of refusing"
    )
    # The camera head's cache follows frame slots: token-level policies do not apply here.
    add_retention_arguments(p, frame_policies_only=True, which=(*DEFAULT_WHICH, "memory"))
    p.add_argument(
        "--checkpoint-every",
        type=int_at_least(1),
        default=None,
        metavar="K",
        help="keep a checkpoint of the stream in --out/resume/ every K frames and at a Ctrl-C (one INPUT)",
    )
    p.add_argument(
        "--resume",
        type=Path,
        default=None,
        metavar="DIR",
        help="go on with the interrupted run in DIR (give the command it was started with; it writes into DIR)",
    )
    p.add_argument("--stride", type=int_at_least(1), default=1, help="keep every n-th frame")
    p.add_argument("--max-frames", type=int_at_least(1), default=None, help="stop after this many frames (per input)")
    p.add_argument(
        "--lanes",
        type=int_at_least(1),
        default=None,
        help="streams run together in one batched step (default: 1); each input is written to --out/<name>",
    )
    add_device_argument(p)
    p.add_argument(
        "--cuda-graph", action="store_true", help="replay every frame after the first as CUDA graphs (CUDA only)"
    )
    p.add_argument("--cloud-every", type=int_at_least(1), default=5, help="fuse the points of every n-th frame")
    p.add_argument(
        "--cloud-quantile",
        type=fraction,
        default=0.5,
        help="keep points whose confidence is above this quantile of their frame",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument(
        "--server", default=None, metavar="URL",
        help="stream INPUT to a running fvkv serve (ws://HOST:PORT) instead of a local model (fvkv.cli.stream_server)",
    )  # fmt: skip
    p.add_argument("--token", default=None, help="with --server: the server's token (default: $FVKV_SERVE_TOKEN)")
    add_view_arguments(p)  # --view, --view-host/-port/-points/-linger, --export glb,colmap, --colmap-frames
    p.set_defaults(func=run)
    return p


def _one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return text or type(err).__name__


class SourceWriter:
    """Writes one stream's files into ``out`` as its frames come (depth/, conf/, then poses, cloud, log).

    ``start`` writes ``log.json`` as ``"complete": false`` (a marker until the run ends); ``add`` takes each
    yielded result with the frame's image (for the point colours); ``finish`` writes the trajectory, the point
    cloud and ``log.json`` with ``"complete": true``; ``fail`` (a failed or interrupted run) writes the
    trajectory and cloud of the frames so far where it can and ``log.json`` with ``"complete": false``, the
    status and the error. Only the frame in flight and the cloud's kept points are held, never the whole stream.
    Folders are made at their first file.

    ``view`` (optional) is told of every frame and of the end: an object with ``on_result(result, image)``,
    ``finish(out, points, colors, c2w, K, image_hw)`` (exports beside ``points.ply``) and ``stats()`` (a
    dict recorded in ``log.json`` as ``"view"``, or None), for a live view or extra exports of this stream.
    ``colmap`` (optional, a :class:`fvkv.cli._colmap.ColmapExport`) gets each frame's image as it comes and the
    scene at ``finish`` (with the pixel each cloud point came from, kept beside the cloud).
    """

    def __init__(self, out: Path, name: str, args: argparse.Namespace, view=None, colmap=None):
        self.out, self.name, self.args, self.view, self.colmap = out, name, args, view, colmap
        self.poses, self.log, self.cloud_pts, self.cloud_rgb = [], [], [], []
        self.cloud_frames, self.cloud_pixels = [], []  # where each kept point came from (COLMAP's tracks)
        self.image_shape = None
        self._marked = 0.0

    def _log(self, **facts) -> None:
        from fvkv._files import write_json

        write_json(self.out / "log.json", {"input": self.name, **facts}, indent=1, default=str)

    def start(self) -> None:
        """Mark the folder as holding a run that has not finished (with the frames so far: a resumed run's)."""
        import time

        self._log(complete=False, status="running", frames=len(self.log))
        self._marked = time.monotonic()

    def add(self, r: dict, image, ms: float, gpu_allocated_bytes: int | None) -> None:
        """One frame: ``r`` as ``stream()`` yields it, ``image`` Tensor[3, H, W], its latency in ms."""
        import numpy as np

        from fvkv._files import save_npy

        i, out, args = r["frame"], self.out, self.args
        save_npy(out / "depth" / f"{i:06d}.npy", r["depth"][0].float().cpu().numpy())
        save_npy(out / "conf" / f"{i:06d}.npy", r["depth_conf"][0].float().cpu().numpy())
        self.poses.append(r["pose_enc"][0].float().cpu().numpy())
        if i % args.cloud_every == 0:
            conf = r["world_points_conf"][0].float().cpu().numpy()
            pts = r["world_points"][0].float().cpu().numpy()
            keep = (conf > np.quantile(conf, args.cloud_quantile)) & np.isfinite(pts).all(-1)
            self.cloud_pts.append(pts[keep])
            self.cloud_rgb.append((image.permute(1, 2, 0).numpy()[keep] * 255).astype(np.uint8))
            rows, cols = np.nonzero(keep)
            self.cloud_pixels.append(np.stack([cols, rows], axis=1).astype(np.int32))
            self.cloud_frames.append(np.full(len(rows), i, np.int32))
        self.image_shape = tuple(image.shape[1:])
        if self.colmap is not None:
            self.colmap.add_image(i, image)
        if self.view is not None:
            self.view.on_result(r, image)
        self.log.append(
            {
                "frame": i,
                "ms": round(ms, 3),
                "gpu_allocated_bytes": gpu_allocated_bytes,
                "cache_bytes": r["cache_bytes"],
            }
        )
        import time

        if time.monotonic() - self._marked >= MARKER_EVERY_S:  # what a killed run leaves: the frames so far
            self._log(complete=False, status="running", frames=len(self.log))
            self._marked = time.monotonic()

    def _write_geometry(self):
        import numpy as np

        from fvkv.eval.pose import pose_enc_to_c2w
        from fvkv.eval.recon import write_ply
        from fvkv.eval.tum import write_tum

        c2w, K = pose_enc_to_c2w(np.stack(self.poses), self.image_shape)
        write_tum(self.out / "poses_tum.txt", [i * self.args.stride for i in range(len(self.poses))], c2w)
        points, colors = np.concatenate(self.cloud_pts), np.concatenate(self.cloud_rgb)
        write_ply(self.out / "points.ply", points, colors)
        return points, colors, c2w, K

    def finish(self, info: dict) -> int:
        """Write poses, cloud and ``log.json`` (``info``: the run's facts); return the frame count."""
        if not self.poses:
            raise SystemExit(f"fvkv stream: no frames in {self.name}")
        points, colors, c2w, K = self._write_geometry()
        summary = {"complete": True, "status": "complete", "frames": len(self.poses), **info}
        if self.colmap is not None:
            import numpy as np

            from fvkv.view.updates import retained_frames

            held = retained_frames(getattr(self.view, "cache", None))
            origins = np.concatenate(self.cloud_frames), np.concatenate(self.cloud_pixels)
            retained = None if held is None else set(held)
            self.colmap.finish(c2w, K, self.image_shape, points, colors, *origins, retained=retained)
        if self.view is not None:
            self.view.finish(self.out, points, colors, c2w, K, self.image_shape)
            stats = self.view.stats()
            if stats is not None:
                summary["view"] = stats
        summary["per_frame"] = self.log
        self._log(**summary)  # last: the run is complete once this is written
        return len(self.poses)

    def fail(self, error: BaseException | str, info: dict | None = None) -> None:
        """Leave the marker of a run that did not finish (and the trajectory and cloud of its frames so far)."""
        interrupted = isinstance(error, KeyboardInterrupt)
        facts = {
            "complete": False,
            "status": "interrupted" if interrupted else "failed",
            "error": "interrupted" if interrupted else (error if isinstance(error, str) else _one_line(error)),
            "frames": len(self.log),
        }
        if self.poses:
            try:
                self._write_geometry()
            except Exception as err:  # the marker matters more than the partial geometry
                facts["geometry_error"] = _one_line(err)
        self._log(**facts, **(info or {}), per_frame=self.log)


class _Synthetic:
    """The synthetic pan ``--random-weights`` streams without INPUT (a stand-in for a path in the inputs)."""

    name = stem = "synthetic"

    def __init__(self, frames: int, size: str, seed: int):
        self.frames, self.size, self.seed = frames, size, seed

    def __str__(self) -> str:
        return f"synthetic pan ({self.frames} frames)"

    def describe(self) -> str:
        """What makes the pan (for a resumed run's check that its input is the same)."""
        return f"synthetic pan: {self.frames} frames, {self.size}, seed {self.seed}"

    def is_dir(self) -> bool:
        return False

    def exists(self) -> bool:
        return True

    def video(self):
        from fvkv.diagnostics.stand_ins import VIDEO_SIZES, synthetic_video

        return synthetic_video(self.frames, *VIDEO_SIZES[self.size], seed=self.seed)


class FrameReadError(OSError):
    """A frame of an input could not be read (a corrupt image in a folder, a video that breaks off): names the
    input, the frame and, for a folder, the file."""


def _frames(path, args: argparse.Namespace, images: list, start: int = 0):
    """The frames of one input from frame ``start`` on; each is appended to ``images`` as it is read (for the
    point colours)."""
    from fvkv.integrations.frames import IMAGE_SUFFIXES, iter_frames

    source = path.video() if isinstance(path, _Synthetic) else path
    tiny = args.random_weights and args.model_size == "tiny"
    frames, index = iter_frames(source, stride=args.stride, max_frames=args.max_frames, start=start), start
    while True:
        try:
            frame = next(frames, None)
        except Exception as err:
            where = ""
            if isinstance(path, Path) and path.is_dir():
                files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[:: args.stride]
                where = f" ({files[index].name})" if index < len(files) else ""
            raise FrameReadError(f"could not read frame {index} of {path}{where}: {_one_line(err)}") from err
        if frame is None:
            return
        if tiny:
            from fvkv.diagnostics.stand_ins import fit_frame

            frame = fit_frame(frame, "tiny")
        images.append(frame)
        index += 1
        yield frame


def _length(path, args: argparse.Namespace) -> int | None:
    from fvkv.integrations.frames import count_frames

    if isinstance(path, _Synthetic):
        count = -(-path.frames // args.stride)
        return count if args.max_frames is None else min(count, args.max_frames)
    return count_frames(path, stride=args.stride, max_frames=args.max_frames)


def folder_names(inputs: list) -> list[str]:
    """One output folder name per input: its file stem or folder name, made unique by ``-<index>``."""
    stems = [p.name if p.is_dir() else p.stem for p in inputs]
    stems = [s or "input" for s in stems]
    return [s if stems.count(s) == 1 else f"{s}-{i}" for i, s in enumerate(stems)]


def _is_run_output(path: Path) -> bool:
    return path.name in RUN_FILES


def _is_lanes_output(path: Path) -> bool:
    """What a run of several inputs leaves in --out: ``summary.json`` and one run folder per input."""
    if path.name == "summary.json":
        return True
    return path.is_dir() and all(_is_run_output(p) or p.name.startswith(".") for p in path.iterdir())


# ------------------------------------------------------------------------------------ checks before the model
def _check_model_args(args: argparse.Namespace) -> None:
    if args.checkpoint is None and not args.random_weights:
        raise SystemExit("fvkv stream: give --checkpoint PATH (StreamVGGT's weights), or --random-weights to try it")
    if args.model_size != "full" and not args.random_weights:
        raise SystemExit("fvkv stream: --model-size applies to --random-weights only (a checkpoint fixes the model)")
    if not args.input and not args.random_weights:
        raise SystemExit("fvkv stream: give an INPUT (a folder of images, a video, an image, a camera or a URL)")
    if args.checkpoint is not None and not args.checkpoint.is_file():
        what = "is a folder, not a file" if args.checkpoint.is_dir() else "not found"
        raise SystemExit(f"fvkv stream: checkpoint {what}: {args.checkpoint}")


def _image_size(path: Path) -> tuple[int, int]:
    """(height, width) of an image file as fvkv reads it (518 wide), from its header; SystemExit if unreadable."""
    from PIL import Image, UnidentifiedImageError

    from fvkv.integrations.frames import TARGET_WIDTH, _resized_height

    try:
        with Image.open(path) as img:
            w, h = img.size
    except (OSError, UnidentifiedImageError) as err:
        raise SystemExit(f"fvkv stream: could not decode image {path}: {_one_line(err)}") from None
    return min(_resized_height(h, w), TARGET_WIDTH), TARGET_WIDTH


def check_input(path, args: argparse.Namespace) -> None:
    """Refuse an INPUT that is not there, does not decode, or is a folder of images of different sizes.

    Cameras and stream URLs are not opened here (once is all a live source gives); a video's first frame and a
    folder's first image are decoded, the other images' sizes read from their headers.
    """
    from fvkv.integrations.frames import IMAGE_SUFFIXES, VIDEO_SUFFIXES, iter_frames, live_source

    if isinstance(path, _Synthetic) or live_source(path) is not None:
        return
    path = Path(path)
    if not path.exists():
        raise SystemExit(f"fvkv stream: input not found: {path}")
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[:: args.stride]
        files = files[: args.max_frames] if args.max_frames else files
        if not files:
            raise SystemExit(f"fvkv stream: no images ({', '.join(IMAGE_SUFFIXES)}) in folder {path}")
        first = _image_size(files[0])
        for other in files[1:]:
            size = _image_size(other)
            if size != first:
                raise SystemExit(
                    f"fvkv stream: the images of {path} differ in size: {files[0].name} reads as "
                    f"{first[1]}x{first[0]}, {other.name} as {size[1]}x{size[0]}; a stream's frames must share one "
                    "size (resize them, or split the folder)"
                )
        first_file = files[0]
    elif path.suffix.lower() in VIDEO_SUFFIXES + IMAGE_SUFFIXES:
        first_file = path
    else:
        raise SystemExit(f"fvkv stream: input is neither a folder, an image nor a video: {path}")
    try:
        frames = iter_frames(first_file, max_frames=1)
        next(frames)
        frames.close()
    except (OSError, ValueError) as err:
        kind = "video" if first_file.suffix.lower() in VIDEO_SUFFIXES else "image"
        raise SystemExit(f"fvkv stream: could not decode {kind} {first_file}: {_one_line(err)}") from None


def _check_checkpoint(args: argparse.Namespace):
    """StreamVGGT importable; the checkpoint a torch file holding StreamVGGT's weights (names and shapes).

    Built on the meta device (no weights), so the minute-long build of the real model comes after this; the
    skeleton is returned (``--memory`` reads its shapes).
    """
    import fvkv.integrations.streamvggt as adapter
    from fvkv.integrations._checkpoint import check_state_dict, read_state_dict

    state = read_state_dict(args.checkpoint, weights_only=True, mmap=True)  # first: it takes no import
    try:
        skeleton = adapter.load_streamvggt(None, device="meta")
    except ImportError as err:
        raise SystemExit(f"fvkv stream: {err}") from None
    check_state_dict(skeleton, state, args.checkpoint, strict=True)
    return skeleton


def _check_random_weights() -> None:
    from fvkv.integrations.streamvggt.streaming import STREAMVGGT_MISSING

    try:
        import streamvggt.models.aggregator  # noqa: F401
    except ImportError:
        raise SystemExit(f"fvkv stream: {STREAMVGGT_MISSING}") from None


def _colmap_export(args: argparse.Namespace, path, out: Path):
    """The ``--export colmap`` writer of one input's run in ``out``, or None."""
    if "colmap" not in (args.export or ()):
        return None
    from fvkv.cli._colmap import ColmapExport, frame_names

    return ColmapExport(out, frame_names(path, args.stride), args.colmap_frames)


def _plan_memory(args: argparse.Namespace, retention, skeleton, device):
    """``--memory``: the retention with the capacity it picks (said on stdout, or warned on stderr)."""
    from fvkv.cli._memory import plan_for_args

    if skeleton is None:  # --random-weights: its architecture, with its weights on the meta device
        import fvkv.diagnostics.stand_ins as stand_ins
        from fvkv.integrations._checkpoint import meta_weights

        with meta_weights():
            skeleton = stand_ins.random_streamvggt(args.model_size, seed=retention.seed)
    sizes = [_frame_size(path, args) for path in args.input]
    lengths = [_length(path, args) for path in args.input]
    args.memory_plan = plan_for_args(args, retention, skeleton, device, sizes, lengths)
    return args.memory_plan.retention


def _memory_facts(args: argparse.Namespace) -> dict:
    """What ``log.json`` records of ``--memory``: the budget and each part's bytes (an empty dict without it)."""
    plan = getattr(args, "memory_plan", None)
    return {} if plan is None else {"memory": {**plan.parts(), "fits": plan.fits}}


def _build_model(args: argparse.Namespace, device, seed: int):
    # The modules, not the names, so that a test can stand in a small model.
    import fvkv.diagnostics.stand_ins as stand_ins
    import fvkv.integrations.streamvggt as adapter

    try:
        if args.random_weights:
            return stand_ins.random_streamvggt(args.model_size, device=device, seed=seed)
        return adapter.load_streamvggt(args.checkpoint, device=device)
    except ImportError as err:
        raise SystemExit(f"fvkv stream: {err}") from None


def run(args: argparse.Namespace) -> int:
    """Run ``fvkv stream`` for parsed arguments; returns the exit status."""
    from fvkv.cli._resume import check_resume_args
    from fvkv.view.cli import StreamView

    if args.server is not None:
        from fvkv.cli.stream_server import run_server

        # The input checks and reader are this module's: handed over, so that stream_server imports nothing of it.
        return run_server(args, read_frames=_frames, is_run_output=_is_run_output, check_input=check_input)
    retention = retention_from_args(args, command="stream")
    _check_model_args(args)
    device = resolve_device(args.device, command="stream")
    if not args.input:
        args.input = [_Synthetic(args.max_frames or SYNTHETIC_FRAMES, args.model_size, retention.seed)]
    many = len(args.input) > 1 or args.lanes is not None
    check_resume_args(args, many)
    args.out = args.resume or args.out or Path("fvkv-stream")
    if many and args.view:
        raise SystemExit("fvkv stream: --view shows one input; drop --view or pass one INPUT without --lanes")
    StreamView.check_args(args)
    if many and args.colmap_frames == "retained":
        raise SystemExit(
            "fvkv stream: --colmap-frames retained reads the memory of one stream; with several inputs or --lanes "
            "use --colmap-frames all"
        )
    # Everything that needs no model, before the model: a full-size build takes a minute on a CPU.
    for path in args.input:
        check_input(path, args)
    check_writable(args.out, command="stream")
    skeleton = None
    if args.random_weights:
        _check_random_weights()
    else:
        skeleton = _check_checkpoint(args)
    if args.memory is not None:
        retention = _plan_memory(args, retention, skeleton, device)
    if many:
        return _run_many(args, retention, device)
    resumed = None
    if args.resume is not None:
        from fvkv.cli._resume import read_checkpoint, run_fingerprint

        resumed = read_checkpoint(args.resume, run_fingerprint(args, args.input[0], retention, device))
    else:
        check_fresh(args.out, overwrite=args.overwrite, command="stream", is_output=_is_run_output)
    model = _build_model(args, device, retention.seed)
    import fvkv.integrations.streamvggt as adapter

    handle = adapter.apply_fvkv_to_streamvggt(model, retention=retention)
    if args.overwrite:
        clear(args.out)
    return _run_one(args, model, handle, device, retention, resumed)


def _gpu_bytes(device) -> int | None:
    import torch

    return torch.cuda.memory_allocated(device) if device.type == "cuda" else None


def _bar(args: argparse.Namespace, total: int | None, desc: str):
    from tqdm import tqdm

    return tqdm(disable=args.no_progress, total=total, unit="frame", desc=desc)


def _run_one(args, model, handle, device, retention, resumed: dict | None = None) -> int:
    """One input: the files straight into ``--out`` (from the checkpoint ``resumed`` on, when given)."""
    import time

    import torch

    import fvkv.integrations.streamvggt as adapter
    from fvkv.cli._resume import Checkpoints, deferred_interrupt, run_fingerprint
    from fvkv.view.cli import StreamView

    path, out = args.input[0], args.out
    # The handle, not handle.cache: the adapter creates its cache at the first frame.
    view = StreamView.from_args(args, cache=handle)
    writer = SourceWriter(out, str(path), args, view=view, colmap=_colmap_export(args, path, out))
    checkpoints, first = None, 0
    if args.checkpoint_every is not None or resumed is not None:
        # A resumed run keeps checkpointing as the run did, unless told another interval.
        every = args.checkpoint_every or resumed["every"]
        checkpoints = Checkpoints(out, run_fingerprint(args, path, retention, device), every)
    if resumed is not None:
        checkpoints.restore(writer, resumed)
        first = resumed["frames"]
    images: list = []
    bar = _bar(args, _length(path, args), "fvkv stream")
    bar.update(first)
    with view, deferred_interrupt(checkpoints is not None) as interrupted:  # view: closed if the stream fails
        writer.start()
        try:
            start = time.perf_counter()
            results = adapter.stream(
                model, _frames(path, args, images, first), outputs=_OUTPUTS, cuda_graph=args.cuda_graph,
                progress=False, resume=None if resumed is None else resumed["handle"], skip_resumed=False,
            )  # fmt: skip
            for r in results:
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                now = time.perf_counter()
                writer.add(r, images.pop(0), (now - start) * 1e3, _gpu_bytes(device))
                bar.update(1)
                # Between frames, with this frame's files written: where a checkpoint is whole.
                if checkpoints is not None and (checkpoints.due(len(writer.log)) or interrupted()):
                    checkpoints.save(writer, handle)
                if interrupted():
                    raise KeyboardInterrupt
                start = time.perf_counter()
            bar.close()  # before the exports' and the view's messages
            info = _run_info(retention, handle, device, **_memory_facts(args))
            if checkpoints is not None and checkpoints.resumed_at:
                info["resumed_at"] = checkpoints.resumed_at  # the frames it went on at (timings before: earlier runs)
            frames = writer.finish(info)
            if checkpoints is not None:
                checkpoints.remove()  # complete: nothing is left to resume
        except BaseException as err:
            bar.close()  # the error is printed on a line of its own, not onto the bar's
            writer.fail(err)
            raise
    exports = {"glb": "points.glb", "colmap": "colmap/"}
    extra = "".join(f", {exports[f]}" for f in dict.fromkeys(args.export or ()) if f in exports)
    print(f"wrote {frames} frames to {out} (depth/, conf/, poses_tum.txt, points.ply{extra}, log.json)")
    return 0


def _run_info(retention, handle, device, **extra) -> dict:
    """The facts of a run that each ``log.json`` records (``cache_bytes``: one stream's K/V pool)."""
    import torch

    return {
        "retention": retention.to_dict(),
        "cache": handle.cache.cfg.to_dict(),
        "cache_bytes": handle.cache.nbytes() // handle.cache.cfg.batch_size,
        **extra,
        "peak_gpu_bytes": torch.cuda.max_memory_allocated(device) if device.type == "cuda" else None,
    }


def _run_many(args, retention, device) -> int:
    import traceback

    from fvkv._files import write_json
    from fvkv.distributed import barrier, end_distributed, gather_objects, init_distributed, shard

    lanes = args.lanes or 1
    names = folder_names(list(args.input))
    rank, world, created = init_distributed()
    mine = shard(len(args.input), rank, world)
    try:
        error, frames, wall, done, failed = None, 0, 0.0, {}, {}
        try:
            check_fresh(args.out, overwrite=args.overwrite, command="stream", is_output=_is_lanes_output)
            if args.overwrite and rank == 0:
                clear(args.out)
            barrier(world)  # rank 0 has cleared --out before any rank writes there
            if mine:
                if device.type == "cuda":
                    import torch

                    torch.cuda.set_device(device)  # CUDA graphs are captured on the current device: this rank's
                model = _build_model(args, device, retention.seed)
                import fvkv.integrations.streamvggt as adapter

                handle = adapter.apply_fvkv_to_streamvggt(model, retention=retention)
                frames, wall, done, failed = _stream_lanes(
                    args, model, handle, device, retention, mine, names, lanes, rank
                )
        except ImportError as err:
            if world == 1:
                raise SystemExit(f"fvkv stream: {err}") from None
            error = f"rank {rank}: {err}"
        except (SystemExit, Exception) as err:
            if world == 1:
                raise
            error = f"rank {rank}: {err!r}\n{traceback.format_exc()}"
        parts = gather_objects((frames, wall, done, failed, error), world)  # every rank learns of a failure
        failures = [e for *_, e in parts if e is not None]
        if failures:
            raise RuntimeError("fvkv stream failed on " + "\n".join(failures))
        if rank != 0:
            return 0
        total = sum(p[0] for p in parts)
        seconds = max(p[1] for p in parts)  # the ranks run side by side: the slowest bounds the run
        ran = {name: n for p in parts for name, n in p[2].items()}
        bad = {name: why for p in parts for name, why in p[3].items()}
        per_source = {name: ran[name] for name in names if name in ran}  # in the order of the inputs
        fps = total / seconds if seconds > 0 else float("inf")
        summary = {
            "inputs": [str(p) for p in args.input],
            "folders": names,
            "complete": not bad,
            "frames": per_source,
            "failed": {name: bad[name] for name in names if name in bad},
            "total_frames": total,
            "lanes": lanes,
            "world_size": world,
            "wall_s": round(seconds, 3),
            "frames_per_s": round(fps, 3),
        }
        write_json(args.out / "summary.json", summary, indent=1)
        print(
            f"wrote {len(per_source)} inputs ({total} frames) to {args.out}/<name>/; {total} frames in "
            f"{seconds:.2f} s: {fps:.2f} frames/s over all lanes ({lanes} lane(s) x {world} process(es))"
        )
        if bad:
            listed = "; ".join(f"{name} ({why[:200]})" for name, why in summary["failed"].items())
            print(
                f"fvkv stream: error: {len(bad)} of {len(names)} inputs failed, the others ran to their end: "
                f"{listed}; their log.json says how far they got",
                file=sys.stderr,
            )
            return 1
        return 0
    finally:
        end_distributed(created)


def _frame_size(path, args: argparse.Namespace):
    """(H, W) of a file or folder input's first frame as the stream reads it; None when it has none, or is not
    on disk (a live source is not opened twice: such inputs share one group, which refuses mixed sizes)."""
    if not path.exists():
        return None
    frames = _frames(path, args, [])
    first = next(frames, None)
    frames.close()
    return None if first is None else tuple(first.shape[1:])


def _source_failure(path, error) -> str:
    """One line for an input that failed in the lanes: the frame and what was wrong, named by the input."""
    cause = error.__cause__
    if isinstance(cause, FrameReadError):
        return _one_line(cause)
    if cause is not None:
        return f"frame {error.frame}: {_one_line(cause)}"
    return _one_line(error).replace(f"sources[{error.source}]", str(path))


def _stream_lanes(args, model, handle, device, retention, mine, names, lanes, rank) -> tuple:
    """Run this process's inputs through ``lanes`` lanes; return (frames, wall seconds, {name: frames},
    {name: why it failed}).

    The lanes of one step are rows of one batch, so inputs are grouped by frame size (the size of each
    input's first frame, in the order sizes first appear) and each group runs through its own lanes. An input
    that fails (``SourcesFailed`` at the end of its group) ends alone; its folder's ``log.json`` says so.
    """
    import time

    import torch

    import fvkv.integrations.streamvggt as adapter
    from fvkv.integrations.streamvggt.lanes import SourcesFailed
    from fvkv.view.cli import StreamView

    export = StreamView.from_args(args)  # --export glb for each input (checked now); no live view with lanes
    groups: dict = {}
    for i in mine:
        groups.setdefault(_frame_size(args.input[i], args), []).append(i)
    lengths = [_length(args.input[i], args) for i in mine]
    bar = _bar(args, None if None in lengths else sum(lengths), f"fvkv stream x{lanes} lanes")
    wall, done, failed = 0.0, {}, {}
    try:
        for group in groups.values():
            images = [[] for _ in group]
            writers = [
                SourceWriter(
                    args.out / names[i],
                    str(args.input[i]),
                    args,
                    view=export,
                    colmap=_colmap_export(args, args.input[i], args.out / names[i]),
                )
                for i in group
            ]
            for writer in writers:
                writer.start()
            sources = [_frames(args.input[i], args, images[k]) for k, i in enumerate(group)]
            start = last = time.perf_counter()
            seen = {}  # source -> when its previous frame was yielded (its lane's frame latency)
            results = adapter.stream_many(
                model, sources, lanes=lanes, outputs=_OUTPUTS, cuda_graph=args.cuda_graph, progress=False
            )
            errors = {}
            try:
                for k, _, r in results:
                    if device.type == "cuda":
                        torch.cuda.synchronize(device)
                    now = time.perf_counter()
                    writers[k].add(r, images[k].pop(0), (now - seen.get(k, last)) * 1e3, _gpu_bytes(device))
                    bar.update(1)
                    seen[k] = last = time.perf_counter()
            except SourcesFailed as err:
                errors = err.errors
            except BaseException as err:  # the batched step itself, or Ctrl-C: every input of the group ends
                bar.close()
                for writer in writers:
                    writer.fail(err)
                raise
            wall += time.perf_counter() - start
            for k, writer in enumerate(writers):
                name = names[group[k]]
                if k in errors:
                    failed[name] = _source_failure(args.input[group[k]], errors[k])
                    writer.fail(failed[name])
                    continue
                try:
                    info = _run_info(retention, handle, device, lanes=lanes, rank=rank, **_memory_facts(args))
                    done[name] = writer.finish(info)
                except (SystemExit, Exception) as err:  # its export, or no frame: this input alone
                    failed[name] = _one_line(err)
                    writer.fail(failed[name])
    finally:
        bar.close()
    return sum(done.values()), wall, {names[i]: done[names[i]] for i in mine if names[i] in done}, failed
