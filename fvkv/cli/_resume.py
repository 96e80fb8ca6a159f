"""``fvkv stream --checkpoint-every K`` and ``--resume DIR``: a long run that crashed goes on where it was.

A run with ``--checkpoint-every K`` keeps a checkpoint in ``--out/resume/``, written every K frames and at an
interrupt: ``state.pt`` (the handle's state, :meth:`StreamVGGTHandle.state_dict`, with what the run's writer has
gathered for its end: the poses, the per-frame log, the image size) and the point cloud's parts since the
previous checkpoint (``cloud-NNNNNN.npz``, so a checkpoint writes only what is new). Every file goes through
:mod:`fvkv._files`, ``state.pt`` last: a checkpoint is whole or the previous one stands. The folder is removed
when the run completes, so a completed run's folder is the same with or without checkpoints.

``--resume DIR`` reads that checkpoint, checks that the command is the one the run was made with (its input,
model and options: :func:`run_fingerprint`), skips the frames the checkpoint covers and goes on writing into
DIR; frames written after the last checkpoint are written again. The completed folder equals an uninterrupted
run's (fp32 on the CPU: file for file, timings in ``log.json`` aside).
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

#: The checkpoint folder inside a run's ``--out``.
FOLDER = "resume"
FORMAT, VERSION = "fvkv.stream.checkpoint", 1


def _refuse(message: str):
    raise SystemExit(f"fvkv stream: {message}")


def run_fingerprint(args: argparse.Namespace, path, retention, device) -> dict:
    """What fixes a run's files: its input, model, retention, frame selection, cloud and device kind."""
    from fvkv.integrations._resume import retention_state

    source = path.describe() if hasattr(path, "describe") else str(Path(path).resolve())
    model = f"random-weights:{args.model_size}" if args.random_weights else str(Path(args.checkpoint).resolve())
    return {
        "input": source,
        "model": model,
        "retention": retention_state(retention),
        "stride": args.stride,
        "max_frames": args.max_frames,
        "cloud_every": args.cloud_every,
        "cloud_quantile": args.cloud_quantile,
        "device": device.type,
    }


class Checkpoints:
    """Writes a run's checkpoints into ``out/resume`` (see the module), and reads one back.

    Parameters
    ----------
    out : Path
        The run's folder.
    fingerprint : dict
        :func:`run_fingerprint` of the run.
    every : int
        Frames between two checkpoints.
    """

    def __init__(self, out: Path, fingerprint: dict, every: int):
        self.folder, self.fingerprint, self.every = Path(out) / FOLDER, fingerprint, every
        self._chunks: list[str] = []
        self.resumed_at: list[int] = []  # the frames at which this run went on after an interruption
        self._cloud_saved = 0  # entries of the writer's cloud already in a chunk

    def due(self, frames: int) -> bool:
        return frames % self.every == 0

    def save(self, writer, handle) -> None:
        """Checkpoint the stream after the ``len(writer.log)`` frames the writer has written (between frames)."""
        import numpy as np
        import torch

        from fvkv._files import atomic_path

        frames = len(writer.log)
        new = slice(self._cloud_saved, len(writer.cloud_pts))
        if new.stop > new.start:
            name = f"cloud-{frames:06d}.npz"
            with atomic_path(self.folder / name) as tmp:
                with open(tmp, "wb") as f:
                    np.savez(f, pts=np.concatenate(writer.cloud_pts[new]), rgb=np.concatenate(writer.cloud_rgb[new]))
            if name not in self._chunks:
                self._chunks.append(name)
            self._cloud_saved = new.stop
        state = {
            "format": FORMAT,
            "version": VERSION,
            "run": self.fingerprint,
            "frames": frames,
            "handle": handle.state_dict(),
            "poses": torch.from_numpy(np.stack(writer.poses)) if writer.poses else torch.zeros(0, 9),
            "per_frame": writer.log,
            "image_shape": list(writer.image_shape) if writer.image_shape else None,
            "cloud": list(self._chunks),
            "every": self.every,
            "resumed_at": list(self.resumed_at),
        }
        with atomic_path(self.folder / "state.pt") as tmp:
            torch.save(state, tmp)

    def remove(self) -> None:
        """Delete the checkpoint folder (the run is complete: nothing is left to resume)."""
        import shutil

        if self.folder.is_dir():
            shutil.rmtree(self.folder)

    def restore(self, writer, state: dict) -> None:
        """Give ``writer`` back what it had gathered at the checkpoint ``state`` (from :func:`read_checkpoint`)."""
        import numpy as np

        writer.poses = [row for row in state["poses"].numpy()]
        writer.log = list(state["per_frame"])
        writer.image_shape = tuple(state["image_shape"]) if state["image_shape"] else None
        writer.cloud_pts, writer.cloud_rgb = [], []
        for name in state["cloud"]:
            with np.load(self.folder / name) as chunk:
                writer.cloud_pts.append(chunk["pts"])
                writer.cloud_rgb.append(chunk["rgb"])
        self._chunks = list(state["cloud"])
        self._cloud_saved = len(writer.cloud_pts)
        self.resumed_at = [*state["resumed_at"], int(state["frames"])]


def check_resume_args(args: argparse.Namespace, many: bool) -> None:
    """Refuse, in one line, the options ``--resume`` / ``--checkpoint-every`` cannot go with."""
    if args.resume is None and args.checkpoint_every is None:
        return
    flag = "--resume" if args.resume is not None else "--checkpoint-every"
    if many:
        _refuse(f"{flag} applies to one INPUT: not with several inputs or --lanes")
    if "colmap" in (getattr(args, "export", None) or ()):
        # The COLMAP export's per-point pixels and frames are not in the checkpoint yet.
        _refuse(f"{flag} does not go with --export colmap yet: export COLMAP from an uninterrupted run")
    if args.resume is None:
        return
    if args.overwrite:
        _refuse("--resume goes on writing into its folder: drop --overwrite (or drop --resume to start over)")
    if args.out is not None and Path(args.out).resolve() != Path(args.resume).resolve():
        _refuse(f"--resume {args.resume} writes into {args.resume}: drop --out {args.out} (or give the same folder)")


def read_checkpoint(folder: Path, fingerprint: dict) -> dict:
    """The checkpoint of the interrupted run in ``folder``, checked against this command's ``fingerprint``.

    Refuses (``SystemExit``, one line) a folder with no run, a complete run, a run without a checkpoint, a
    checkpoint that does not read, and one made with another input or other options (naming what differs).
    """
    import json

    import torch

    folder = Path(folder)
    log_path = folder / "log.json"
    if not log_path.is_file():
        _refuse(f"--resume {folder} holds no fvkv stream run (no log.json there)")
    try:
        log = json.loads(log_path.read_text())
    except (OSError, ValueError) as err:
        _refuse(f"--resume {folder}: its log.json does not read ({type(err).__name__})")
    if log.get("complete") is True:
        _refuse(f"--resume {folder}: the run there is complete ({log.get('frames')} frames): nothing to resume")
    state_path = folder / FOLDER / "state.pt"
    if not state_path.is_file():
        _refuse(
            f"--resume {folder}: the run there has no checkpoint (it ran without --checkpoint-every, or stopped "
            "before its first): start it again with --overwrite"
        )
    try:
        state = torch.load(state_path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch.load raises pickle, zip, EOF and runtime errors alike for a bad file
        _refuse(f"--resume {folder}: its checkpoint {state_path} does not read ({type(err).__name__})")
    if not isinstance(state, dict) or state.get("format") != FORMAT or state.get("version") != VERSION:
        _refuse(f"--resume {folder}: {state_path} is not a checkpoint of this fvkv (format {FORMAT} v{VERSION})")
    theirs = state.get("run") or {}
    diff = sorted(k for k in set(theirs) | set(fingerprint) if theirs.get(k) != fingerprint.get(k))
    if diff:
        shown = "; ".join(f"{k}: {theirs.get(k)!r} there, {fingerprint.get(k)!r} now" for k in diff[:3])
        _refuse(
            f"--resume {folder} was run with another input or other options ({shown}): give the command it ran with"
        )
    missing = [name for name in state["cloud"] if not (folder / FOLDER / name).is_file()]
    if missing:
        _refuse(f"--resume {folder}: its checkpoint lacks {missing[0]}: the folder is incomplete")
    return state


@contextlib.contextmanager
def deferred_interrupt(enabled: bool) -> Iterator[callable]:
    """Inside, a first Ctrl-C (SIGINT) is held until the caller's next safe point, a second one raises at once.

    Yields ``pending()``: True once a Ctrl-C is held; the caller then checkpoints and raises ``KeyboardInterrupt``
    itself (between frames, where the stream's state is whole). Does nothing unless ``enabled`` and in the main
    thread (where Python delivers signals).
    """
    held = []
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return

    def handler(signum, frame):
        if held:
            raise KeyboardInterrupt
        held.append(signum)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield lambda: bool(held)
    finally:
        signal.signal(signal.SIGINT, previous)
