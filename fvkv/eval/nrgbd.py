"""NRGBD (Neural RGB-D synthetic scenes) reader (reconstruction).

Layout: ``ROOT/<scene>/poses.txt`` (4 lines of 4 numbers per frame, OpenGL camera-to-world),
``ROOT/<scene>/images/img{i}.png`` and ``ROOT/<scene>/depth/depth{i}.png`` (millimetres, valid
1 mm .. 10 m). Intrinsics fx = fy = 554.2562584220408, cx = 320, cy = 240. Poses are converted to
OpenCV axes by negating rotation columns 1 and 2.

Some frames have no pose (``nan`` in ``poses.txt``). The public codes disagree on them, so it is an option:

- ``nan_poses="drop"`` (fvkv's default): such a frame has no GT to place, so it is dropped before the stride
  and cap and never streamed;
- ``nan_poses="identity"`` (StreamVGGT / CUT3R's loader): every frame is kept and a nan pose reads as the
  identity (in the file's OpenGL axes, then flipped like the others), its GT placed at that pose.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fvkv.eval._util import choice
from fvkv.eval.sequence import Missing, Sequence, report_missing, require_dir, require_file, select_frames

NAME = "nrgbd"
SCENES = (
    "breakfast_room",
    "complete_kitchen",
    "green_room",
    "grey_white_room",
    "kitchen",
    "morning_apartment",
    "staircase",
    "thin_geometry",
    "whiteroom",
)
FOCAL = 554.2562584220408
INTRINSICS = np.array([[FOCAL, 0.0, 320.0], [0.0, FOCAL, 240.0], [0.0, 0.0, 1.0]])
NAN_POSES = ("drop", "identity")


def read_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV camera-to-world poses from an NRGBD ``poses.txt``.

    Returns
    -------
    c2w : np.ndarray [T, 4, 4]
        OpenGL poses with rotation columns 1 and 2 negated (OpenCV axes).
    valid : np.ndarray [T] bool
        False where the file's pose holds a non-finite number.
    """
    rows = []
    for lineno, line in enumerate(require_file(path, "NRGBD poses").read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = [float(v) for v in line.split()]
        except ValueError as err:
            raise ValueError(f"{path}:{lineno}: expected 4 numbers, got {line!r}") from err
        if len(row) != 4:
            raise ValueError(f"{path}:{lineno}: expected 4 numbers, got {len(row)}")
        rows.append(row)
    if not rows or len(rows) % 4:
        raise ValueError(f"{path}: expected 4 lines per frame, got {len(rows)} lines")
    c2w = np.asarray(rows, dtype=np.float64).reshape(-1, 4, 4)
    valid = np.isfinite(c2w).all(axis=(1, 2))
    c2w[:, :3, 1:3] *= -1.0
    return c2w, valid


def list_sequences(
    root,
    *,
    scenes=None,
    start: int = 0,
    stride: int = 2,
    max_frames: int | None = 1000,
    nan_poses: str = "drop",
    missing: list | None = None,
) -> list[Sequence]:
    """The NRGBD scenes under ``root``, frames selected ``[start::stride][:max_frames]``.

    Parameters
    ----------
    root : path of the dataset
    scenes : iterable of str, optional
        Default: the nine scenes of the dataset and any other folder under ``root`` with a ``poses.txt``.
    nan_poses : {"drop", "identity"}
        Frames whose pose holds nan: dropped before the stride (default), or kept with an identity pose as
        StreamVGGT's loader does (see the module docstring).
    missing : list, optional
        Partial downloads. ``None`` (strict): a missing scene or frame file raises one FileNotFoundError
        listing every one. A list: each is appended as a :class:`Missing` and skipped.

    Returns
    -------
    list[Sequence]
    """
    choice("nan_poses", nan_poses, NAN_POSES)
    root = require_dir(Path(root), "NRGBD")
    if scenes is None:
        marked = [p.name for p in root.iterdir() if (p / "poses.txt").is_file()]
        scenes = sorted(set(SCENES) | set(marked))
    out, problems = [], []
    for scene in scenes:
        try:
            out.append(_sequence(root, scene, start, stride, max_frames, nan_poses))
        except FileNotFoundError as err:
            problems.append(Missing(NAME, scene, str(err)))
    return report_missing("NRGBD", root, out, problems, missing, unit="scenes")


def _sequence(root: Path, scene: str, start: int, stride: int, max_frames: int | None, nan_poses: str) -> Sequence:
    c2w, valid = read_poses(root / scene / "poses.txt")
    if nan_poses == "identity":
        # StreamVGGT/CUT3R: the identity in the file's OpenGL axes, then the same column flip as every pose.
        c2w[~valid] = np.diag([1.0, -1.0, -1.0, 1.0])
        usable = np.arange(c2w.shape[0])
    else:
        usable = np.flatnonzero(valid)
    if usable.size == 0:
        raise ValueError(f"{root / scene / 'poses.txt'}: no frame has a finite pose")
    chosen = usable[select_frames(usable.size, start=start, stride=stride, max_frames=max_frames)]
    images = [require_file(root / scene / "images" / f"img{i}.png", "NRGBD image") for i in chosen]
    depths = [require_file(root / scene / "depth" / f"depth{i}.png", "NRGBD depth") for i in chosen]
    return Sequence(
        dataset=NAME,
        name=scene,
        image_paths=images,
        depth_paths=depths,
        c2w=c2w[chosen],
        intrinsics=INTRINSICS.copy(),
        depth_scale=1000.0,
        depth_min=1e-3,
        depth_max=10.0,
        invalid_raw=(0,),
        frame_ids=[str(i) for i in chosen],
    )
