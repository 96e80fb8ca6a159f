"""7-Scenes reader (reconstruction).

Layout: ``ROOT/<scene>/TestSplit.txt`` (lines ``sequence2`` -> ``seq-02``) and per frame
``ROOT/<scene>/seq-XX/frame-XXXXXX.color.png``, ``.pose.txt`` (4x4 camera-to-world) and the depth,
millimetres, 65535 = no measurement, valid 1 mm .. 10 m:

- ``depth_source="proj"``: ``.depth.proj.png``, the raw depth already registered to the RGB camera
  (pseudo-GT, not shipped with the dataset: SimpleRecon's ``data_scripts/7scenes_preprocessing.py`` makes it);
- ``depth_source="raw"``: the shipped ``.depth.png``, which is NOT in the RGB camera: the Kinect's depth
  camera has its own intrinsics (focal 585, centre of the 640x480 image) and sits beside the RGB camera.
  fvkv registers it on load exactly as that script does: back-project at 585, move into the RGB camera with
  the same depth-to-colour calibration (:data:`DEPTH_TO_RGB`), re-project at 525, nearest point per pixel.

RGB intrinsics fx = fy = 525, cx = 320, cy = 240. A missing scene, sequence or frame file is reported with
the path looked for (all of them at once, see :func:`list_sequences`).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from fvkv.eval._util import choice
from fvkv.eval.sequence import Missing, Sequence, report_missing, require_dir, require_file, select_frames

NAME = "7scenes"
SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
INTRINSICS = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
# The raw depth camera: focal 585 (the dataset's page), principal point at the image centre. SimpleRecon's
# script puts pixel centres at +0.5 and the centre at (w/2, h/2) = (320, 240); with fvkv's integer pixel
# centres that is (319.5, 239.5).
DEPTH_INTRINSICS = np.array([[585.0, 0.0, 319.5], [0.0, 585.0, 239.5], [0.0, 0.0, 1.0]])
# Depth-camera to RGB-camera transform (metres) used by SimpleRecon's data_scripts/7scenes_preprocessing.py
# (from DSAC*'s 7-Scenes setup; Kinect calibration of the LIRIS activities dataset): ~2.6 cm along x.
DEPTH_TO_RGB = np.array(
    [
        [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03, -2.5558943178152542e-02],
        [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03, 1.0109636268061706e-04],
        [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01, 2.0318321729487039e-03],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
DEPTH_SOURCES = {"proj": ".depth.proj.png", "raw": ".depth.png"}
PROJ_HINT = (
    "frame-*.depth.proj.png is not shipped with 7-Scenes: make it with SimpleRecon's "
    "data_scripts/7scenes_preprocessing.py, or read the raw frame-*.depth.png (--depth-source raw), "
    "which fvkv registers to the RGB camera the same way"
)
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


def list_sequences(
    root,
    *,
    depth_source: str = "proj",
    scenes=None,
    start: int = 0,
    stride: int = 2,
    max_frames: int | None = 1000,
    missing: list | None = None,
) -> list[Sequence]:
    """The test sequences of 7-Scenes under ``root``, frames selected ``[start::stride][:max_frames]``.

    Parameters
    ----------
    root : path of the dataset
    depth_source : {"proj", "raw"}
        ``frame-XXXXXX.depth.proj.png`` (registered), or ``frame-XXXXXX.depth.png`` (raw, registered on load:
        the sequences carry :data:`DEPTH_INTRINSICS` and :data:`DEPTH_TO_RGB`).
    scenes : iterable of str, optional
        Default: the seven scenes of the dataset and any other folder under ``root`` with a ``TestSplit.txt``.
    missing : list, optional
        Partial downloads. ``None`` (strict): a missing scene, sequence or frame file raises one
        FileNotFoundError listing every one. A list: each is appended as a :class:`Missing` and skipped.

    Returns
    -------
    list[Sequence]
        Named ``<scene>/seq-XX``.
    """
    choice("depth_source", depth_source, tuple(DEPTH_SOURCES))
    root = require_dir(Path(root), "7-Scenes")
    if scenes is None:
        marked = [p.name for p in root.iterdir() if (p / "TestSplit.txt").is_file()]
        scenes = sorted(set(SCENES) | set(marked))
    suffix = DEPTH_SOURCES[depth_source]
    out, problems = [], []
    for scene in scenes:
        try:
            split = read_test_split(root / scene / "TestSplit.txt")
        except FileNotFoundError as err:
            problems.append(Missing(NAME, scene, str(err)))
            continue
        for seq_name in split:
            try:
                out.append(_sequence(root, scene, seq_name, suffix, depth_source, start, stride, max_frames))
            except FileNotFoundError as err:
                problems.append(Missing(NAME, f"{scene}/{seq_name}", str(err)))
    return report_missing("7-Scenes", root, out, problems, missing)


def _sequence(
    root: Path,
    scene: str,
    seq_name: str,
    suffix: str,
    depth_source: str,
    start: int,
    stride: int,
    max_frames: int | None,
) -> Sequence:
    seq_dir = require_dir(root / scene / seq_name, f"7-Scenes sequence {scene}/{seq_name}")
    frames = sorted((int(m.group(1)), p.name) for p in seq_dir.iterdir() if (m := _FRAME.match(p.name)))
    if not frames:
        raise FileNotFoundError(f"expected 7-Scenes frames like {seq_dir / 'frame-000000.color.png'}; none found")
    chosen = [frames[i] for i in select_frames(len(frames), start=start, stride=stride, max_frames=max_frames)]
    stems = [name[: -len(".color.png")] for _, name in chosen]
    depth_paths = []
    for stem in stems:
        path = seq_dir / f"{stem}{suffix}"
        if not path.is_file():
            hint = f"; {PROJ_HINT}" if depth_source == "proj" else ""
            raise FileNotFoundError(f"expected 7-Scenes depth ({depth_source}) at {path} (file not found){hint}")
        depth_paths.append(path)
    poses = np.stack([read_pose(seq_dir / f"{s}.pose.txt") for s in stems])
    if not np.all(np.isfinite(poses)):
        bad = [s for s, p in zip(stems, poses) if not np.all(np.isfinite(p))]
        raise ValueError(f"7-Scenes {scene}/{seq_name}: non-finite pose in {bad[0]}.pose.txt")
    raw = depth_source == "raw"
    return Sequence(
        dataset=NAME,
        name=f"{scene}/{seq_name}",
        image_paths=[seq_dir / n for _, n in chosen],
        depth_paths=depth_paths,
        c2w=poses,
        intrinsics=INTRINSICS.copy(),
        depth_scale=1000.0,
        depth_min=1e-3,
        depth_max=10.0,
        invalid_raw=(0, 65535),
        frame_ids=[str(i) for i, _ in chosen],
        depth_intrinsics=DEPTH_INTRINSICS.copy() if raw else None,
        depth_to_rgb=DEPTH_TO_RGB.copy() if raw else None,
    )
