"""A reader of COLMAP's text and binary sparse models, written for the tests from COLMAP's format description
(independent of fvkv.colmap's writer, and of pycolmap, which CI may not have).

:func:`read_model` returns plain dicts: ``cameras[id] = (model, width, height, params)``,
``images[id] = (qvec wxyz, tvec, camera_id, name, [(x, y, point3D_id), ...])`` and
``points[id] = (xyz, rgb, error, [(image_id, point2D_idx), ...])``.
"""

from __future__ import annotations

import struct
from pathlib import Path

_MODEL_NAMES = {0: "SIMPLE_PINHOLE", 1: "PINHOLE", 2: "SIMPLE_RADIAL", 3: "RADIAL", 4: "OPENCV"}
_NUM_PARAMS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8}


def _data_lines(path: Path) -> list[str]:
    # Image records are two lines, the second empty for an image without points: keep empty lines there.
    return [line.rstrip("\n") for line in path.read_text().splitlines() if not line.startswith("#")]


def read_text(folder) -> tuple[dict, dict, dict]:
    folder = Path(folder)
    cameras = {}
    for line in _data_lines(folder / "cameras.txt"):
        if not line.strip():
            continue
        f = line.split()
        cameras[int(f[0])] = (f[1], int(f[2]), int(f[3]), [float(x) for x in f[4:]])
    images = {}
    lines = _data_lines(folder / "images.txt")
    assert len(lines) % 2 == 0, "images.txt must hold two lines per image"
    for head, obs in zip(lines[::2], lines[1::2]):
        f = head.split()
        o = obs.split()
        assert len(o) % 3 == 0
        points2d = [(float(o[i]), float(o[i + 1]), int(o[i + 2])) for i in range(0, len(o), 3)]
        images[int(f[0])] = ([float(x) for x in f[1:5]], [float(x) for x in f[5:8]], int(f[8]), f[9], points2d)
    points = {}
    for line in _data_lines(folder / "points3D.txt"):
        if not line.strip():
            continue
        f = line.split()
        track = [(int(f[i]), int(f[i + 1])) for i in range(8, len(f), 2)]
        points[int(f[0])] = ([float(x) for x in f[1:4]], [int(x) for x in f[4:7]], float(f[7]), track)
    return cameras, images, points


class _Bytes:
    def __init__(self, data: bytes):
        self.data, self.at = data, 0

    def take(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        out = struct.unpack_from("<" + fmt, self.data, self.at)
        self.at += size
        return out

    def name(self) -> str:
        end = self.data.index(b"\0", self.at)
        out = self.data[self.at : end].decode("utf-8")
        self.at = end + 1
        return out

    def done(self) -> bool:
        return self.at == len(self.data)


def read_binary(folder) -> tuple[dict, dict, dict]:
    folder = Path(folder)
    b = _Bytes((folder / "cameras.bin").read_bytes())
    cameras = {}
    for _ in range(b.take("Q")[0]):
        cam_id, model_id, width, height = b.take("iiQQ")
        model = _MODEL_NAMES[model_id]
        cameras[cam_id] = (model, width, height, list(b.take("d" * _NUM_PARAMS[model])))
    assert b.done()
    b = _Bytes((folder / "images.bin").read_bytes())
    images = {}
    for _ in range(b.take("Q")[0]):
        image_id, *pose, camera_id = b.take("idddddddi")
        name = b.name()
        (n,) = b.take("Q")
        flat = b.take("ddq" * n)
        points2d = [(flat[i], flat[i + 1], flat[i + 2]) for i in range(0, 3 * n, 3)]
        images[image_id] = (list(pose[:4]), list(pose[4:]), camera_id, name, points2d)
    assert b.done()
    b = _Bytes((folder / "points3D.bin").read_bytes())
    points = {}
    for _ in range(b.take("Q")[0]):
        point_id, x, y, z, r, g, bl, error = b.take("QdddBBBd")
        (n,) = b.take("Q")
        flat = b.take("ii" * n)
        points[point_id] = ([x, y, z], [r, g, bl], error, [(flat[i], flat[i + 1]) for i in range(0, 2 * n, 2)])
    assert b.done()
    return cameras, images, points


def read_model(folder, ext: str) -> tuple[dict, dict, dict]:
    """``(cameras, images, points)`` of the model in ``folder``, from its ``.txt`` or ``.bin`` files."""
    return read_text(folder) if ext == "txt" else read_binary(folder)
