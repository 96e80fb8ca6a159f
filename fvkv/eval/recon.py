"""Multi-view reconstruction metrics of the protocol: Acc, Comp and normal consistency (NC).

The standard pipeline of one sequence (7-Scenes, NRGBD) is::

    gt, valid = backproject_depth(depth, K, c2w_in_camera0)      # [T, H, W, 3]
    pred, gt = align_points(pred, gt, valid, mode="median")       # or "umeyama" (Sim(3) first)
    pred, gt, valid = (center_crop(x, 224) for x in (pred, gt, valid))
    scores = recon_metrics(pred[valid], gt[valid], icp=True)

``long3d_metrics`` is the Long3D variant (voxel grid, outlier removal, equal counts, point-to-plane ICP);
``write_ply`` saves a coloured cloud. open3d is imported inside the functions that need it (the ``fvkv[eval]`` extra).
"""

from __future__ import annotations

import numpy as np

from fvkv._files import atomic_path, open_atomic
from fvkv._validate import integer
from fvkv.eval._util import OptionalDependencyError, array, choice, points, require_open3d, to_numpy

METRIC_KEYS = ("acc", "acc_med", "comp", "comp_med", "nc", "nc_med")
ALIGN_MODES = ("median", "umeyama")


def backproject_depth(depth, K, c2w=None) -> tuple[np.ndarray, np.ndarray]:
    """Back-project depth maps to 3D points: ``X_cam = ((u-cx) z/fx, (v-cy) z/fy, z)``, then ``c2w``.

    Parameters
    ----------
    depth : array [T, H, W]
        Metric depth; a pixel is valid where it is finite and > 0.
    K : array [3, 3] or [T, 3, 3]
        Pinhole intrinsics (pixel ``(u, v)`` = column, row; pixel centres at integer coordinates).
    c2w : array [4, 4] or [T, 4, 4], optional
        Camera-to-world transforms; ``None`` keeps camera coordinates.

    Returns
    -------
    points : np.ndarray [T, H, W, 3]
        Invalid pixels hold 0.
    valid : np.ndarray [T, H, W] bool
    """
    z = array("depth", depth, shape=(None, None, None))
    frames, height, width = z.shape
    intr = to_numpy("K", K)
    if intr.shape == (3, 3):
        intr = np.broadcast_to(intr, (frames, 3, 3))
    if intr.shape != (frames, 3, 3):
        raise ValueError(f"K must have shape [3, 3] or [{frames}, 3, 3], got {list(intr.shape)}")
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, 0.0)
    v, u = np.meshgrid(np.arange(height, dtype=np.float64), np.arange(width, dtype=np.float64), indexing="ij")
    fx, fy = intr[:, 0, 0, None, None], intr[:, 1, 1, None, None]
    cx, cy = intr[:, 0, 2, None, None], intr[:, 1, 2, None, None]
    pts = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1)
    if c2w is not None:
        pose = to_numpy("c2w", c2w)
        if pose.shape == (4, 4):
            pose = np.broadcast_to(pose, (frames, 4, 4))
        if pose.shape != (frames, 4, 4):
            raise ValueError(f"c2w must have shape [4, 4] or [{frames}, 4, 4], got {list(pose.shape)}")
        if not np.all(np.isfinite(pose)):
            raise ValueError("c2w contains non-finite values")
        pts = np.einsum("tij,thwj->thwi", pose[:, :3, :3], pts) + pose[:, None, None, :3, 3]
        pts = np.where(valid[..., None], pts, 0.0)
    return pts, valid


def center_crop(x, size: int = 224) -> np.ndarray:
    """The central ``size x size`` window of every frame of ``x [T, H, W, ...]``.

    The window starts at ``((H - size) // 2, (W - size) // 2)``.
    """
    arr = np.asarray(x) if not hasattr(x, "detach") else to_numpy("x", x)
    if arr.ndim < 3:
        raise ValueError(f"x must have shape [T, H, W, ...], got {list(arr.shape)}")
    height, width = arr.shape[1:3]
    size = integer("size", size, minimum=1)
    if size > height or size > width:
        raise ValueError(f"size {size} is larger than the frames ({height}x{width})")
    top, left = (height - size) // 2, (width - size) // 2
    return arr[:, top : top + size, left : left + size]


def _sigma(pts: np.ndarray) -> float:
    """Median distance of the points to their per-axis median."""
    return float(np.median(np.linalg.norm(pts - np.median(pts, axis=0), axis=1)))


def align_points(pred, gt, valid=None, *, mode: str = "median") -> tuple[np.ndarray, np.ndarray]:
    """Bring a predicted point map to the ground truth's frame and scale (protocol alignment).

    ``median`` (StreamVGGT/CUT3R): for GT and prediction separately subtract the median z over all valid
    pixels, then scale the prediction by ``sigma_gt / clip(sigma_pred, 1e-3, 1e3)``, where ``sigma`` is
    the median distance to the per-axis median. ``umeyama``: first apply the Sim(3) that maps the valid
    predicted points onto their GT pixels (Umeyama), then the ``median`` step.

    Parameters
    ----------
    pred, gt : array [..., 3]
        Predicted and GT points of the same pixels (GT already in the first camera's frame).
    valid : array [...] bool, optional
        Pixels used for the statistics (default: all); the alignment is applied to every pixel.
    mode : {"median", "umeyama"}

    Returns
    -------
    pred_aligned, gt_aligned : np.ndarray [..., 3]
    """
    choice("mode", mode, ALIGN_MODES)
    p = to_numpy("pred", pred).copy()
    g = to_numpy("gt", gt).copy()
    if p.shape != g.shape or p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"pred and gt must have one shape [..., 3], got {list(p.shape)} and {list(g.shape)}")
    mask = np.ones(p.shape[:-1], bool) if valid is None else to_numpy("valid", valid, bool)
    if mask.shape != p.shape[:-1]:
        raise ValueError(f"valid must have shape {list(p.shape[:-1])}, got {list(mask.shape)}")
    mask = mask & np.isfinite(p).all(-1) & np.isfinite(g).all(-1)
    if mask.sum() < 3:
        raise ValueError(f"valid selects {int(mask.sum())} finite points; the alignment needs at least 3")
    if mode == "umeyama":
        from fvkv.eval.pose import umeyama

        scale, rot, t = umeyama(p[mask], g[mask])
        p = scale * p @ rot.T + t
    g[..., 2] -= np.median(g[mask][:, 2])
    p[..., 2] -= np.median(p[mask][:, 2])
    p *= _sigma(g[mask]) / np.clip(_sigma(p[mask]), 1e-3, 1e3)
    return p, g


def _nearest(query: np.ndarray, data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance and index of each query point's nearest neighbour in ``data`` (exact, open3d NNS)."""
    o3d = require_open3d()
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(np.ascontiguousarray(data)))
    nns.knn_index()
    idx, dist2 = nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(query)), 1)
    return np.sqrt(dist2.numpy()[:, 0]), idx.numpy()[:, 0]


def cloud_metrics(pred_pts, gt_pts, pred_normals, gt_normals) -> dict:
    """Acc/Comp/NC of two already registered clouds with given normals.

    Acc: distance of each predicted point to its nearest GT point (mean, median); NC1 = mean
    ``|n_gt(nn) . n_pred|``. Comp and NC2 the same from GT to prediction. ``nc = (NC1 + NC2) / 2`` and
    ``nc_med`` the same from the medians.

    Parameters
    ----------
    pred_pts, pred_normals : array [N, 3]
    gt_pts, gt_normals : array [M, 3]

    Returns
    -------
    dict
        ``acc, acc_med, comp, comp_med, nc, nc_med`` (floats).
    """
    p = points("pred_pts", pred_pts)
    g = points("gt_pts", gt_pts)
    pn = array("pred_normals", pred_normals, shape=(p.shape[0], 3))
    gn = array("gt_normals", gt_normals, shape=(g.shape[0], 3))
    acc, idx_pg = _nearest(p, g)
    comp, idx_gp = _nearest(g, p)
    nc1 = np.abs(np.sum(gn[idx_pg] * pn, axis=1))
    nc2 = np.abs(np.sum(pn[idx_gp] * gn, axis=1))
    return {
        "acc": float(acc.mean()),
        "acc_med": float(np.median(acc)),
        "comp": float(comp.mean()),
        "comp_med": float(np.median(comp)),
        "nc": float((nc1.mean() + nc2.mean()) / 2),
        "nc_med": float((np.median(nc1) + np.median(nc2)) / 2),
    }


def _cloud(o3d, pts: np.ndarray):
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(pts)))


def _register_and_score(o3d, pcd_p, pcd_g, estimation, threshold: float, max_iter: int) -> dict:
    """Rigid ICP of the prediction onto the GT (skipped when ``estimation`` is None), normals, metrics."""
    if estimation is not None:
        reg = o3d.pipelines.registration
        result = reg.registration_icp(
            pcd_p,
            pcd_g,
            float(threshold),
            np.eye(4),
            estimation,
            reg.ICPConvergenceCriteria(max_iteration=int(max_iter)),
        )
        pcd_p.transform(result.transformation)
    pcd_p.estimate_normals()
    pcd_g.estimate_normals()
    return cloud_metrics(
        np.asarray(pcd_p.points), np.asarray(pcd_g.points), np.asarray(pcd_p.normals), np.asarray(pcd_g.normals)
    )


def recon_metrics(pred_pts, gt_pts, *, icp: bool = True, icp_threshold: float = 0.1, icp_max_iter: int = 30) -> dict:
    """Acc, Acc_med, Comp, Comp_med, NC, NC_med of a predicted cloud against the GT cloud.

    With ``icp`` the prediction is first registered rigidly to the GT (Open3D point-to-point ICP,
    threshold ``icp_threshold``, identity initialisation, ``icp_max_iter`` iterations); then normals of
    both clouds are estimated with Open3D's defaults (KNN 30) and :func:`cloud_metrics` is computed.

    Parameters
    ----------
    pred_pts : array [N, 3]
        Predicted points, already aligned in scale (see :func:`align_points`).
    gt_pts : array [M, 3]
        Ground-truth points.
    icp : bool
    icp_threshold : float
        Maximum correspondence distance in metres.
    icp_max_iter : int

    Returns
    -------
    dict
        ``acc, acc_med, comp, comp_med, nc, nc_med`` (floats).
    """
    o3d = require_open3d()
    p = points("pred_pts", pred_pts)
    g = points("gt_pts", gt_pts)
    pcd_p, pcd_g = _cloud(o3d, p), _cloud(o3d, g)
    estimation = o3d.pipelines.registration.TransformationEstimationPointToPoint() if icp else None
    return _register_and_score(o3d, pcd_p, pcd_g, estimation, icp_threshold, icp_max_iter)


def _centre_and_scale(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``p`` centred on its centroid and scaled so that its mean distance to it equals ``g``'s."""
    p = p - p.mean(0)
    spread_g = np.linalg.norm(g - g.mean(0), axis=1).mean()
    return p * (spread_g / max(np.linalg.norm(p, axis=1).mean(), 1e-12))


def long3d_metrics(
    pred_pts,
    gt_pts,
    *,
    voxel_size: float = 0.015,
    outlier_neighbors: int = 100,
    outlier_std: float = 1.0,
    seed: int = 42,
    icp_threshold: float = 0.05,
    icp_max_iter: int = 200,
    pred_fraction: float | None = None,
) -> dict:
    """The Long3D variant of :func:`recon_metrics`.

    Steps: optionally keep a random ``pred_fraction`` of the predicted points (the paper quotes 2% to
    match GT density); centre the prediction and scale it so that its mean distance to the centroid equals
    the GT's; voxel-downsample both clouds (``voxel_size``); statistical outlier removal
    (``outlier_neighbors``, ``outlier_std``); randomly reduce the larger cloud to the smaller's count
    (``seed``); centre both clouds on their centroids and scale the prediction again in the same way (the
    GT keeps metres); point-to-plane ICP (``icp_threshold``, ``icp_max_iter``); normals and metrics as in
    :func:`recon_metrics`.

    The first scaling makes the score independent of the prediction's scale: the voxel size, the ICP
    threshold (metres) and so the cleaned clouds would otherwise depend on the arbitrary unit of the
    prediction (the same shape at 0.5x and 2x scored differently); now any scale (and offset) of the
    prediction scores the same up to rounding.

    Parameters
    ----------
    pred_pts : array [N, 3]
    gt_pts : array [M, 3]

    Returns
    -------
    dict
        ``acc, acc_med, comp, comp_med, nc, nc_med`` (floats).
    """
    o3d = require_open3d()
    p = points("pred_pts", pred_pts)
    g = points("gt_pts", gt_pts)
    rng = np.random.default_rng(seed)
    if pred_fraction is not None:
        if not 0 < pred_fraction <= 1:
            raise ValueError(f"pred_fraction must lie in (0, 1], got {pred_fraction}")
        keep = max(1, int(round(pred_fraction * p.shape[0])))
        p = p[np.sort(rng.choice(p.shape[0], keep, replace=False))]
    p = _centre_and_scale(p, g)
    clouds = []
    for pts in (p, g):
        pcd = _cloud(o3d, pts).voxel_down_sample(float(voxel_size))
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=int(outlier_neighbors), std_ratio=float(outlier_std))
        clouds.append(np.asarray(pcd.points))
    p, g = clouds
    if min(p.shape[0], g.shape[0]) < 3:
        raise ValueError(f"after cleaning, pred_pts keeps {p.shape[0]} and gt_pts {g.shape[0]} points; need >= 3")
    n = min(p.shape[0], g.shape[0])
    if p.shape[0] > n:
        p = p[np.sort(rng.choice(p.shape[0], n, replace=False))]
    if g.shape[0] > n:
        g = g[np.sort(rng.choice(g.shape[0], n, replace=False))]
    g = g - g.mean(0)
    p = _centre_and_scale(p, g)
    pcd_p, pcd_g = _cloud(o3d, p), _cloud(o3d, g)
    pcd_g.estimate_normals()  # point-to-plane ICP needs target normals
    estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    return _register_and_score(o3d, pcd_p, pcd_g, estimation, icp_threshold, icp_max_iter)


def average_recon_metrics(rows: list[dict]) -> dict:
    """Dataset score: the plain mean over sequences of each of ``acc ... nc_med``."""
    if not rows:
        raise ValueError("rows must hold at least one sequence's metrics")
    return {key: float(np.mean([row[key] for row in rows])) for key in METRIC_KEYS}


def write_ply(path, pts, colors) -> None:
    """Write a coloured point cloud as PLY: through open3d when installed, else a binary little-endian PLY.

    Parameters
    ----------
    path : path of the ``.ply`` file
    pts : array [N, 3]
        Finite coordinates.
    colors : array [N, 3], uint8
        RGB per point.
    """

    pts = points("pts", pts, min_points=0)
    colors = array("colors", colors, shape=(pts.shape[0], 3), dtype=np.uint8)
    try:
        o3d = require_open3d()
    except OptionalDependencyError:  # not installed, or fails to load: write the PLY by hand
        o3d = None
    if o3d is not None:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        cloud.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
        with atomic_path(path) as tmp:
            if not o3d.io.write_point_cloud(str(tmp), cloud):
                raise OSError(f"open3d could not write {path}")
        return
    vertex = np.empty(
        len(pts), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    )
    for i, name in enumerate("xyz"):
        vertex[name] = pts[:, i]
    for i, name in enumerate(("red", "green", "blue")):
        vertex[name] = colors[:, i]
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(pts)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open_atomic(path, "wb") as f:
        f.write(header.encode())
        f.write(vertex.tobytes())
