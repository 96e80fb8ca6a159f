"""A stream's cameras, poses and fused points as a COLMAP sparse model: :func:`write_colmap`.

Written from COLMAP's documented file formats (``cameras``, ``images``, ``points3D``, as text and as binary,
little-endian), with numpy only; pycolmap reads the result (the tests check it does). Conventions:

- one ``PINHOLE`` camera per image (``fx fy cx cy``: the predicted intrinsics differ per frame), the camera of
  image ``i`` has id ``i``; ids are 1-based, images numbered in the order given;
- an image's pose is world-to-camera, quaternion ``qw qx qy qz`` (``qw >= 0``) and translation, OpenCV axes;
- pixel coordinates put the centre of the top-left pixel at ``(0.5, 0.5)`` (COLMAP's), so that the pixel in
  row ``v``, column ``u`` is observed at ``(u + 0.5, v + 0.5)``;
- a point's track is the pixel it was fused from: one observation in its frame's image, which lists the pixel
  among its ``POINTS2D``. A point whose frame is not among the images (``frames`` a subset) has an empty
  track. Its error is the distance in pixels between that pixel and the point projected by its frame's camera
  (how far the point head and the camera head disagree); -1 when no pixel is given.

Every file is made in memory first and then written whole (``fvkv._files``), so bad input writes nothing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fvkv._files import write_bytes, write_text
from fvkv.eval._util import array
from fvkv.eval._util import points as checked_points
from fvkv.eval.pose import rotmat_to_quat_xyzw

#: COLMAP's id of the ``PINHOLE`` camera model (parameters ``fx, fy, cx, cy``).
PINHOLE_MODEL_ID = 1
#: What :func:`write_colmap` can write: ``txt`` (COLMAP's text model) and ``bin`` (its binary model).
COLMAP_FORMATS = ("txt", "bin")
#: The files of one sparse model, without their suffix.
COLMAP_FILES = ("cameras", "images", "points3D")

_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3D_id", "<i8")])
_POINT3D_HEAD = [("id", "<u8"), ("xyz", "<f8", 3), ("rgb", "u1", 3), ("error", "<f8"), ("track_length", "<u8")]
_POINT3D_NO_TRACK = np.dtype(_POINT3D_HEAD)
_POINT3D_ONE_OBS = np.dtype([*_POINT3D_HEAD, ("image_id", "<i4"), ("point2D_idx", "<i4")])


def _num(x) -> str:
    """A float as the shortest text that reads back to the same double."""
    return repr(float(x) + 0.0)  # + 0.0: no "-0.0"


def _floats(values: np.ndarray) -> list[float]:
    """Python floats of ``values`` (``-0.0`` made ``0.0``), for ``{!r}``: the shortest exact text of each."""
    return (np.asarray(values, np.float64) + 0.0).tolist()


def write_colmap(
    folder,
    c2w,
    K,
    image_hw,
    names,
    points,
    colors,
    *,
    frames=None,
    point_frames=None,
    point_pixels=None,
    formats=COLMAP_FORMATS,
) -> list[Path]:
    """Write ``cameras``, ``images`` and ``points3D`` (``.txt`` and/or ``.bin``) into ``folder``.

    Parameters
    ----------
    folder : str or Path
        The sparse model's folder (``.../sparse/0`` is where splatting and NeRF tools look); made if missing.
    c2w : array [T, 4, 4]
        Camera-to-world of each image (OpenCV axes).
    K : array [T, 3, 3]
        Intrinsics of each image (pinhole, no skew).
    image_hw : (int, int)
        Height and width of the images, in pixels.
    names : sequence of str
        Each image's file name (relative to the images folder), unique.
    points : array [N, 3]
        The fused cloud, world coordinates.
    colors : array [N, 3] uint8
    frames : sequence of int, optional
        Frame index of each image (default ``0..T-1``); ``point_frames`` refer to them.
    point_frames : array [N] int, optional
        Frame each point was fused from (any frame, exported or not); with ``point_pixels``.
    point_pixels : array [N, 2] int, optional
        ``(column, row)`` of the pixel each point came from, in that frame.
    formats : sequence of str
        Some of :data:`COLMAP_FORMATS`.

    Returns
    -------
    list of Path
        The files written.

    Notes
    -----
    ``point_frames`` may name frames that are not images (when ``frames`` is a subset): their points get an
    empty track and error -1 (their frame's camera is not in the model).
    """
    c2w = array("c2w", c2w, shape=(None, 4, 4), finite=True)
    T = c2w.shape[0]
    if T < 1:
        raise ValueError("c2w must hold at least one camera")
    K = array("K", K, shape=(T, 3, 3), finite=True)
    height, width = _image_hw(image_hw)
    names = [str(n) for n in names]
    if len(names) != T:
        raise ValueError(f"names must name each of the {T} images, got {len(names)}")
    bad = [n for n in names if not n or any(c in n for c in "\n\r\0") or n != n.strip()]
    if bad:
        raise ValueError(f"names must be non-empty file names without line breaks or edge spaces, got {bad[0]!r}")
    if len(set(names)) != T:
        raise ValueError("names must be unique (COLMAP finds images by name)")
    frames = list(range(T)) if frames is None else [int(f) for f in frames]
    if len(frames) != T or len(set(frames)) != T:
        raise ValueError(f"frames must give each of the {T} images its own frame index, got {len(frames)}")
    pts = checked_points("points", points, min_points=0)
    if np.asarray(colors).dtype != np.uint8:  # floats in [0, 1] would become black without a word
        raise ValueError(f"colors must be uint8 RGB [N, 3], got dtype {np.asarray(colors).dtype}")
    rgb = array("colors", colors, shape=(pts.shape[0], 3), dtype=np.uint8)
    formats = tuple(dict.fromkeys(formats))
    if not formats or any(f not in COLMAP_FORMATS for f in formats):
        raise ValueError(f"formats must be some of {COLMAP_FORMATS}, got {formats!r}")
    tracks = _tracks(pts, frames, point_frames, point_pixels, width, height)
    w2c = _w2c(c2w)
    errors = _errors(pts, w2c, K, frames, *tracks)
    folder = Path(folder)
    model = (K, (height, width), names, w2c, pts, rgb, errors, tracks)
    contents = {}
    for fmt in formats:
        texts = _text_model(*model) if fmt == "txt" else _binary_model(*model)
        contents.update({folder / f"{stem}.{fmt}": data for stem, data in zip(COLMAP_FILES, texts)})
    return [write_text(p, d) if isinstance(d, str) else write_bytes(p, d) for p, d in contents.items()]


def _image_hw(image_hw) -> tuple[int, int]:
    try:
        height, width = (int(v) for v in image_hw)
    except (TypeError, ValueError):
        raise ValueError(f"image_hw must be (height, width), got {image_hw!r}") from None
    if height < 1 or width < 1 or (height, width) != tuple(image_hw):
        raise ValueError(f"image_hw must be two positive ints, got {image_hw!r}")
    return height, width


def _w2c(c2w: np.ndarray) -> np.ndarray:
    rot = c2w[:, :3, :3]
    if not np.allclose(rot @ np.swapaxes(rot, 1, 2), np.eye(3), atol=1e-5) or not np.all(np.linalg.det(rot) > 0):
        raise ValueError("c2w must hold rotations (orthonormal, det +1) in its upper-left 3x3")
    w2c = np.tile(np.eye(4), (c2w.shape[0], 1, 1))
    w2c[:, :3, :3] = np.swapaxes(rot, 1, 2)
    w2c[:, :3, 3] = -np.einsum("tij,tj->ti", w2c[:, :3, :3], c2w[:, :3, 3])
    return w2c


def _tracks(pts, frames, point_frames, point_pixels, width, height):
    """``(image index or -1, source frame position or -1, pixel [N, 2])`` of each point."""
    n = pts.shape[0]
    if (point_frames is None) != (point_pixels is None):
        raise ValueError("point_frames and point_pixels go together: give both or neither")
    if point_frames is None:
        return np.full(n, -1), np.zeros((n, 2), np.int64)
    owner = np.asarray(point_frames)
    pix = np.asarray(point_pixels)
    if owner.shape != (n,) or not np.issubdtype(owner.dtype, np.integer):
        raise ValueError(f"point_frames must be ints of shape [{n}], got {owner.dtype} {list(owner.shape)}")
    if pix.shape != (n, 2) or not np.issubdtype(pix.dtype, np.integer):
        raise ValueError(f"point_pixels must be ints of shape [{n}, 2], got {pix.dtype} {list(pix.shape)}")
    if n and ((pix.min(0) < 0).any() or (pix.max(0) >= (width, height)).any()):
        raise ValueError(f"point_pixels must lie in the {width}x{height} image (column, row)")
    known = np.asarray(frames, np.int64)
    order = np.argsort(known)
    at = np.clip(np.searchsorted(known[order], owner), 0, len(known) - 1)
    image = np.where(known[order][at] == owner, order[at], -1)  # the image of each point's frame, or none
    return image.astype(np.int64), pix.astype(np.int64)


def _errors(pts, w2c, K, frames, image, pix) -> np.ndarray:
    """Pixels between each point's projection in its image and the pixel it came from; -1 without one."""
    errors = np.full(pts.shape[0], -1.0)
    seen = image >= 0
    if seen.any():
        cam = np.einsum("nij,nj->ni", w2c[image[seen], :3, :3], pts[seen]) + w2c[image[seen], :3, 3]
        uvw = np.einsum("nij,nj->ni", K[image[seen]], cam)
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        dist = np.linalg.norm(uv - (pix[seen] + 0.5), axis=1)
        # A point behind its camera or on its plane has no projection: its error is unknown, not huge.
        errors[seen] = np.where((cam[:, 2] > 0) & np.isfinite(dist), dist, -1.0)
    return errors


def _observations(image: np.ndarray, T: int):
    """Per image, the point indices it observes (in point order) and each point's index among them."""
    order = np.argsort(image, kind="stable")
    counts = np.bincount(image[image >= 0], minlength=T)
    starts = np.concatenate([[0], np.cumsum(counts)])
    first = int(np.sum(image < 0))
    per_image = [order[first + starts[i] : first + starts[i + 1]] for i in range(T)]
    idx = np.full(image.shape[0], -1, np.int64)
    for members in per_image:
        idx[members] = np.arange(len(members))
    return per_image, idx


def _quat_wxyz(w2c: np.ndarray) -> np.ndarray:
    q = rotmat_to_quat_xyzw(w2c[:, :3, :3])
    return q[:, [3, 0, 1, 2]]


def _text_model(K, hw, names, w2c, pts, rgb, errors, tracks) -> tuple[str, str, str]:
    height, width = hw
    image, pix = tracks
    T, n = len(names), pts.shape[0]
    per_image, idx = _observations(image, T)
    cams = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        f"# Number of cameras: {T}",
    ]
    for i, k in enumerate(K):
        params = " ".join(_num(v) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))
        cams.append(f"{i + 1} PINHOLE {width} {height} {params}")
    mean_obs = (n - int(np.sum(image < 0))) / T if T else 0.0
    imgs = [
        "# Image list with two lines of data per image:",
        "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
        "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        f"# Number of images: {T}, mean observations per image: {mean_obs!r}",
    ]
    for i, (q, m, name) in enumerate(zip(_quat_wxyz(w2c), w2c, names)):
        pose = " ".join(_num(v) for v in (*q, *m[:3, 3]))
        imgs.append(f"{i + 1} {pose} {i + 1} {name}")
        members = per_image[i]
        xy = pix[members] + 0.5
        imgs.append(" ".join(map("{!r} {!r} {}".format, _floats(xy[:, 0]), _floats(xy[:, 1]), (members + 1).tolist())))
    has_track = image >= 0
    pts_lines = [
        "# 3D point list with one line of data per point:",
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
        f"# Number of points: {n}, mean track length: {float(has_track.mean()) if n else 0.0!r}",
    ]
    # One str.format per point over columns of Python numbers: the text of a million points in seconds.
    tracks_text = [f" {i + 1} {j}" if i >= 0 else "" for i, j in zip(image.tolist(), idx.tolist())]
    columns = (np.arange(1, n + 1).tolist(), *map(_floats, pts.T), *rgb.T.tolist(), _floats(errors), tracks_text)
    pts_lines.extend(map("{} {!r} {!r} {!r} {} {} {} {!r}{}".format, *columns))
    return tuple("\n".join(lines) + "\n" for lines in (cams, imgs, pts_lines))


def _binary_model(K, hw, names, w2c, pts, rgb, errors, tracks) -> tuple[bytes, bytes, bytes]:
    height, width = hw
    image, pix = tracks
    T, n = len(names), pts.shape[0]
    per_image, idx = _observations(image, T)
    cams = [np.uint64(T).tobytes()]
    for i, k in enumerate(K):
        cams.append(np.array([i + 1, PINHOLE_MODEL_ID], "<i4").tobytes())
        cams.append(np.array([width, height], "<u8").tobytes())
        cams.append(np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]], "<f8").tobytes())
    imgs = [np.uint64(T).tobytes()]
    for i, (q, m, name) in enumerate(zip(_quat_wxyz(w2c), w2c, names)):
        imgs.append(np.array([i + 1], "<i4").tobytes())
        imgs.append(np.array([*q, *m[:3, 3]], "<f8").tobytes())
        imgs.append(np.array([i + 1], "<i4").tobytes())
        imgs.append(name.encode("utf-8") + b"\0")
        members = per_image[i]
        obs = np.empty(len(members), _POINT2D)
        obs["x"], obs["y"], obs["point3D_id"] = pix[members, 0] + 0.5, pix[members, 1] + 0.5, members + 1
        imgs.append(np.uint64(len(members)).tobytes() + obs.tobytes())
    has_track = image >= 0
    parts = {}
    for kind, rows in ((_POINT3D_ONE_OBS, np.flatnonzero(has_track)), (_POINT3D_NO_TRACK, np.flatnonzero(~has_track))):
        rec = np.empty(len(rows), kind)
        rec["id"], rec["xyz"], rec["rgb"], rec["error"] = rows + 1, pts[rows], rgb[rows], errors[rows]
        rec["track_length"] = 1 if kind is _POINT3D_ONE_OBS else 0
        if kind is _POINT3D_ONE_OBS:
            rec["image_id"], rec["point2D_idx"] = image[rows] + 1, idx[rows]
        parts[kind] = (rows, rec.tobytes())
    if has_track.all() or not has_track.any():  # one record length: the array's bytes are the file's
        body = parts[_POINT3D_ONE_OBS][1] + parts[_POINT3D_NO_TRACK][1]
    else:  # records of two lengths, in point order: each kind's bytes scattered to its records' offsets
        sizes = np.where(has_track, _POINT3D_ONE_OBS.itemsize, _POINT3D_NO_TRACK.itemsize)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        buffer = np.empty(int(sizes.sum()), np.uint8)
        for kind, (rows, raw) in parts.items():
            at = starts[rows][:, None] + np.arange(kind.itemsize)
            buffer[at] = np.frombuffer(raw, np.uint8).reshape(len(rows), kind.itemsize)
        body = buffer.tobytes()
    return b"".join(cams), b"".join(imgs), np.uint64(n).tobytes() + body
