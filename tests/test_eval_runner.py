"""Runners end to end on synthetic datasets with stand-in predictors; sharding over 2 gloo ranks; the CLI.

Only the reconstruction tests need open3d: each asks for it (``require("open3d")``), so a machine where it cannot
load (no libusb) still runs the depth, pose, sharding and CLI tests here.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import socket
import sys
import types

import numpy as np
import pytest
import torch

from tests._cli import assert_user_error
from tests._optional import require

# Every test here but the last few writes its fixtures' images with OpenCV (tests.test_eval_readers), and
# opencv-python-headless loads without system libraries: the module needs it. open3d is asked for per test.
require("cv2", what="opencv (cv2)")

from fvkv.eval.datasets import load_dataset  # noqa: E402
from fvkv.eval.runner import evaluate_sequence, run_evaluation  # noqa: E402
from fvkv.eval.tasks import EvalOptions, load_inputs  # noqa: E402
from fvkv.options import RetentionOptions  # noqa: E402
from tests.test_eval_readers import write_bonn, write_nrgbd, write_tum  # noqa: E402


def frame_key(frame: torch.Tensor) -> str:
    return hashlib.sha1(frame.contiguous().numpy().tobytes()).hexdigest()


class Oracle:
    """Stand-in predictor: recognises each frame by content and yields the outputs stored for it."""

    def __init__(self):
        self.table: dict[str, dict[str, np.ndarray]] = {}

    def add(self, frame: torch.Tensor, **outputs: np.ndarray) -> None:
        key = frame_key(frame)
        assert key not in self.table, "two fixture frames have the same content"
        self.table[key] = {k: np.asarray(v, dtype=np.float32)[None] for k, v in outputs.items()}

    def __call__(self, frames):
        for frame in frames:
            yield {k: torch.from_numpy(v) for k, v in self.table[frame_key(frame)].items()}


def read_csv(path) -> list[dict]:
    with open(path) as handle:
        return list(csv.DictReader(handle))


def w2c_pose_enc(c2w: np.ndarray, quat_c2w: np.ndarray, fov=(1.0, 1.2)) -> np.ndarray:
    """StreamVGGT's encoding of a camera-to-world pose whose rotation is the quaternion ``quat_c2w``."""
    rot = c2w[:3, :3]
    conj = np.r_[-quat_c2w[:3], quat_c2w[3]]  # world-to-camera rotation R^T
    return np.r_[-rot.T @ c2w[:3, 3], conj, fov]


# --- independent computations -------------------------------------------------------------------------------


def irls_scale(p, g):
    s = g.mean() / p.mean()
    for _ in range(10):
        w = 1.0 / (np.abs(s * p - g) + 1e-8)
        s = max((w * p * g).sum() / (w * p * p).sum(), 1e-3)
    return s


def kabsch_sim3(src, dst):
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    fix = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    rot = u @ fix @ vt
    scale = np.trace(np.diag(d) @ fix) / (a**2).sum(1).mean()
    return scale, rot, mu_d - scale * rot @ mu_s


def brute_force_recon(pred, gt):
    import open3d as o3d

    dist = np.linalg.norm(pred[:, None] - gt[None], axis=-1)
    normals = []
    for pts in (pred, gt):
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        pcd.estimate_normals()
        normals.append(np.asarray(pcd.normals))
    acc, comp = dist.min(1), dist.min(0)
    nc1 = np.abs((normals[1][dist.argmin(1)] * normals[0]).sum(1))
    nc2 = np.abs((normals[0][dist.argmin(0)] * normals[1]).sum(1))
    return {
        "acc": acc.mean(),
        "acc_med": np.median(acc),
        "comp": comp.mean(),
        "comp_med": np.median(comp),
        "nc": (nc1.mean() + nc2.mean()) / 2,
        "nc_med": (np.median(nc1) + np.median(nc2)) / 2,
    }


# --- reconstruction --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recon_data(tmp_path_factory):
    from tests.test_eval_readers import write_7scenes

    root = tmp_path_factory.mktemp("recon")
    write_7scenes(root / "7scenes", seqs=(1,), frames=3, hw=(480, 640))
    write_nrgbd(root / "neural_rgbd", frames=4, hw=(480, 640), invalid=(1,), seed=1)
    datasets = {
        "7scenes": load_dataset("7scenes", root / "7scenes", sequences=["chess"], stride=1),
        "nrgbd": load_dataset("nrgbd", root / "neural_rgbd", sequences=["kitchen"], stride=1),
    }
    return root, datasets


def test_recon_runner_with_ground_truth_predictor_scores_zero(recon_data, tmp_path):
    require("open3d")  # the recon metrics (normals, ICP) are open3d's; the other runners need none of it
    _, datasets = recon_data
    options = EvalOptions(task="recon")
    oracle = Oracle()
    for seqs in datasets.values():
        for seq in seqs:
            frames, gt = load_inputs(seq, options)
            assert tuple(frames[0].shape) == (3, 392, 518)
            for frame, pts in zip(frames, gt["points"], strict=True):
                oracle.add(frame, world_points=pts)
    result = run_evaluation(
        options, datasets, oracle, tmp_path, label="oracle", retention=RetentionOptions(mid_capacity=16), progress=False
    )
    for name in ("7scenes", "nrgbd"):
        summary = result["datasets"][name]
        assert summary["acc"] < 1e-6 and summary["comp"] < 1e-6, name
        assert summary["nc"] > 1 - 1e-6 and summary["nc_med"] > 1 - 1e-6, name
    assert [r["sequence"] for r in result["sequences"]] == ["chess/seq-01", "kitchen"]
    assert result["sequences"][1]["frames"] == 3  # the nan-pose frame is not streamed
    md = (tmp_path / "summary.md").read_text()
    assert "7-Scenes Acc↓" in md and "NRGBD NC↑" in md and "FrameVGGT paper (M=16)" in md
    assert "0.033" in md and "0.663" in md  # the paper's M=16 numbers, beside ours
    assert "median z + sigma scale" in md and "central 224x224 crop" in md
    # Where the public codes differ, the results say which one this run follows.
    assert "frames with a nan pose dropped before the stride (StreamVGGT/CUT3R keep every frame" in md
    config = json.loads((tmp_path / "config.json").read_text())
    assert any("depth.proj.png" in n for n in config["protocol_notes"]["7scenes"])
    assert config["complete"] is True and config["missing"] == []
    rows = read_csv(tmp_path / "sequences.csv")
    assert [r["dataset"] for r in rows] == ["7scenes", "nrgbd"] and float(rows[0]["acc"]) < 1e-6
    log = read_csv(tmp_path / "log.csv")
    assert len(log) == 2 and float(log[0]["predict_s"]) >= 0 and float(log[0]["peak_rss_mib"]) > 0


def rotmat_to_quat(rot: np.ndarray) -> np.ndarray:
    """Scalar-last unit quaternion of a rotation matrix (Shepperd's method)."""
    tr = np.trace(rot)
    if tr > 0:
        w = math.sqrt(1 + tr) / 2
        return np.array(
            [(rot[2, 1] - rot[1, 2]) / (4 * w), (rot[0, 2] - rot[2, 0]) / (4 * w), (rot[1, 0] - rot[0, 1]) / (4 * w), w]
        )
    i = int(np.argmax(np.diag(rot)))
    j, k = (i + 1) % 3, (i + 2) % 3
    r = math.sqrt(1 + rot[i, i] - rot[j, j] - rot[k, k])
    q = np.zeros(4)
    q[i], q[j], q[k] = r / 2, (rot[j, i] + rot[i, j]) / (2 * r), (rot[k, i] + rot[i, k]) / (2 * r)
    q[3] = (rot[k, j] - rot[j, k]) / (2 * r)
    return q


def test_recon_runner_long3d_and_depth_head_points_on_ground_truth(recon_data, tmp_path):
    require("open3d")  # the recon metrics (normals, ICP) are open3d's; the other runners need none of it
    _, datasets = recon_data
    datasets = {"7scenes": datasets["7scenes"]}
    seq = datasets["7scenes"][0]
    oracle = Oracle()
    frames, gt = load_inputs(seq, EvalOptions(task="recon"))
    rel = np.linalg.inv(seq.c2w[0]) @ seq.c2w
    for t, frame in enumerate(frames):
        cam = (gt["points"][t] - rel[t, :3, 3]) @ rel[t, :3, :3]  # back into camera t: R^T (X - t)
        depth = np.where(gt["valid"][t], cam[..., 2], 0.0)
        K = gt["K"][t]
        fov = (2 * math.atan(196 / K[1, 1]), 2 * math.atan(259 / K[0, 0]))
        q = rotmat_to_quat(rel[t, :3, :3])
        oracle.add(frame, world_points=gt["points"][t], depth=depth, pose_enc=w2c_pose_enc(rel[t], q, fov))
    long3d = run_evaluation(
        EvalOptions(task="recon", variant="long3d", long3d_every=3),
        datasets,
        oracle,
        tmp_path / "long3d",
        progress=False,
    )["datasets"]["7scenes"]
    assert long3d["acc"] < 1e-6 and long3d["nc"] > 1 - 1e-6
    assert "Long3D: one frame in 3" in (tmp_path / "long3d" / "summary.md").read_text()
    # Depth head + decoded cameras: the encoding puts the principal point at the image centre, while the
    # GT intrinsics after convention (a) have it 0.4 px off, so the result is close to, not exactly, zero.
    heads = run_evaluation(
        EvalOptions(task="recon", points="depth"), datasets, oracle, tmp_path / "depth", progress=False
    )["datasets"]["7scenes"]
    assert heads["acc"] < 1e-3 and heads["nc"] > 0.95


def test_recon_runner_with_known_noise_matches_an_independent_computation(recon_data, tmp_path):
    require("open3d")  # the recon metrics (normals, ICP) are open3d's; the other runners need none of it
    _, datasets = recon_data
    options = EvalOptions(task="recon", icp=False, crop=24)
    rng = np.random.default_rng(0)
    oracle, expected = Oracle(), {}
    for seqs in datasets.values():
        for seq in seqs:
            frames, gt = load_inputs(seq, options)
            pts = gt["points"].astype(np.float64)
            # Wrong scale and depth offset (alignment must remove them) plus 1 cm noise (it must not).
            pred = 1.3 * (pts + rng.normal(scale=0.01, size=pts.shape)) + [0.0, 0.0, 0.5]
            for frame, p in zip(frames, pred, strict=True):
                oracle.add(frame, world_points=p)
            pred = pred.astype(np.float32).astype(np.float64)  # what the runner receives
            valid = gt["valid"]
            g = pts.copy()
            g[..., 2] -= np.median(pts[valid][:, 2])
            p = pred.copy()
            p[..., 2] -= np.median(pred[valid][:, 2])

            def sigma(x):
                return np.median(np.linalg.norm(x - np.median(x, axis=0), axis=1))

            p *= sigma(g[valid]) / np.clip(sigma(p[valid]), 1e-3, 1e3)
            top, left = (392 - 24) // 2, (518 - 24) // 2
            window = (slice(None), slice(top, top + 24), slice(left, left + 24))
            v = valid[window]
            expected[seq.name] = brute_force_recon(p[window][v], g[window][v])
    result = run_evaluation(
        options, datasets, oracle, tmp_path, label="noisy", retention=RetentionOptions(mid_capacity=12), progress=False
    )
    for row in result["sequences"]:
        for key, value in expected[row["sequence"]].items():
            assert row[key] == pytest.approx(value, rel=1e-6, abs=1e-9), (row["sequence"], key)
        assert 0.005 < row["acc"] < 0.05
    mean_acc = np.mean([e["acc"] for name, e in expected.items() if name == "kitchen"])
    assert result["datasets"]["nrgbd"]["acc"] == pytest.approx(mean_acc, rel=1e-6)
    assert "0.054" in (tmp_path / "summary.md").read_text()  # paper, NRGBD M=12


# --- video depth -----------------------------------------------------------------------------------------------


def red_depth(rgb: np.ndarray) -> np.ndarray:
    """Bonn GT raw depth of a frame = its red channel x 200 (so depth = red x 0.04 m; red 0 = invalid)."""
    return rgb[..., 0].astype(np.uint16) * 200


def red_depth_predictor(frames):
    """CLI stand-in: reads the depth back from the red channel at twice the GT scale."""
    for frame in frames:
        yield {"depth": (frame[0:1] * 255.0).round() * 0.08, "depth_conf": torch.ones_like(frame[0:1])}


def test_depth_runner_with_known_noise_matches_an_independent_computation(tmp_path):
    from fvkv.eval.images import read_depth_png

    write_bonn(tmp_path / "bonn", names=("balloon2", "crowd2"), frames=4, hw=(378, 518), depth_fn=red_depth)
    datasets = {"bonn": load_dataset("bonn", tmp_path / "bonn", sequences=["balloon2", "crowd2"], start=0)}
    options = EvalOptions(task="depth")
    rng = np.random.default_rng(1)
    oracle, expected = Oracle(), []
    for seq in datasets["bonn"]:
        frames, gt = load_inputs(seq, options)
        assert tuple(frames[0].shape) == (3, 378, 518)  # floor rounding: 518x378
        depth = np.stack([read_depth_png(p, 5000.0) for p in seq.depth_paths]).astype(np.float64)
        np.testing.assert_array_equal(gt["depth"], depth)
        pred = 0.5 * depth * (1 + 0.05 * rng.normal(size=depth.shape)) + 0.01
        for frame, d in zip(frames, pred, strict=True):
            oracle.add(frame, depth=d, depth_conf=np.ones_like(d))
        pred = pred.astype(np.float32).astype(np.float64)
        valid = (depth > 0) & (depth < 70)
        s = irls_scale(pred[valid], depth[valid])
        a = np.maximum(s * pred[valid], 1e-5)
        expected.append(
            (
                np.mean(np.abs(s * pred[valid] - depth[valid]) / depth[valid]),
                np.mean(np.maximum(a / depth[valid], depth[valid] / a) < 1.25),
                s,
                valid.sum(),
            )
        )
    result = run_evaluation(
        options, datasets, oracle, tmp_path / "out", retention=RetentionOptions(mid_capacity=24), progress=False
    )
    for row, (abs_rel, delta, s, n) in zip(result["sequences"], expected, strict=True):
        assert row["abs_rel"] == pytest.approx(abs_rel, rel=1e-7)
        assert row["delta_1_25"] == pytest.approx(delta, abs=1e-12)
        assert row["scale"] == pytest.approx(s, rel=1e-7) and row["valid_pixels"] == n
    weights = np.array([e[3] for e in expected], dtype=float)
    assert result["datasets"]["bonn"]["abs_rel"] == pytest.approx(
        np.sum(weights * [e[0] for e in expected]) / weights.sum(), rel=1e-7
    )
    assert "0.0512" in (tmp_path / "out" / "summary.md").read_text()  # paper, M=24


# --- camera pose ------------------------------------------------------------------------------------------------


def pose_oracle(truth: dict, datasets: dict, noise: float, seed: int = 2) -> tuple[Oracle, dict]:
    """An oracle yielding GT poses with ``noise`` m of position noise, and the independently computed scores."""
    rng = np.random.default_rng(seed)
    options = EvalOptions(task="pose")
    oracle, expected = Oracle(), {}
    for seq in datasets["tum"]:
        frames, gt = load_inputs(seq, options)
        _, c2w, quats = truth[seq.name]
        noisy = c2w.copy()
        noisy[:, :3, 3] += rng.normal(scale=noise, size=(len(c2w), 3))
        for frame, pose, q in zip(frames, noisy, quats, strict=True):
            oracle.add(frame, pose_enc=w2c_pose_enc(pose, q))
        s, rot, t = kabsch_sim3(noisy[:, :3, 3], c2w[:, :3, 3])
        pos = s * noisy[:, :3, 3] @ rot.T + t
        expected[seq.name] = math.sqrt(np.mean(np.sum((pos - c2w[:, :3, 3]) ** 2, axis=1)))
    return oracle, expected


@pytest.fixture(scope="module")
def tum_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("tum")
    truth = write_tum(root / "tum", names=("sitting_static", "sitting_xyz", "walking_xyz"), frames=6)
    datasets = {"tum": load_dataset("tum", root / "tum", sequences=["sitting_static", "sitting_xyz", "walking_xyz"])}
    return root, truth, datasets


def test_pose_runner_ground_truth_and_known_noise(tum_data, tmp_path):
    _, truth, datasets = tum_data
    oracle, _ = pose_oracle(truth, datasets, noise=0.0)
    exact = run_evaluation(EvalOptions(task="pose"), datasets, oracle, tmp_path / "gt", progress=False)
    assert exact["datasets"]["tum"]["ate"] < 1e-6 and exact["datasets"]["tum"]["rpe_rot"] < 1e-3

    oracle, expected = pose_oracle(truth, datasets, noise=0.05)
    noisy = run_evaluation(
        EvalOptions(task="pose"),
        datasets,
        oracle,
        tmp_path / "noisy",
        retention=RetentionOptions(mid_capacity=16),
        progress=False,
    )
    for row in noisy["sequences"]:
        assert row["ate"] == pytest.approx(expected[row["sequence"]], rel=1e-5)
    assert noisy["datasets"]["tum"]["ate"] == pytest.approx(np.mean(list(expected.values())), rel=1e-5)
    md = (tmp_path / "noisy" / "summary.md").read_text()
    assert "TUM-dynamics ATE↓" in md and "0.0386" in md and "518x392" in md


def test_an_unbounded_run_has_no_capacity_in_the_tables(tum_data, tmp_path):
    """An unbounded run is RetentionOptions.unbounded(), never mid_capacity=None: its tables carry no M."""
    _, truth, datasets = tum_data
    oracle, _ = pose_oracle(truth, datasets, noise=0.0)
    run_evaluation(
        EvalOptions(task="pose"), datasets, oracle, tmp_path, retention=RetentionOptions.unbounded(), progress=False
    )
    md = (tmp_path / "summary.md").read_text()
    assert "reports no numbers for an unbounded run" in md and "FrameVGGT paper (M=" not in md
    assert {row["mid_capacity"] for row in read_csv(tmp_path / "summary.csv")} == {""}
    assert json.loads((tmp_path / "config.json").read_text())["mid_capacity"] is None
    for bad in (16, {"mid_capacity": 16}):
        with pytest.raises(TypeError, match="retention must be a RetentionOptions or None"):
            run_evaluation(EvalOptions(task="pose"), datasets, oracle, tmp_path / "bad", retention=bad, progress=False)
    with pytest.raises(TypeError, match="mid_capacity"):
        run_evaluation(EvalOptions(task="pose"), datasets, oracle, tmp_path / "bad", mid_capacity=16, progress=False)
    assert not (tmp_path / "bad").exists()


def _shard_worker(rank: int, world: int, port: int, datasets, oracle, out_dir) -> None:
    os.environ.update(
        MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank)
    )
    run_evaluation(
        EvalOptions(task="pose"),
        datasets,
        oracle,
        out_dir,
        label="oracle",
        retention=RetentionOptions(mid_capacity=16),
        progress=False,
    )


def test_sharded_runner_on_two_gloo_ranks_writes_the_one_rank_tables(tum_data, tmp_path):
    import torch.multiprocessing as mp

    _, truth, datasets = tum_data
    oracle, _ = pose_oracle(truth, datasets, noise=0.03)
    run_evaluation(
        EvalOptions(task="pose"),
        datasets,
        oracle,
        tmp_path / "one",
        label="oracle",
        retention=RetentionOptions(mid_capacity=16),
        progress=False,
    )
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    mp.spawn(_shard_worker, args=(2, port, datasets, oracle, tmp_path / "two"), nprocs=2, join=True)
    for name in ("summary.md", "summary.csv", "sequences.md", "sequences.csv"):
        assert (tmp_path / "two" / name).read_text() == (tmp_path / "one" / name).read_text(), name
    log = read_csv(tmp_path / "two" / "log.csv")
    assert [r["rank"] for r in log] == ["0", "1", "0"]  # round-robin over the 3 sequences
    assert '"world_size": 2' in (tmp_path / "two" / "config.json").read_text()


# --- failures -------------------------------------------------------------------------------------------------


def test_runner_rejects_a_predictor_that_drops_frames_or_returns_bad_shapes(tum_data):
    _, _, datasets = tum_data
    seq = datasets["tum"][0]
    options = EvalOptions(task="pose")

    def short(frames):
        for _ in frames[:-1]:
            yield {"pose_enc": torch.zeros(1, 9)}

    with pytest.raises(ValueError, match="yielded 5 frames for the 6"):
        evaluate_sequence(seq, short, options, progress=False)

    def flat(frames):
        for _ in frames:
            yield {"pose_enc": torch.zeros(9)}

    with pytest.raises(ValueError, match="'pose_enc' of frame 0 must be"):
        evaluate_sequence(seq, flat, options, progress=False)

    def missing(frames):
        for _ in frames:
            yield {"depth": torch.zeros(1, 4, 4)}

    with pytest.raises(ValueError, match="lacks 'pose_enc'"):
        evaluate_sequence(seq, missing, options, progress=False)


# --- command line ---------------------------------------------------------------------------------------------


def test_cli_depth_with_a_stand_in_predictor(tmp_path, capsys):
    from fvkv.cli import main

    write_bonn(tmp_path / "data" / "bonn", names=("balloon2",), frames=3, hw=(378, 518), depth_fn=red_depth)
    rc = main(
        [
            "eval",
            "depth",
            "--data",
            str(tmp_path / "data"),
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
    printed = capsys.readouterr().out
    assert "protocol variant: Bonn | frames [0::1][:500]" in printed and "align scale per sequence" in printed
    rows = read_csv(tmp_path / "out" / "summary.csv")
    values = {r["metric"]: float(r["value"]) for r in rows}
    assert values["abs_rel"] < 1e-5 and values["delta_1_25"] == 1.0
    assert {r["metric"]: r["paper"] for r in rows}["abs_rel"] == "0.0525"  # default M = 16
    seq_rows = read_csv(tmp_path / "out" / "sequences.csv")
    assert float(seq_rows[0]["scale"]) == pytest.approx(0.5, rel=1e-5)


def test_cli_requires_a_model_and_names_missing_data(tmp_path, capsys):

    assert_user_error(capsys, ["eval", "pose", "--data", str(tmp_path)], "--checkpoint")
    stand_in = ["--predictor", "tests.test_eval_runner:red_depth_predictor"]
    assert_user_error(
        capsys, ["eval", "pose", "--data", str(tmp_path), *stand_in], "rgbd_dataset_freiburg3_sitting_static"
    )
    assert_user_error(capsys, ["eval", "recon", "--data", str(tmp_path), *stand_in], r"(?s)7scenes.*neural_rgbd")
    assert_user_error(
        capsys, ["eval", "recon", "--data", str(tmp_path / "absent"), *stand_in], r"data directory .*absent"
    )


def _fake_integration(calls: list, oracle: Oracle) -> types.ModuleType:
    module = types.ModuleType("fvkv.integrations.streamvggt")

    def load_streamvggt(checkpoint, device):
        calls.append(("load", str(checkpoint), str(device)))
        return "model"

    def stream(model, frames, *, outputs=(), progress=True, **cache_options):
        assert all(f.device.type == "cpu" and tuple(f.shape) == (3, 392, 518) for f in frames)
        calls.append(("stream", model, tuple(outputs), progress, cache_options))
        for out in oracle(frames):
            yield {k: v.to(torch.bfloat16) for k, v in out.items()}

    module.load_streamvggt, module.stream = load_streamvggt, stream
    return module


@pytest.mark.parametrize(
    "extra, label, cache",
    [
        (["--mid-capacity", "12", "--anchors", "2"], "fvkv M=12 num_anchors=2", {"mid_capacity": 12, "num_anchors": 2}),
        # Unbounded: M = the sequence's length (6 frames), so nothing is ever evicted.
        (["--unbounded"], "StreamVGGT (unbounded)", {"mid_capacity": 6}),
        (["--cuda-graph"], "fvkv M=16", {"mid_capacity": 16, "cuda_graph": True}),
    ],
)
def test_cli_checkpoint_path_builds_the_streamvggt_predictor(tum_data, tmp_path, monkeypatch, extra, label, cache):
    from fvkv import RetentionOptions
    from fvkv.cli import main

    root, truth, datasets = tum_data
    oracle, _ = pose_oracle(truth, datasets, noise=0.0)
    calls = []
    monkeypatch.setitem(sys.modules, "fvkv.integrations.streamvggt", _fake_integration(calls, oracle))
    rc = main(
        [
            "eval",
            "pose",
            "--data",
            str(root),
            "--sequences",
            "sitting_xyz",
            "--checkpoint",
            "w.pt",
            "--device",
            "cpu",
            "--out",
            str(tmp_path),
            "--no-progress",
            *extra,
        ]
    )
    assert rc == 0
    assert calls[0] == ("load", "w.pt", "cpu")
    # The retention options reach stream() as one RetentionOptions (resolved for the sequence), the rest as
    # stream keywords.
    stream_options = {k: v for k, v in cache.items() if k == "cuda_graph"}
    retention = RetentionOptions(**{k: v for k, v in cache.items() if k != "cuda_graph"})
    assert calls[1] == ("stream", "model", ("pose_enc",), False, {"retention": retention, **stream_options})
    md = (tmp_path / "summary.md").read_text()
    assert label in md
    if "--unbounded" in extra:
        assert "no numbers for an unbounded run" in md
    elif "--cuda-graph" in extra:
        assert "0.0386" in md  # paper, TUM ATE at M=16
    else:
        assert "0.0387" in md  # paper, TUM ATE at M=12
    # GT poses through bf16 (8 mantissa bits, positions ~1 m): the ATE stays at bf16's resolution.
    assert float(read_csv(tmp_path / "summary.csv")[0]["value"]) < 0.01


def test_missing_extras_name_the_eval_extra(monkeypatch):
    from fvkv.eval._util import require_cv2, require_open3d

    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    monkeypatch.setitem(sys.modules, "cv2", None)
    with pytest.raises(ImportError, match=r"open3d.*fvkv\[eval\]"):
        require_open3d()
    with pytest.raises(ImportError, match=r"opencv.*fvkv\[eval\]"):
        require_cv2()


def test_importing_the_cli_module_stays_light():
    import subprocess

    code = (
        "import sys, fvkv.cli.eval; heavy = [m for m in ('torch', 'numpy', 'open3d', 'cv2') if m in sys.modules];"
        " assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_real_stream_with_the_test_model_unbounded_equals_unpatched(tum_data, tmp_path, monkeypatch):
    """The real ``stream()`` of the adapter, with its protocol-faithful test model standing in for StreamVGGT."""
    import fvkv.integrations.streamvggt as adapter
    from fvkv.cli import main
    from fvkv.eval.pose import ate, pose_enc_to_c2w
    from tests.fake_streamvggt import FakeStreamVGGT

    root, _, datasets = tum_data
    torch.manual_seed(0)
    model = FakeStreamVGGT().eval()
    monkeypatch.setattr(adapter, "load_streamvggt", lambda checkpoint, device: model)
    seq = next(s for s in datasets["tum"] if s.name == "sitting_xyz")
    frames, gt = load_inputs(seq, EvalOptions(task="pose"))
    with torch.no_grad():
        poses = torch.cat([r["camera_pose"] for r in model.inference([{"img": f[None]} for f in frames])])
    unpatched = ate(pose_enc_to_c2w(poses, (392, 518))[0], gt["c2w"])

    scores = {}
    for name, extra in (("unbounded", ["--unbounded"]), ("m2", ["--mid-capacity", "2"])):
        assert (
            main(
                [
                    "eval",
                    "pose",
                    "--data",
                    str(root),
                    "--sequences",
                    "sitting_xyz",
                    "--checkpoint",
                    "w.pt",
                    "--device",
                    "cpu",
                    "--out",
                    str(tmp_path / name),
                    "--no-progress",
                    *extra,
                ]
            )
            == 0
        )
        scores[name] = float(read_csv(tmp_path / name / "sequences.csv")[0]["ate"])
    assert scores["unbounded"] == pytest.approx(unpatched, rel=1e-6)
    assert scores["m2"] != scores["unbounded"]  # M = 2 < 6 frames: the cache evicted
