"""Dataset readers on tiny synthetic datasets written in each on-disk layout, pitfalls included.

The ``write_*`` helpers are also used by the runner tests.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tests._optional import require

cv2 = require("cv2", what="opencv (cv2)")

from fvkv.eval import bonn, nrgbd, sevenscenes, tum  # noqa: E402
from fvkv.eval.datasets import load_dataset, resolve_roots  # noqa: E402
from fvkv.eval.sequence import associate, select_frames  # noqa: E402

# --- writers ---------------------------------------------------------------------------------------------


def write_rgb(path: Path, rng, hw=(48, 64)) -> np.ndarray:
    """A random RGB png (distinct content per frame); returns the RGB array."""
    rgb = rng.integers(0, 256, size=(*hw, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), rgb[..., ::-1])
    return rgb


def write_raw_depth(path: Path, raw: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), raw.astype(np.uint16))


def surface_depth(hw, t: int = 0) -> np.ndarray:
    """A smooth non-planar depth map in metres (1.5 .. 2.5 m)."""
    v, u = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float64)
    return 2.0 + 0.3 * np.sin(u / 60.0 + 0.2 * t) + 0.2 * np.cos(v / 45.0)


def camera_path(n: int, seed: int = 0) -> np.ndarray:
    """Camera-to-world poses of a slow, slightly rotating camera (OpenCV axes)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        a = 0.03 * i
        rot = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        pose = np.eye(4)
        pose[:3, :3] = rot
        pose[:3, 3] = [0.05 * i, 0.01 * i, 0.02 * i] + rng.normal(scale=1e-3, size=3)
        out.append(pose)
    return np.stack(out)


def write_7scenes(root: Path, *, scene="chess", seqs=(2, 5), frames=6, hw=(48, 64), proj=True, seed=0):
    """7-Scenes layout; returns ``{seq_name: c2w [frames, 4, 4]}``. Frame 1's depth has a 65535 hole."""
    rng = np.random.default_rng(seed)
    (root / scene).mkdir(parents=True, exist_ok=True)
    (root / scene / "TestSplit.txt").write_text("".join(f"sequence{s}\n" for s in seqs))
    poses = {}
    for s in seqs:
        seq_dir = root / scene / f"seq-{s:02d}"
        poses[f"seq-{s:02d}"] = c2w = camera_path(frames, seed + s)
        for i in range(frames):
            stem = seq_dir / f"frame-{i:06d}"
            write_rgb(Path(f"{stem}.color.png"), rng, hw)
            raw = np.round(surface_depth(hw, i) * 1000)
            if i == 1:
                raw[0, 0] = 65535
            write_raw_depth(Path(f"{stem}.depth.png"), raw + 7)  # raw: distinguishable from proj
            if proj:
                write_raw_depth(Path(f"{stem}.depth.proj.png"), raw)
            np.savetxt(f"{stem}.pose.txt", c2w[i])
    return poses


def write_nrgbd(root: Path, *, scene="kitchen", frames=6, hw=(48, 64), invalid=(2,), seed=0):
    """NRGBD layout with OpenGL poses, nan poses at ``invalid``; returns the OpenCV ``c2w``."""
    rng = np.random.default_rng(seed)
    c2w_cv = camera_path(frames, seed)
    gl = c2w_cv.copy()
    gl[:, :3, 1:3] *= -1  # OpenCV -> OpenGL (the inverse is the same flip)
    lines = []
    for i in range(frames):
        mat = np.full((4, 4), np.nan) if i in invalid else gl[i]
        lines += [" ".join(f"{v:.17g}" for v in row) for row in mat]
        write_rgb(root / scene / "images" / f"img{i}.png", rng, hw)
        write_raw_depth(root / scene / "depth" / f"depth{i}.png", np.round(surface_depth(hw, i) * 1000))
    (root / scene / "poses.txt").write_text("\n".join(lines) + "\n")
    return c2w_cv


def write_bonn(
    root: Path,
    *,
    names=("balloon2",),
    frames=40,
    hw=(16, 20),
    depth_fn=None,
    seed=0,
    folder_prefix="rgbd_bonn_",
    extra_depth=0,
):
    """Bonn layout: ``rgb/<t>.png`` at 30 Hz, ``depth/<t'>.png`` offset by 5 ms (16-bit, /5000).

    ``extra_depth`` adds depth frames at the start (so index pairing is off by that many frames).
    Returns ``{name: (rgb stamps, depth stamps)}``.
    """
    rng = np.random.default_rng(seed)
    out = {}
    for k, name in enumerate(names):
        base = root / f"{folder_prefix}{name}"
        t_rgb = 1548266469.0 + 100 * k + np.arange(frames) / 30.0
        t_depth = np.r_[t_rgb[0] - (np.arange(extra_depth, 0, -1)) / 30.0, t_rgb] + 0.005
        for i, t in enumerate(t_rgb):
            rgb = write_rgb(base / "rgb" / f"{t:.6f}.png", rng, hw)
            if depth_fn is not None:
                write_raw_depth(base / "depth" / f"{t_depth[i + extra_depth]:.6f}.png", depth_fn(rgb))
        if depth_fn is None:
            for j, t in enumerate(t_depth):
                write_raw_depth(base / "depth" / f"{t:.6f}.png", np.full(hw, 1000 + j))  # 0.2 m + j/5000
        out[name] = (t_rgb, t_depth)
    return out


def write_tum(root: Path, *, names=("walking_xyz",), frames=8, hw=(24, 32), gap=(), offset=0.015, seed=0):
    """TUM layout: rgb.txt + rgb/ at 30 Hz, groundtruth.txt with one pose ``offset`` s after each frame
    except the frames in ``gap``. Returns ``{name: (stamps, c2w, quats)}`` of the frames with a GT pose.

    A gap frame is 0.0183 s from its predecessor's GT stamp, but that stamp is taken (one-to-one).
    """
    rng = np.random.default_rng(seed)
    out = {}
    for k, name in enumerate(names):
        base = root / f"rgbd_dataset_freiburg3_{name}"
        t_rgb = 1305031102.175304 + 10 * k + np.arange(frames) / 30.0
        rgb_lines = ["# color images", "# timestamp filename"]
        gt_lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        keep_t, keep_c2w, keep_q = [], [], []
        for i, t in enumerate(t_rgb):
            write_rgb(base / "rgb" / f"{t:.6f}.png", rng, hw)
            rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
            if i in gap:
                continue
            axis = rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            angle = rng.uniform(0, 1.0)
            q = np.r_[axis * math.sin(angle / 2), math.cos(angle / 2)]
            pos = rng.normal(size=3)
            c2w = np.eye(4)
            k_mat = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
            c2w[:3, :3] = np.eye(3) + math.sin(angle) * k_mat + (1 - math.cos(angle)) * k_mat @ k_mat
            c2w[:3, 3] = pos
            gt_lines.append(f"{t + offset:.6f} " + " ".join(f"{v:.9f}" for v in (*pos, *q)))
            keep_t.append(t)
            keep_c2w.append(c2w)
            keep_q.append(q)
        (base / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
        (base / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
        out[name] = (np.array(keep_t), np.stack(keep_c2w), np.stack(keep_q))
    return out


# --- shared helpers --------------------------------------------------------------------------------------


def test_select_frames_is_stride_then_cap():
    assert select_frames(10, stride=2, max_frames=3) == [0, 2, 4]
    assert select_frames(10, start=3, stride=3) == [3, 6, 9]
    assert select_frames(5, start=9) == []
    with pytest.raises(ValueError, match="stride"):
        select_frames(5, stride=0)


def test_associate_is_one_to_one_and_nearest_first():
    pairs = associate([0.0, 0.033, 0.066, 0.2], [0.01, 0.03, 0.07, 0.5], max_diff=0.02)
    assert pairs == [(0, 0), (1, 1), (2, 2)]
    # Both queries are nearest to reference 0: the closer query gets it, the other takes its next best.
    assert associate([0.0, 0.012], [0.011, 0.015], max_diff=0.02) == [(0, 1), (1, 0)]


# --- 7-Scenes --------------------------------------------------------------------------------------------


def test_7scenes_reads_test_split_poses_and_both_depth_sources(tmp_path):
    poses = write_7scenes(tmp_path, frames=7)
    seqs = sevenscenes.list_sequences(tmp_path, scenes=["chess"])  # stride 2 by default
    assert [s.name for s in seqs] == ["chess/seq-02", "chess/seq-05"]
    seq = seqs[0]
    assert [p.name for p in seq.image_paths] == [f"frame-{i:06d}.color.png" for i in (0, 2, 4, 6)]
    assert [p.name for p in seq.depth_paths][0] == "frame-000000.depth.proj.png"
    np.testing.assert_allclose(seq.c2w, poses["seq-02"][[0, 2, 4, 6]])
    np.testing.assert_allclose(seq.intrinsics, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
    raw = sevenscenes.list_sequences(tmp_path, scenes=["chess"], depth_source="raw", stride=1, max_frames=2)[0]
    assert [p.name for p in raw.depth_paths] == ["frame-000000.depth.png", "frame-000001.depth.png"]
    # Raw depth is in the depth camera: the sequence carries what registers it to the RGB camera.
    np.testing.assert_allclose(raw.depth_intrinsics[:2], [[585, 0, 319.5], [0, 585, 239.5]])
    assert raw.depth_to_rgb.shape == (4, 4) and seq.depth_to_rgb is None


def test_7scenes_depth_decoding_drops_65535(tmp_path):
    from fvkv.eval.images import read_depth_png

    write_7scenes(tmp_path, seqs=(1,), frames=2)
    seq = sevenscenes.list_sequences(tmp_path, scenes=["chess"], stride=1)[0]
    d = read_depth_png(
        seq.depth_paths[1],
        seq.depth_scale,
        min_depth=seq.depth_min,
        max_depth=seq.depth_max,
        invalid_raw=seq.invalid_raw,
    )
    assert d[0, 0] == 0.0  # 65535 = no measurement
    np.testing.assert_allclose(d[1:], np.round(surface_depth((48, 64), 1) * 1000)[1:] / 1000, rtol=1e-6)


def test_7scenes_names_the_missing_file(tmp_path):
    write_7scenes(tmp_path, seqs=(1,), frames=3, proj=False)
    with pytest.raises(FileNotFoundError, match=r"frame-000000\.depth\.proj\.png"):
        sevenscenes.list_sequences(tmp_path)
    (tmp_path / "chess" / "seq-01" / "frame-000002.pose.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"frame-000002\.pose\.txt"):
        sevenscenes.list_sequences(tmp_path, depth_source="raw")
    with pytest.raises(FileNotFoundError, match=r"TestSplit\.txt"):
        sevenscenes.list_sequences(tmp_path / "chess")
    (tmp_path / "chess" / "TestSplit.txt").write_text("sequence9\n")
    with pytest.raises(FileNotFoundError, match="seq-09"):
        sevenscenes.list_sequences(tmp_path)


# --- NRGBD -----------------------------------------------------------------------------------------------


def test_nrgbd_converts_opengl_poses_and_drops_nan_poses(tmp_path):
    c2w = write_nrgbd(tmp_path, frames=7, invalid=(2,))
    seq = nrgbd.list_sequences(tmp_path, scenes=["kitchen"], stride=1)[0]
    assert seq.name == "kitchen"
    assert seq.frame_ids == ["0", "1", "3", "4", "5", "6"]
    assert [p.name for p in seq.image_paths][:3] == ["img0.png", "img1.png", "img3.png"]
    np.testing.assert_allclose(seq.c2w, c2w[[0, 1, 3, 4, 5, 6]], atol=1e-12)
    np.testing.assert_allclose(seq.intrinsics[0, 0], 554.2562584220408)
    strided = nrgbd.list_sequences(tmp_path, scenes=["kitchen"])[0]  # stride 2 over the valid frames
    assert strided.frame_ids == ["0", "3", "5"]


def test_nrgbd_errors_name_the_file(tmp_path):
    write_nrgbd(tmp_path, frames=3, invalid=())
    (tmp_path / "kitchen" / "depth" / "depth1.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"depth1\.png"):
        nrgbd.list_sequences(tmp_path, scenes=["kitchen"], stride=1)
    (tmp_path / "kitchen" / "poses.txt").write_text("1 0 0 0\n0 1 0 0\n")
    with pytest.raises(ValueError, match="4 lines per frame"):
        nrgbd.list_sequences(tmp_path, scenes=["kitchen"])
    with pytest.raises(FileNotFoundError, match=r"poses\.txt"):
        nrgbd.list_sequences(tmp_path, scenes=["staircase"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"(?s)NRGBD under .*: 9 missing \(0 scenes found\).*whiteroom/poses"):
        nrgbd.list_sequences(tmp_path / "empty")


# --- Bonn ------------------------------------------------------------------------------------------------


def test_bonn_starts_at_30_caps_and_pairs_by_index(tmp_path):
    stamps = write_bonn(tmp_path, frames=40)
    seq = bonn.list_sequences(tmp_path, sequences=["balloon2"])[0]
    assert len(seq) == 10
    t_rgb, t_depth = stamps["balloon2"]
    assert [p.name for p in seq.image_paths] == [f"{t:.6f}.png" for t in t_rgb[30:40]]
    assert [p.name for p in seq.depth_paths] == [f"{t:.6f}.png" for t in t_depth[30:40]]
    assert seq.depth_scale == 5000.0
    capped = bonn.list_sequences(tmp_path, sequences=["balloon2"], start=0, max_frames=5)[0]
    assert len(capped) == 5


def test_bonn_timestamp_pairing_fixes_an_index_shift(tmp_path):
    stamps = write_bonn(tmp_path, frames=12, extra_depth=3)
    t_rgb, t_depth = stamps["balloon2"]
    by_index = bonn.list_sequences(tmp_path, sequences=["balloon2"], start=0)[0]
    by_time = bonn.list_sequences(tmp_path, sequences=["balloon2"], start=0, pairing="timestamp")[0]
    assert by_index.depth_paths[0].name == f"{t_depth[0]:.6f}.png"  # 3 frames early: the pitfall
    assert [p.name for p in by_time.depth_paths] == [f"{t:.6f}.png" for t in t_depth[3:]]
    with pytest.raises(ValueError, match="pairing"):
        bonn.list_sequences(tmp_path, sequences=["balloon2"], pairing="nearest")


def test_bonn_accepts_plain_folder_names_and_names_missing_ones(tmp_path):
    write_bonn(tmp_path, names=("crowd2",), frames=35, folder_prefix="")
    assert bonn.list_sequences(tmp_path, sequences=["crowd2"])[0].name == "crowd2"
    with pytest.raises(FileNotFoundError, match="rgbd_bonn_crowd3"):
        bonn.list_sequences(tmp_path, sequences=["crowd2", "crowd3"])


# --- TUM -------------------------------------------------------------------------------------------------


def test_tum_associates_by_timestamp_and_drops_unmatched_frames(tmp_path):
    truth = write_tum(tmp_path, frames=8, gap=(3,))
    seq = tum.list_sequences(tmp_path, sequences=["walking_xyz"])[0]
    t_keep, c2w, _ = truth["walking_xyz"]
    assert len(seq) == 7  # frame 3 has no free GT within 0.02 s
    assert [p.name for p in seq.image_paths] == [f"{t:.6f}.png" for t in t_keep]
    np.testing.assert_allclose(seq.c2w, c2w, atol=1e-8)  # each frame got the pose 0.015 s after it
    capped = tum.list_sequences(tmp_path, sequences=["walking_xyz"], max_frames=3)[0]
    assert len(capped) == 3


def test_tum_without_rgb_txt_uses_the_rgb_folder_and_errors_name_files(tmp_path):
    write_tum(tmp_path, frames=4)
    base = tmp_path / "rgbd_dataset_freiburg3_walking_xyz"
    (base / "rgb.txt").unlink()
    assert len(tum.list_sequences(tmp_path, sequences=["walking_xyz"])[0]) == 4
    (base / "groundtruth.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"groundtruth\.txt"):
        tum.list_sequences(tmp_path, sequences=["walking_xyz"])
    with pytest.raises(FileNotFoundError, match="rgbd_dataset_freiburg3_sitting_static"):
        tum.list_sequences(tmp_path)


def test_tum_default_sequences_are_the_eight_freiburg3_dynamic_ones():
    assert len(tum.SEQUENCES) == 8
    assert {s.split("_")[0] for s in tum.SEQUENCES} == {"sitting", "walking"}
    assert set(bonn.SEQUENCES) == {"balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous"}


# --- dataset roots ---------------------------------------------------------------------------------------


def test_resolve_roots_finds_dataset_folders(tmp_path):
    write_7scenes(tmp_path / "7scenes", seqs=(1,), frames=2)
    write_nrgbd(tmp_path / "neural_rgbd", frames=2, invalid=())
    roots = resolve_roots(tmp_path, "recon")
    assert roots == {"7scenes": tmp_path / "7scenes", "nrgbd": tmp_path / "neural_rgbd"}
    # With one dataset requested, ROOT may be the dataset itself.
    assert resolve_roots(tmp_path / "7scenes", "recon", ["7scenes"]) == {"7scenes": tmp_path / "7scenes"}
    with pytest.raises(FileNotFoundError, match="neural_rgbd"):
        resolve_roots(tmp_path / "7scenes" / "chess" / "seq-01", "recon")
    with pytest.raises(ValueError, match="not evaluated by task"):
        resolve_roots(tmp_path, "recon", ["bonn"])


def test_load_dataset_filters_sequences_and_overrides_selection(tmp_path):
    write_7scenes(tmp_path, scene="fire", seqs=(3, 4), frames=5)
    write_7scenes(tmp_path, scene="heads", seqs=(2,), frames=5)
    seqs = load_dataset("7scenes", tmp_path, sequences=["fire/seq-04", "heads"], stride=1, max_frames=2)
    assert [s.name for s in seqs] == ["fire/seq-04", "heads/seq-02"]
    assert all(len(s) == 2 for s in seqs)
    with pytest.raises(ValueError, match="no 7-Scenes sequence"):
        load_dataset("7scenes", tmp_path, sequences=["fire/seq-09"])
