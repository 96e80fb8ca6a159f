"""GLB export: the fused cloud and the camera frustums, re-read with trimesh."""

from __future__ import annotations

import numpy as np
import pytest

from fvkv.view.export import export_glb, frustum_segments
from tests._optional import require


def _cameras(n: int) -> tuple[np.ndarray, np.ndarray]:
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, 0, 3] = np.arange(n)  # cameras along x, looking down +z
    K = np.array([[100.0, 0, 50], [0, 100.0, 25], [0, 0, 1]])
    return c2w, K


def test_frustum_segments_reach_the_image_corners_at_the_given_depth():
    c2w, K = _cameras(2)
    segs = frustum_segments(c2w, K, (50, 100), scale=2.0)
    assert segs.shape == (2, 8, 2, 3)
    np.testing.assert_allclose(segs[1, :4, 0], np.tile([1.0, 0, 0], (4, 1)))  # the apex is the camera centre
    # pixel (0, 0) is at x = -cx/fx, y = -cy/fy on the z = 1 plane, scaled by the depth
    np.testing.assert_allclose(segs[0, 0, 1], [-1.0, -0.5, 2.0])
    np.testing.assert_allclose(segs[1, 2, 1], [1 + 1.0, 0.5, 2.0])
    with pytest.raises(ValueError, match="scale must be > 0"):
        frustum_segments(c2w, K, (50, 100), scale=0)
    with pytest.raises(ValueError, match="c2w must have shape"):
        frustum_segments(np.eye(4), K, (50, 100), scale=1)


def test_glb_holds_the_cloud_with_colours_and_one_frustum_per_camera(tmp_path):
    trimesh = require("trimesh", "view")
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) + [0, 0, 3]
    rgb = rng.integers(0, 255, size=(500, 3), dtype=np.uint8)
    c2w, K = _cameras(4)
    path = export_glb(tmp_path / "out" / "scene.glb", pts, rgb, c2w, K, (50, 100), roles={0: "first", 3: "mid"})
    assert path.read_bytes()[:4] == b"glTF"
    scene = trimesh.load(path)
    geoms = scene.geometry
    assert set(geoms) == {"points", "camera_000000_first", "camera_000001", "camera_000002", "camera_000003_mid"}
    cloud = geoms["points"]
    np.testing.assert_allclose(cloud.vertices, pts, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], rgb)
    cam = geoms["camera_000002"]
    assert isinstance(cam, trimesh.path.Path3D)
    scale = float(np.max(geoms["camera_000000_first"].vertices[:, 2]))  # the rim lies at the frustum depth
    assert scale > 0
    expected = frustum_segments(c2w, K, (50, 100), scale)[2].reshape(-1, 3)
    np.testing.assert_allclose(
        np.unique(cam.vertices.round(5), axis=0), np.unique(expected.round(5), axis=0), atol=1e-4
    )


def test_glb_export_checks_its_inputs(tmp_path):
    require("trimesh", "view")
    c2w, K = _cameras(2)
    with pytest.raises(ValueError, match="colors must have shape"):
        export_glb(tmp_path / "a.glb", np.zeros((3, 3)), np.zeros((2, 3), np.uint8), c2w, K, (50, 100))
    with pytest.raises(ValueError, match="frames must name each of the 2 cameras"):
        export_glb(tmp_path / "a.glb", np.zeros((3, 3)), np.zeros((3, 3), np.uint8), c2w, K, (50, 100), frames=[0])
    assert not (tmp_path / "a.glb").exists()
