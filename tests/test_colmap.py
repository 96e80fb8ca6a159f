"""COLMAP export: the model's files read back by a reader written from the format (text and binary agree, every
number as written), and by pycolmap where it is installed."""

from __future__ import annotations

import numpy as np
import pytest

from fvkv.colmap import write_colmap
from fvkv.eval.pose import quat_to_rotmat
from tests.colmap_files import read_model


def _scene(T: int = 4, n: int = 60, seed: int = 0):
    """T cameras on a line looking down +z (slightly turned), and n points each seen from the pixel it projects to."""
    rng = np.random.default_rng(seed)
    c2w = np.tile(np.eye(4), (T, 1, 1))
    for t in range(T):
        a = 0.1 * t
        c2w[t, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        c2w[t, :3, 3] = [0.5 * t, -0.1 * t, 0.2 * t]
    K = np.tile(np.array([[60.0, 0, 50], [0, 55.0, 20], [0, 0, 1]]), (T, 1, 1))
    K[:, 0, 0] += np.arange(T)  # per-frame intrinsics
    frames = rng.integers(0, T, n)
    pixels = np.stack([rng.integers(0, 100, n), rng.integers(0, 40, n)], axis=1)
    depth = rng.uniform(2, 6, n)
    rays = np.einsum("nij,nj->ni", np.linalg.inv(K[frames]), np.c_[pixels + 0.5, np.ones(n)])
    cam = rays * depth[:, None]
    pts = np.einsum("nij,nj->ni", c2w[frames, :3, :3], cam) + c2w[frames, :3, 3]
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    return c2w, K, pts, rgb, frames, pixels


@pytest.mark.parametrize("ext", ["txt", "bin"])
def test_colmap_files_hold_the_cameras_poses_and_points_as_written(tmp_path, ext):
    c2w, K, pts, rgb, frames, pixels = _scene()
    names = [f"f{t}.png" for t in range(4)]
    write_colmap(tmp_path, c2w, K, (40, 100), names, pts, rgb, point_frames=frames, point_pixels=pixels)
    cameras, images, points = read_model(tmp_path, ext)
    assert sorted(cameras) == sorted(images) == [1, 2, 3, 4]
    for t in range(4):
        model, width, height, params = cameras[t + 1]
        assert (model, width, height) == ("PINHOLE", 100, 40)
        assert params == [K[t, 0, 0], K[t, 1, 1], K[t, 0, 2], K[t, 1, 2]]  # exact: repr and doubles both round-trip
        qvec, tvec, camera_id, name, _ = images[t + 1]
        assert (camera_id, name) == (t + 1, names[t]) and qvec[0] >= 0
        rot = quat_to_rotmat(np.r_[qvec[1:], qvec[0]])  # COLMAP's wxyz as fvkv's xyzw
        np.testing.assert_allclose(rot, c2w[t, :3, :3].T, atol=1e-12)  # world-to-camera
        np.testing.assert_allclose(tvec, -c2w[t, :3, :3].T @ c2w[t, :3, 3], atol=1e-12)
    assert sorted(points) == list(range(1, 61))
    for p, (xyz, color, error, track) in points.items():
        np.testing.assert_array_equal(xyz, pts[p - 1])
        assert color == rgb[p - 1].tolist()
        assert error == pytest.approx(0.0, abs=1e-9)  # each point projects onto the pixel it came from
        ((image_id, idx),) = track
        assert image_id == frames[p - 1] + 1
        x, y, back = images[image_id][4][idx]  # the observation lists the pixel and names the point back
        assert (x, y, back) == (pixels[p - 1, 0] + 0.5, pixels[p - 1, 1] + 0.5, p)
    assert sum(len(img[4]) for img in images.values()) == 60


def test_text_and_binary_hold_the_same_model(tmp_path):
    c2w, K, pts, rgb, frames, pixels = _scene(seed=1)
    pts[0] += 1e-3  # the point no longer projects onto its pixel: a non-zero error, the same in both files
    write_colmap(tmp_path, c2w, K, (40, 100), list("abcd"), pts, rgb, point_frames=frames, point_pixels=pixels)
    text, binary = read_model(tmp_path, "txt"), read_model(tmp_path, "bin")
    assert text == binary
    assert text[2][1][2] > 0


def test_a_subset_of_frames_leaves_the_other_frames_points_untracked(tmp_path):
    c2w, K, pts, rgb, frames, pixels = _scene(seed=2)
    keep = [1, 3]
    write_colmap(
        tmp_path,
        c2w[keep],
        K[keep],
        (40, 100),
        ["b.png", "d.png"],
        pts,
        rgb,
        frames=keep,
        point_frames=frames,
        point_pixels=pixels,
    )
    for ext in ("txt", "bin"):
        cameras, images, points = read_model(tmp_path, ext)
        assert [images[i][3] for i in (1, 2)] == ["b.png", "d.png"] and len(cameras) == 2
        assert len(points) == 60  # every fused point stays
        for p, (_, _, error, track) in points.items():
            if frames[p - 1] in keep:
                assert track == [(keep.index(frames[p - 1]) + 1, track[0][1])]
            else:
                assert track == [] and error == -1.0
        assert sum(len(img[4]) for img in images.values()) == int(np.isin(frames, keep).sum())


def test_without_pixels_the_points_have_no_tracks(tmp_path):
    c2w, K, pts, rgb, _, _ = _scene()
    write_colmap(tmp_path, c2w, K, (40, 100), list("abcd"), pts, rgb, formats=("bin",))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cameras.bin", "images.bin", "points3D.bin"]
    _, images, points = read_model(tmp_path, "bin")
    assert all(track == [] for *_, track in points.values()) and all(img[4] == [] for img in images.values())


def test_an_empty_cloud_writes_a_model_of_cameras_only(tmp_path):
    c2w, K, *_ = _scene()
    write_colmap(tmp_path, c2w, K, (40, 100), list("abcd"), np.zeros((0, 3)), np.zeros((0, 3), np.uint8))
    for ext in ("txt", "bin"):
        cameras, images, points = read_model(tmp_path, ext)
        assert len(cameras) == len(images) == 4 and points == {}


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (dict(names=["a", "b", "c"]), "names must name each of the 4 images"),
        (dict(names=["a", "a", "b", "c"]), "names must be unique"),
        (dict(names=["a b\n", "b", "c", "d"]), "names must be non-empty file names"),
        (dict(image_hw=(40.5, 100)), "image_hw must be two positive ints"),
        (dict(frames=[0, 1, 2, 2]), "frames must give each of the 4 images its own frame index"),
        (dict(point_pixels=None), "point_frames and point_pixels go together"),
        (dict(point_pixels=np.full((60, 2), 100)), "point_pixels must lie in the 100x40 image"),
        (dict(point_frames=np.zeros(59, int)), r"point_frames must be ints of shape \[60\]"),
        (dict(colors=np.zeros((60, 3))), "colors must be uint8 RGB"),
        (dict(colors=np.zeros((59, 3), np.uint8)), "colors must have shape"),
        (dict(formats=("ply",)), "formats must be some of"),
        (dict(c2w="skew"), "c2w must hold rotations"),
        (dict(c2w=np.zeros((0, 4, 4)), K=np.zeros((0, 3, 3)), names=[]), "c2w must hold at least one camera"),
    ],
)
def test_bad_input_names_the_argument_and_writes_nothing(tmp_path, change, match):
    c2w, K, pts, rgb, frames, pixels = _scene()
    kwargs = dict(
        c2w=c2w,
        K=K,
        image_hw=(40, 100),
        names=list("abcd"),
        points=pts,
        colors=rgb,
        point_frames=frames,
        point_pixels=pixels,
    )
    if isinstance(change.get("c2w"), str):  # "skew": a c2w whose rotation is not one
        bad = c2w.copy()
        bad[2, 0, 0] = 2.0
        change = dict(c2w=bad)
    kwargs.update(change)
    with pytest.raises(ValueError, match=match):
        write_colmap(tmp_path / "model", **kwargs)
    assert not (tmp_path / "model").exists()


@pytest.mark.parametrize("ext", ["txt", "bin"])
def test_pycolmap_reads_the_model(tmp_path, ext):
    pycolmap = pytest.importorskip("pycolmap", reason="pycolmap (the fvkv[dev] extra) is not installed")
    c2w, K, pts, rgb, frames, pixels = _scene(seed=3)
    keep = [0, 2, 3]  # a subset: the other frame's points have empty tracks, which pycolmap must accept too
    write_colmap(
        tmp_path,
        c2w[keep],
        K[keep],
        (40, 100),
        ["a.png", "c.png", "d.png"],
        pts,
        rgb,
        frames=keep,
        point_frames=frames,
        point_pixels=pixels,
        formats=(ext,),
    )
    rec = pycolmap.Reconstruction()
    (rec.read_text if ext == "txt" else rec.read_binary)(str(tmp_path))
    assert rec.num_cameras() == 3 and rec.num_images() == 3 and rec.num_points3D() == 60
    for i, t in enumerate(keep):
        image = rec.image(i + 1)
        assert image.name == ["a.png", "c.png", "d.png"][i]
        cam = rec.camera(image.camera_id)
        assert cam.model.name == "PINHOLE" and (cam.width, cam.height) == (100, 40)
        np.testing.assert_allclose(cam.calibration_matrix(), K[t])
        w2c = image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world
        np.testing.assert_allclose(w2c.matrix(), np.linalg.inv(c2w[t])[:3], atol=1e-9)
        seen = np.flatnonzero(frames == t)
        assert image.num_points3D == len(seen)
    for p in range(1, 61):
        point = rec.point3D(p)
        np.testing.assert_allclose(point.xyz, pts[p - 1])
        np.testing.assert_array_equal(point.color, rgb[p - 1])
        assert point.track.length() == (1 if frames[p - 1] in keep else 0)
    # pycolmap projects each tracked point onto the pixel it came from
    for p in range(1, 61):
        if frames[p - 1] not in keep:
            continue
        (element,) = rec.point3D(p).track.elements
        image = rec.image(element.image_id)
        xy = image.points2D[element.point2D_idx].xy
        projected = rec.camera(image.camera_id).img_from_cam(
            (image.cam_from_world() if callable(image.cam_from_world) else image.cam_from_world) * rec.point3D(p).xyz
        )
        np.testing.assert_allclose(projected, xy, atol=1e-6)
        np.testing.assert_allclose(xy, pixels[p - 1] + 0.5)
