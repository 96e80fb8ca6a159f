"""7-Scenes reader (reconstruction).

Layout: ``ROOT/<scene>/TestSplit.txt`` (lines ``sequence2`` -> ``seq-02``) and per frame
``ROOT/<scene>/seq-XX/frame-XXXXXX.color.png``, ``.pose.txt`` (4x4 camera-to-world) and the depth,
``.depth.proj.png`` (registered pseudo-GT, not shipped with the dataset; ``depth_source="proj"``) or the
raw ``.depth.png`` (``depth_source="raw"``), millimetres, 65535 = no measurement, valid 1 mm .. 10 m.
Intrinsics fx = fy = 525, cx = 320, cy = 240.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from fvkv.eval._util import choice
from fvkv.eval.sequence import Sequence, require_dir, require_file, scenes_marked_by, select_frames

NAME = "7scenes"
SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
INTRINSICS = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
DEPTH_SOURCES = {"proj": ".depth.proj.png", "raw": ".depth.png"}
_FRAME = re.compile(r"^frame-(\d+)\.color\.png$")


def read_test_split(path: Path) -> list[str]:
    """Sequence folder names (``seq-02``, ...) listed in a ``TestSplit.txt``."""
    names = []
    for line in require_file(path, "7-Scenes test split").read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        match = re.fullmatch(r"sequence(\d+)", line)
        if match is None:
            raise ValueError(f"{path}: expected lines like 'sequence2', got {line!r}")
        names.append(f"seq-{int(match.group(1)):02d}")
    return names


def read_pose(path: Path) -> np.ndarray:
    """A 4x4 camera-to-world matrix from a ``frame-XXXXXX.pose.txt``."""
    try:
        pose = np.loadtxt(require_file(path, "7-Scenes pose"), dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{path}: could not parse a 4x4 pose") from err
    if pose.shape != (4, 4):
        raise ValueError(f"{path}: expected a 4x4 pose, got shape {list(pose.shape)}")
    return pose


def list_sequences(root, *, depth_source: str = "proj", scenes=None, start: int = 0, stride: int = 2,
                   max_frames: int | None = 1000) -> list[Sequence]:
    """The test sequences of 7-Scenes under ``root``, frames selected ``[start::stride][:max_frames]``.

    Parameters
    ----------
    root : path of the dataset
    depth_source : {"proj", "raw"}
        ``frame-XXXXXX.depth.proj.png`` or ``frame-XXXXXX.depth.png``.
    scenes : iterable of str, optional
        Default: every scene folder under ``root`` that holds a ``TestSplit.txt``.

    Returns
    -------
    list[Sequence]
        Named ``<scene>/seq-XX``.
    """
    choice("depth_source", depth_source, tuple(DEPTH_SOURCES))
    root = require_dir(Path(root), "7-Scenes")
    if scenes is None:
        scenes = scenes_marked_by(root, "TestSplit.txt", "7-Scenes", SCENES)
    suffix = DEPTH_SOURCES[depth_source]
    out = []
    for scene in scenes:
        for seq_name in read_test_split(root / scene / "TestSplit.txt"):
            seq_dir = require_dir(root / scene / seq_name, f"7-Scenes sequence {scene}/{seq_name}")
            frames = sorted((int(m.group(1)), p.name) for p in seq_dir.iterdir() if (m := _FRAME.match(p.name)))
            if not frames:
                example = seq_dir / "frame-000000.color.png"
                raise FileNotFoundError(f"expected 7-Scenes frames like {example}; none found")
            chosen = [frames[i] for i in select_frames(len(frames), start=start, stride=stride, max_frames=max_frames)]
            stems = [name[: -len(".color.png")] for _, name in chosen]
            depth_paths = [require_file(seq_dir / f"{s}{suffix}", f"7-Scenes depth ({depth_source})") for s in stems]
            poses = np.stack([read_pose(seq_dir / f"{s}.pose.txt") for s in stems])
            if not np.all(np.isfinite(poses)):
                bad = [s for s, p in zip(stems, poses) if not np.all(np.isfinite(p))]
                raise ValueError(f"7-Scenes {scene}/{seq_name}: non-finite pose in {bad[0]}.pose.txt")
            out.append(Sequence(
                dataset=NAME, name=f"{scene}/{seq_name}", image_paths=[seq_dir / n for _, n in chosen],
                depth_paths=depth_paths, c2w=poses, intrinsics=INTRINSICS.copy(), depth_scale=1000.0,
                depth_min=1e-3, depth_max=10.0, invalid_raw=(0, 65535), frame_ids=[str(i) for i, _ in chosen]))
    return out
