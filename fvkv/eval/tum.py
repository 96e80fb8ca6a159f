"""TUM RGB-D dynamic-objects reader (camera pose).

Layout: ``ROOT/rgbd_dataset_freiburg3_<name>/`` (or ``ROOT/<name>``) with ``rgb.txt`` (``timestamp
filename``; without it the ``rgb/`` listing, file names being timestamps), ``rgb/`` and
``groundtruth.txt`` (``t tx ty tz qx qy qz qw``, camera-to-world). Each RGB frame is associated to a GT
pose by timestamp (max 0.02 s, one-to-one); unassociated frames are dropped, then ``[start::stride][:300]``.
:func:`write_tum` writes a trajectory in the same format.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fvkv._files import open_atomic
from fvkv.eval.pose import quat_to_rotmat, rotmat_to_quat_xyzw
from fvkv.eval.sequence import (
    Missing,
    Sequence,
    associate,
    read_timestamp_list,
    report_missing,
    require_dir,
    require_file,
    select_frames,
)

NAME = "tum"
SEQUENCES = (
    "sitting_static",
    "sitting_xyz",
    "sitting_halfsphere",
    "sitting_rpy",
    "walking_static",
    "walking_xyz",
    "walking_halfsphere",
    "walking_rpy",
)


def sequence_dir(root: Path, name: str) -> Path:
    """``root/rgbd_dataset_freiburg3_<name>`` or ``root/<name>``; FileNotFoundError names both."""
    for candidate in (root / f"rgbd_dataset_freiburg3_{name}", root / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        f"expected TUM sequence directory {root / f'rgbd_dataset_freiburg3_{name}'} (or {root / name})"
    )


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Timestamps ``[N]`` and camera-to-world poses ``[N, 4, 4]`` of a TUM ``groundtruth.txt``."""
    stamps, poses = [], []
    for lineno, line in enumerate(require_file(path, "TUM ground truth").read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError as err:
            raise ValueError(f"{path}:{lineno}: expected 't tx ty tz qx qy qz qw', got {line!r}") from err
        if len(values) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 numbers 't tx ty tz qx qy qz qw', got {len(values)}")
        stamps.append(values[0])
        poses.append(values[1:])
    if not stamps:
        raise ValueError(f"{path}: no pose found")
    values = np.asarray(poses)
    c2w = np.tile(np.eye(4), (len(stamps), 1, 1))
    c2w[:, :3, :3] = quat_to_rotmat(values[:, 3:7])
    c2w[:, :3, 3] = values[:, :3]
    return np.asarray(stamps), c2w


def _rgb_list(seq_dir: Path) -> list[tuple[float, Path]]:
    listing = seq_dir / "rgb.txt"
    if listing.is_file():
        return [(t, seq_dir / name) for t, name in read_timestamp_list(listing)]
    folder = seq_dir / "rgb"
    if not folder.is_dir():
        raise FileNotFoundError(f"expected TUM frame list {listing} (or an rgb/ folder of <timestamp>.png)")
    out = []
    for p in sorted(folder.glob("*.png")):
        try:
            out.append((float(p.stem), p))
        except ValueError as err:
            raise ValueError(f"without rgb.txt, TUM frame names must be timestamps; got {p}") from err
    return sorted(out)


def list_sequences(
    root,
    *,
    sequences=SEQUENCES,
    max_diff: float = 0.02,
    start: int = 0,
    stride: int = 1,
    max_frames: int | None = 300,
    missing: list | None = None,
) -> list[Sequence]:
    """The TUM-dynamics sequences under ``root`` with GT poses associated by timestamp.

    Parameters
    ----------
    missing : list, optional
        Partial downloads. ``None`` (strict): missing sequences or files raise one FileNotFoundError
        listing every one. A list: each is appended as a :class:`Missing` and skipped.

    Returns
    -------
    list[Sequence]
        ``c2w`` holds the associated GT poses; ``frame_ids`` the RGB timestamps.
    """
    root = require_dir(Path(root), "TUM-dynamics")
    out, problems = [], []
    for name in sequences:
        try:
            seq_dir = sequence_dir(root, name)
            gt_t, gt_c2w = read_groundtruth(seq_dir / "groundtruth.txt")
            rgb = _rgb_list(seq_dir)
        except FileNotFoundError as err:
            problems.append(Missing(NAME, name, str(err)))
            continue
        pairs = associate([t for t, _ in rgb], gt_t, max_diff)
        chosen = [pairs[k] for k in select_frames(len(pairs), start=start, stride=stride, max_frames=max_frames)]
        if len(chosen) < 2:
            raise ValueError(
                f"TUM {name}: {len(chosen)} RGB frames associate to a GT pose within {max_diff} s; need >= 2"
            )
        try:
            images = [require_file(rgb[i][1], "TUM image") for i, _ in chosen]
        except FileNotFoundError as err:
            problems.append(Missing(NAME, name, str(err)))
            continue
        out.append(
            Sequence(
                dataset=NAME,
                name=name,
                image_paths=images,
                c2w=gt_c2w[[j for _, j in chosen]],
                frame_ids=[f"{rgb[i][0]:.6f}" for i, _ in chosen],
            )
        )
    return report_missing("TUM-dynamics", root, out, problems, missing)


def write_tum(path, timestamps, c2w) -> None:
    """Write a trajectory as TUM lines ``t tx ty tz qx qy qz qw``.

    Parameters
    ----------
    path : path of the text file
    timestamps : sequence of T numbers
    c2w : array [T, 4, 4]
        Camera-to-world matrices.
    """
    from fvkv.eval._util import array

    c2w = array("c2w", c2w, shape=(None, 4, 4), finite=True)
    if len(timestamps) != c2w.shape[0]:
        raise ValueError(f"timestamps must hold one entry per pose ({c2w.shape[0]}), got {len(timestamps)}")
    quats = rotmat_to_quat_xyzw(c2w[:, :3, :3])
    with open_atomic(path, "w") as f:
        for t, m, q in zip(timestamps, c2w, quats):
            f.write(f"{t} {m[0, 3]:.6f} {m[1, 3]:.6f} {m[2, 3]:.6f} {q[0]:.6f} {q[1]:.6f} {q[2]:.6f} {q[3]:.6f}\n")
