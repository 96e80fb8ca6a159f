"""The protocol against the datasets as they are downloaded (issue 17, section 3).

Every fixture is written by the test in the dataset's own on-disk format: 7-Scenes' raw Kinect depth (a
depth camera of its own, beside the RGB camera), Bonn's whole-dataset archive layout, partial downloads,
NRGBD's nan poses; and the choices between public codes (Bonn's scale&shift fits, Long3D's scale).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tests._cli import assert_user_error
from tests._optional import require

cv2 = require("cv2", what="opencv (cv2)")

from fvkv.eval import bonn, nrgbd, sevenscenes  # noqa: E402
from fvkv.eval.datasets import load_dataset, resolve_roots  # noqa: E402
from fvkv.eval.sequence import Missing  # noqa: E402
from fvkv.eval.tasks import EvalOptions, load_inputs  # noqa: E402
from tests.test_eval_readers import write_bonn, write_nrgbd, write_raw_depth, write_rgb  # noqa: E402

# --- 7-Scenes raw depth -------------------------------------------------------------------------------------

# The 7-Scenes Kinect as SimpleRecon's data_scripts/7scenes_preprocessing.py describes it, restated here so
# that the test does not read fvkv's constants: RGB focal 525, depth focal 585, both centred on the 640x480
# image (that script's pixel centres sit at +0.5), and its depth-to-RGB transform.
RGB_F, DEPTH_F, W, H = 525.0, 585.0, 640, 480
D_TO_RGB = np.array(
    [
        [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03, -2.5558943178152542e-02],
        [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03, 1.0109636268061706e-04],
        [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01, 2.0318321729487039e-03],
        [0, 0, 0, 1],
    ]
)
# The corner of a room seen from inside: two walls tilted about both image axes, n_i . X = c_i in the first RGB
# camera's coordinates (metres). A ray from the camera ends on the nearer wall.
WALLS_N = np.array([[0.35, -0.25, 1.0], [-0.6, 0.1, 1.0]])
WALLS_N /= np.linalg.norm(WALLS_N, axis=1, keepdims=True)
WALLS_C = np.array([2.0, 1.8])


def ray_depth(origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Ray parameter where ``origin + t direction`` meets the room corner (``direction [..., 3]``)."""
    t = (WALLS_C - WALLS_N @ origin) / (direction @ WALLS_N.T)
    return np.where(t > 0, t, np.inf).min(-1)


def off_surface(points: np.ndarray) -> np.ndarray:
    """Distance of points ``[N, 3]`` to the nearer wall plane."""
    return np.abs(points @ WALLS_N.T - WALLS_C).min(-1)


def rot_y(a: float) -> np.ndarray:
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rgb_poses() -> np.ndarray:
    """Camera-to-world of two RGB frames (world = the first camera)."""
    second = np.eye(4)
    second[:3, :3] = rot_y(0.05)
    second[:3, 3] = [0.08, -0.02, 0.03]
    return np.stack([np.eye(4), second])


def raw_kinect_depth(c2w_rgb: np.ndarray) -> np.ndarray:
    """The raw depth (mm, uint16) the depth camera of an RGB camera at ``c2w_rgb`` records of the room."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    ray = np.stack([(u + 0.5 - W / 2) / DEPTH_F, (v + 0.5 - H / 2) / DEPTH_F, np.ones_like(u)], -1)
    c2w_depth = c2w_rgb @ D_TO_RGB  # depth camera -> RGB camera -> world (= first RGB camera)
    z = ray_depth(c2w_depth[:3, 3], ray @ c2w_depth[:3, :3].T)  # ray parameter = depth along the depth axis
    return np.round(z * 1000).astype(np.uint16)


def write_7scenes_raw(root, poses) -> None:
    """A 7-Scenes scene with only what the download ships: colour, raw depth and pose per frame."""
    rng = np.random.default_rng(3)
    scene = root / "chess"
    scene.mkdir(parents=True)
    (scene / "TestSplit.txt").write_text("sequence1\n")
    for i, c2w in enumerate(poses):
        stem = scene / "seq-01" / f"frame-{i:06d}"
        write_rgb(stem.with_name(stem.name + ".color.png"), rng, (H, W))
        write_raw_depth(stem.with_name(stem.name + ".depth.png"), raw_kinect_depth(c2w))
        np.savetxt(stem.with_name(stem.name + ".pose.txt"), c2w)


def simplerecon_depth_proj(raw: np.ndarray) -> np.ndarray:
    """SimpleRecon's 7scenes_preprocessing.py on one raw depth map, step by step (the reference).

    One change: the script keeps 65535 ("no measurement") pixels as 65.5 m points (it drops depth >= 100 m
    only); moved into the RGB camera they reach up to ~66 m, and ``(1000 * d).astype(np.uint16)`` wraps that
    around to small depths (66.03 m -> 0.494 m). They are dropped here first, as fvkv does.
    """
    depth = np.where(raw == 65535, 0, raw).astype(np.float32) / 1000
    eye = np.zeros((4, H, W))
    eye[0] = 0.5 + np.arange(W)[None, :]
    eye[1] = 0.5 + np.arange(H)[:, None]
    eye, depth = eye.reshape(4, -1), depth.reshape(-1)
    keep = (depth > 0) & (depth < 100)
    eye, depth = eye[:, keep], depth[keep]
    eye[0] -= W / 2
    eye[1] -= H / 2
    eye[0:2] /= DEPTH_F
    eye[0] *= depth
    eye[1] *= depth
    eye[2], eye[3] = depth, 1
    eye = D_TO_RGB @ eye
    depth = eye[2]
    eye[0] /= depth
    eye[1] /= depth
    eye[0:2] *= RGB_F
    eye[0] += W / 2
    eye[1] += H / 2
    out = np.full((H, W), 2e3, dtype=np.float32)
    for x, y, d in zip(np.round(eye[0]).astype(int), np.round(eye[1]).astype(int), depth):
        if 0 <= x < W and 0 <= y < H:
            out[y, x] = min(out[y, x], d)
    out[out > 1e3] = 0
    return (1000 * out).astype(np.uint16)


def test_7scenes_raw_depth_is_registered_to_the_rgb_camera(tmp_path):
    """Raw depth read as if it were in the 525 RGB camera put the walls' GT 21 mm off (median); now < 1 mm."""
    poses = rgb_poses()
    write_7scenes_raw(tmp_path, poses)
    seq = load_dataset("7scenes", tmp_path, sequences=["chess"], depth_source="raw", stride=1)[0]
    _, gt = load_inputs(seq, EvalOptions(task="recon", depth_source="raw"))
    pts, valid = gt["points"].astype(np.float64), gt["valid"]
    for t in range(len(poses)):  # GT in the first camera's frame, where the walls are n.X = c
        off = off_surface(pts[t][valid[t]])
        assert np.median(off) < 1e-3 and np.percentile(off, 99) < 3e-3, (t, np.median(off))
    # The depth camera's narrower view (585) fills the central ~574x431 of the 640x480 RGB image.
    assert 0.78 < valid.mean() < 0.84


def test_7scenes_raw_registration_reproduces_simplerecons_depth_proj(tmp_path):
    """fvkv's on-load registration equals the depth.proj.png SimpleRecon's script would write (mm truncation aside)."""
    from fvkv.eval.images import read_depth_png, register_depth

    raw = raw_kinect_depth(rgb_poses()[1])
    raw[100:140, 200:260] = 65535  # no measurement
    raw[300:310, :] = 0
    write_raw_depth(tmp_path / "frame-000000.depth.png", raw)
    cameras = sevenscenes.DEPTH_INTRINSICS, sevenscenes.INTRINSICS, sevenscenes.DEPTH_TO_RGB
    np.testing.assert_array_equal(sevenscenes.DEPTH_TO_RGB, D_TO_RGB)
    ours = register_depth(
        read_depth_png(
            tmp_path / "frame-000000.depth.png", 1000.0, min_depth=1e-3, max_depth=10.0, invalid_raw=(0, 65535)
        ),
        *cameras,
        (H, W),
    )
    ref = simplerecon_depth_proj(raw)
    both = (ours > 0) & (ref > 0)
    np.testing.assert_array_equal(ours > 0, ref > 0)
    assert np.abs(ours[both] * 1000 - ref[both]).max() <= 1.0  # the script truncates to whole mm


def test_7scenes_raw_perfect_prediction_scores_about_zero(tmp_path):
    """A prediction that is exactly the room scores Acc/Comp < 1 mm against raw GT registered on load."""
    require("open3d")
    from fvkv.eval.images import crop_resize_recon
    from fvkv.eval.runner import run_evaluation

    poses = rgb_poses()
    write_7scenes_raw(tmp_path / "data", poses)
    datasets = {
        "7scenes": load_dataset("7scenes", tmp_path / "data", sequences=["chess"], depth_source="raw", stride=1)
    }
    _, _, K = crop_resize_recon(np.zeros((H, W, 3), np.uint8), None, sevenscenes.INTRINSICS)

    def perfect(frames):
        v, u = np.mgrid[0 : frames[0].shape[1], 0 : frames[0].shape[2]].astype(np.float64)
        for c2w in poses:  # each pixel's ray, cut with the walls, in camera-0 coordinates
            ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ c2w[:3, :3].T
            z = ray_depth(c2w[:3, 3], ray)
            yield {"world_points": torch.from_numpy(c2w[:3, 3] + z[..., None] * ray).float()[None]}

    for icp in (True, False):  # unregistered: 4.6 / 6.9 mm with ICP, 12 / 15 mm without
        options = EvalOptions(task="recon", depth_source="raw", icp=icp)
        result = run_evaluation(options, datasets, perfect, tmp_path / f"out{icp}", progress=False)
        summary = result["datasets"]["7scenes"]
        assert summary["acc"] < 1.5e-3 and summary["comp"] < 1.5e-3, (icp, summary)
    assert "registered to the RGB camera" in (tmp_path / "outTrue" / "summary.md").read_text()


def test_7scenes_missing_depth_proj_names_the_script(tmp_path):
    write_7scenes_raw(tmp_path, rgb_poses()[:1])
    with pytest.raises(FileNotFoundError, match=r"depth\.proj\.png.*7scenes_preprocessing\.py.*--depth-source raw"):
        sevenscenes.list_sequences(tmp_path, scenes=["chess"])


# --- Bonn's official layout -----------------------------------------------------------------------------------


def test_bonn_accepts_the_official_archive_layout(tmp_path, capsys):
    """``bonn/rgbd_bonn_dataset/rgbd_bonn_<seq>/`` (the archive, the public scripts) reads like the flat layouts."""
    from fvkv.cli import main
    from tests.test_eval_runner import read_csv, red_depth

    write_bonn(
        tmp_path / "bonn" / "rgbd_bonn_dataset", names=("balloon2",), frames=3, hw=(378, 518), depth_fn=red_depth
    )
    roots = resolve_roots(tmp_path, "depth")
    seq = load_dataset("bonn", roots["bonn"], sequences=["balloon2"], start=0)[0]
    assert seq.image_paths[0].parent.parent.name == "rgbd_bonn_balloon2" and len(seq) == 3
    rc = main(
        [
            "eval",
            "depth",
            "--data",
            str(tmp_path),
            "--sequences",
            "balloon2",
            "--start",
            "0",
            "--predictor",
            "tests.test_eval_runner:red_depth_predictor",
            "--out",
            str(tmp_path / "out"),
            "--no-progress",
        ]
    )
    assert rc == 0
    values = {r["metric"]: float(r["value"]) for r in read_csv(tmp_path / "out" / "summary.csv")}
    assert values["abs_rel"] < 1e-5


def test_bonn_missing_sequence_lists_every_layout_tried(tmp_path):
    (tmp_path / "rgbd_bonn_dataset").mkdir()
    with pytest.raises(FileNotFoundError) as info:
        bonn.list_sequences(tmp_path, sequences=["crowd3"])
    message = str(info.value)
    for path in (
        tmp_path / "rgbd_bonn_crowd3",
        tmp_path / "rgbd_bonn_dataset" / "rgbd_bonn_crowd3",
        tmp_path / "crowd3",
    ):
        assert str(path) in message


# --- partial downloads --------------------------------------------------------------------------------------


def test_partial_bonn_download_lists_every_missing_sequence(tmp_path):
    write_bonn(tmp_path, names=("balloon2", "crowd2"), frames=32)
    with pytest.raises(FileNotFoundError) as info:  # strict: all of them, not the first
        bonn.list_sequences(tmp_path)
    for name in ("crowd3", "person_tracking2", "synchronous"):
        assert f"rgbd_bonn_{name}" in str(info.value)
    missing: list = []
    seqs = bonn.list_sequences(tmp_path, missing=missing)
    assert [s.name for s in seqs] == ["balloon2", "crowd2"]
    assert [m.name for m in missing] == ["crowd3", "person_tracking2", "synchronous"]
    assert all(isinstance(m, Missing) and m.dataset == "bonn" and "rgbd_bonn_" in m.reason for m in missing)


def test_partial_7scenes_download_reports_missing_scenes_and_sequences(tmp_path):
    write_7scenes_raw(tmp_path, rgb_poses()[:1])
    (tmp_path / "chess" / "TestSplit.txt").write_text("sequence1\nsequence2\n")  # seq-02 not unpacked
    missing: list = []
    seqs = load_dataset("7scenes", tmp_path, depth_source="raw", missing=missing)
    assert [s.name for s in seqs] == ["chess/seq-01"]
    names = [m.name for m in missing]
    assert names == ["chess/seq-02", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs"]
    with pytest.raises(FileNotFoundError, match=r"(?s)chess/seq-02.*stairs"):
        load_dataset("7scenes", tmp_path, depth_source="raw")


def test_cli_runs_what_is_there_warns_records_and_strict_fails(tmp_path, capsys):
    from fvkv.cli import main
    from tests.test_eval_runner import red_depth

    write_bonn(tmp_path / "bonn", names=("balloon2", "crowd2"), frames=3, hw=(378, 518), depth_fn=red_depth)
    args = [
        "eval",
        "depth",
        "--data",
        str(tmp_path),
        "--start",
        "0",
        "--no-progress",
        "--predictor",
        "tests.test_eval_runner:red_depth_predictor",
    ]
    assert main([*args, "--out", str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err
    for name in ("crowd3", "person_tracking2", "synchronous"):
        assert f"not evaluated (missing): bonn {name}" in err
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "Incomplete data: 3" in summary and "rgbd_bonn_synchronous" in summary
    config = json.loads((tmp_path / "out" / "config.json").read_text())
    assert config["complete"] is False and [m["name"] for m in config["missing"]] == [
        "crowd3",
        "person_tracking2",
        "synchronous",
    ]
    assert (tmp_path / "out" / "sequences.csv").read_text().count("\nbonn,") == 2

    assert_user_error(
        capsys,
        [*args, "--strict", "--out", str(tmp_path / "strict")],
        r"(?s)--strict: 3 missing.*crowd3.*person_tracking2.*synchronous",
    )
    assert not (tmp_path / "strict").exists()
    # Nothing found: fail with the list of all five.
    (tmp_path / "empty" / "bonn").mkdir(parents=True)
    assert_user_error(
        capsys,
        [*args[:2], "--data", str(tmp_path / "empty"), *args[4:]],
        r"(?s)nothing to evaluate.*5 missing.*balloon2.*synchronous",
    )


def test_a_missing_dataset_of_the_task_is_recorded(tmp_path):
    write_nrgbd(tmp_path / "neural_rgbd", frames=2, invalid=())
    missing: list = []
    assert list(resolve_roots(tmp_path, "recon", missing=missing)) == ["nrgbd"]
    assert [(m.dataset, m.name) for m in missing] == [("7scenes", "*")] and "7scenes" in missing[0].reason


# --- NRGBD nan poses ----------------------------------------------------------------------------------------


def test_nrgbd_nan_poses_dropped_or_kept_with_identity_as_streamvggt(tmp_path):
    write_nrgbd(tmp_path, frames=7, invalid=(2,))
    dropped = nrgbd.list_sequences(tmp_path, scenes=["kitchen"])[0]
    kept = nrgbd.list_sequences(tmp_path, scenes=["kitchen"], nan_poses="identity")[0]
    assert dropped.frame_ids == ["0", "3", "5"]  # stride 2 over the valid frames
    assert kept.frame_ids == ["0", "2", "4", "6"]  # stride 2 over every frame
    np.testing.assert_array_equal(kept.c2w[1], np.diag([1.0, -1.0, -1.0, 1.0]))  # identity, OpenGL -> OpenCV
    options = EvalOptions(task="recon")
    assert any("nan pose dropped before the stride" in n and "StreamVGGT" in n for n in options.notes("nrgbd"))
    assert "kept with an identity pose" in EvalOptions(task="recon", nan_poses="identity").describe("nrgbd")


# --- choices between public codes: Bonn's scale&shift, Long3D's scale ---------------------------------------


def _depth_pair(seed=0, n=200):
    rng = np.random.default_rng(seed)
    g = rng.uniform(0.5, 8.0, n)
    p = (g - 0.3) / 1.7 + rng.laplace(scale=0.05, size=n)
    p[:10] *= 3  # outliers
    return p, g


def test_scale_shift_l1_is_the_l1_minimum():
    from fvkv.eval.depth import fit_scale_shift, fit_scale_shift_l1

    p, g = _depth_pair(n=60)
    s, t = fit_scale_shift_l1(p, g)
    # The L1 line fit passes through two of the points: the best of all pairs is the minimum.
    i, j = np.triu_indices(len(p), 1)
    ps = (g[i] - g[j]) / (p[i] - p[j])
    ts = g[i] - ps * p[i]
    best = np.abs(ps[:, None] * p + ts[:, None] - g).sum(1).min()
    assert np.abs(s * p + t - g).sum() == pytest.approx(best, rel=1e-9)
    ls = fit_scale_shift(p, g)
    assert np.abs(ls[0] * p + ls[1] - g).sum() > best * 1.01  # least squares is not it


def lower_median(x: np.ndarray) -> float:
    """torch.median: the lower of the two middle values."""
    return float(np.sort(x.astype(np.float32))[(len(x) - 1) // 2])


def test_scale_shift_adam_is_streamvggts_adam_loop():
    from fvkv.eval.depth import fit_scale_shift_adam, fit_scale_shift_l1

    p, g = _depth_pair(seed=1)
    # StreamVGGT's absolute_value_scaling2, written out with Adam's update rule (float64).
    s, t = float(lower_median(g) / lower_median(p)), 0.0
    m, v, prev = np.zeros(2), np.zeros(2), None
    for k in range(1, 1001):
        r = s * p + t - g
        loss, grad = np.abs(r).sum(), np.array([(np.sign(r) * p).sum(), np.sign(r).sum()])
        m, v = 0.9 * m + 0.1 * grad, 0.999 * v + 0.001 * grad**2
        step = 1e-4 * (m / (1 - 0.9**k)) / (np.sqrt(v / (1 - 0.999**k)) + 1e-8)
        s, t = s - step[0], t - step[1]
        if prev is not None and abs(prev - loss) < 1e-6:
            break
        prev = loss
    ours = fit_scale_shift_adam(p, g)
    assert ours == pytest.approx((s, t), abs=2e-4)  # float32 in both StreamVGGT and fvkv
    assert abs(ours[1]) <= 0.1 + 1e-6  # lr 1e-4 x 1000 steps: far from ...
    assert abs(fit_scale_shift_l1(p, g)[1] - ours[1]) > 0.05  # ... the L1 minimum's shift (~0.18)


def test_depth_alignment_choice_is_printed_with_the_public_codes(tmp_path):
    from fvkv.eval.depth import depth_metrics

    p, g = _depth_pair(seed=2, n=120)
    shifts = set()
    for mode in ("scale&shift", "scale&shift-l1", "scale&shift-adam"):
        out = depth_metrics(p.reshape(1, 10, 12), g.reshape(1, 10, 12), align=mode)
        shifts.add(round(out["shift"], 6))
    assert len(shifts) == 3  # three different fits
    note = " ".join(EvalOptions(task="depth", depth_align="scale&shift").notes("bonn"))
    assert "least squares" in note and "StreamVGGT" in note and "Adam" in note


def test_long3d_scores_do_not_depend_on_the_prediction_scale():
    """The same predicted shape at 0.5x, 1x and 2x scores the same (before: Acc 1.50 / 1.21 / 1.18 cm)."""
    require("open3d")
    from fvkv.eval.recon import long3d_metrics

    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 2, size=(20000, 2))
    gt = np.c_[xy, 0.3 * np.sin(2 * xy[:, 0]) * np.cos(3 * xy[:, 1])]
    pred = gt + rng.normal(scale=0.01, size=gt.shape)
    ref = long3d_metrics(pred, gt)
    assert 0.005 < ref["acc"] < 0.02
    # Equal to rounding (open3d's threaded normals/ICP vary in the last digit from one call to the next).
    for c in (0.5, 2.0, 0.37, 1.7):
        assert long3d_metrics(c * pred + [1.0, -2.0, 0.5], gt) == pytest.approx(ref, rel=1e-9), c
