"""``--export colmap`` of ``fvkv stream``: the run as a COLMAP scene in ``--out/colmap``.

Layout (what Gaussian-splatting and NeRF tools read)::

    colmap/images/<name>                    the frames as the model saw them (so they match the cameras)
    colmap/sparse/0/cameras.{txt,bin}       one PINHOLE camera per image, at the model's frame size
    colmap/sparse/0/images.{txt,bin}        world-to-camera poses, and the pixels the points came from
    colmap/sparse/0/points3D.{txt,bin}      the fused cloud of points.ply, each tracked to its pixel

An image is named like the input's file where the input is a folder (``--stride`` keeps its files' names), as
``NNNNNN.png`` (the frame index) otherwise. ``--colmap-frames retained`` keeps the images of the frames the
bounded memory holds at the end (one input only) and drops the others' files; the points of the other frames
stay, with empty tracks (see :mod:`fvkv.colmap`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: ``--colmap-frames`` choices.
COLMAP_FRAMES = ("all", "retained")


def frame_names(path, stride: int) -> list[str] | None:
    """The file names of a folder input's frames (after ``stride``), None for any other input."""
    from fvkv.integrations.frames import IMAGE_SUFFIXES

    if not (isinstance(path, Path) and path.is_dir()):
        return None
    return [p.name for p in sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[::stride]]


class ColmapExport:
    """Writes one stream's COLMAP scene into ``out/colmap``: its images as they come, the model at the end.

    Parameters
    ----------
    out : Path
        The run's folder.
    names : list of str, optional
        Image file name of each frame (a folder input's); default ``NNNNNN.png``.
    frames : str
        ``"all"`` or ``"retained"``.
    """

    def __init__(self, out: Path, names: list[str] | None = None, frames: str = "all"):
        if frames not in COLMAP_FRAMES:
            raise ValueError(f"frames must be one of {COLMAP_FRAMES}, got {frames!r}")
        self.root = Path(out) / "colmap"
        self.names, self.frames = names, frames
        self.written: dict[int, str] = {}

    def name(self, frame: int) -> str:
        if self.names is not None and frame < len(self.names):
            return self.names[frame]
        return f"{frame:06d}.png"

    def add_image(self, frame: int, image) -> None:
        """Save frame ``frame`` (Tensor[3, H, W] in [0, 1]) as ``colmap/images/<name>``."""
        from PIL import Image

        from fvkv._files import atomic_path

        name = self.name(frame)
        rgb = (image.permute(1, 2, 0).clamp(0, 1).numpy() * 255).round().astype(np.uint8)
        options = {"quality": 95} if Path(name).suffix.lower() in (".jpg", ".jpeg") else {}
        with atomic_path(self.root / "images" / name) as tmp:  # the temporary name keeps the suffix: the format
            Image.fromarray(rgb).save(tmp, **options)
        self.written[frame] = name

    def finish(self, c2w, K, image_hw, points, colors, point_frames, point_pixels, retained=None) -> list[Path]:
        """Write ``sparse/0`` for every frame (or the ``retained`` ones: a set of frame indices).

        ``c2w`` [T, 4, 4] and ``K`` [T, 3, 3] are frames ``0..T-1``; ``point_frames`` [N] and ``point_pixels``
        [N, 2] (column, row) say where each of ``points`` [N, 3] came from.
        """
        from fvkv.colmap import write_colmap

        keep = list(range(len(c2w)))
        if self.frames == "retained":
            if retained is None:
                raise ValueError("--colmap-frames retained needs the stream's cache (one input, frame-level policy)")
            keep = sorted(f for f in retained if f < len(c2w))
        written = write_colmap(
            self.root / "sparse" / "0",
            np.asarray(c2w)[keep],
            np.asarray(K)[keep],
            image_hw,
            [self.name(f) for f in keep],
            points,
            colors,
            frames=keep,
            point_frames=point_frames,
            point_pixels=point_pixels,
        )
        for frame in set(self.written) - set(keep):  # images of frames the model leaves out
            (self.root / "images" / self.written.pop(frame)).unlink(missing_ok=True)
        return written
