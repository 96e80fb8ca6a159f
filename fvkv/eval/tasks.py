"""Per-sequence work of each task: load the model inputs and GT, and score the predictions.

``load_inputs`` decodes one :class:`~fvkv.eval.sequence.Sequence` into the frames the model takes and the
GT the metrics need; ``collect`` drains a predictor's per-frame outputs into numpy arrays; ``score`` turns
them into the task's metrics. :class:`EvalOptions` holds every protocol variant and describes the one in
use, so that it is printed with the results.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from fvkv._validate import integer
from fvkv.eval._util import choice
from fvkv.eval.sequence import Sequence

TASK_OUTPUTS = {"recon": ("world_points",), "depth": ("depth",), "pose": ("pose_enc",)}
PREDICTION_SHAPES = {  # per frame, after dropping the leading batch dimension of 1
    "depth": "[H, W] (from [1, H, W] or [1, H, W, 1])",
    "depth_conf": "[H, W] (from [1, H, W])",
    "world_points": "[H, W, 3] (from [1, H, W, 3])",
    "pose_enc": "[9] (from [1, 9])",
}


@dataclass
class EvalOptions:
    """Every protocol variant of the three tasks (defaults: the protocol's first reading).

    Attributes
    ----------
    task : {"recon", "depth", "pose"}
    start, stride, max_frames : int or None
        Frame selection overrides; None keeps each dataset's protocol default.
    depth_source : {"proj", "raw"}
        7-Scenes GT depth: the registered ``depth.proj.png``, or the raw ``depth.png`` registered to the RGB
        camera on load.
    nan_poses : {"drop", "identity"}
        NRGBD frames with a nan pose: dropped before the stride, or kept with an identity pose (StreamVGGT).
    align : {"median", "umeyama"}
        Reconstruction alignment: median-z + sigma scale, or Umeyama Sim(3) first.
    icp : bool
    crop : int
        Side of the evaluated central crop (224).
    points : {"head", "depth"}
        Predicted points from the point head, or the depth head unprojected with the predicted cameras.
    variant : {"standard", "long3d"}
    long3d_every : int
        Long3D keeps every n-th frame's points.
    long3d_pred_fraction : float or None
        Long3D: random fraction of predicted points kept before voxelisation (the paper quotes 0.02).
    depth_align : {"scale", "scale&shift", "scale&shift-l1", "scale&shift-adam"}
        See :data:`fvkv.eval.depth.ALIGN_MODES`.
    max_depth : float
    pairing : {"index", "timestamp"}
        Bonn RGB-depth pairing.
    height_rounding : {"round", "floor"} or None
        Convention (b) height; None: ``floor`` (518x378) for depth, ``round`` (518x392) for pose.
    max_diff : float
        TUM timestamp association limit (s).
    """

    task: str
    start: int | None = None
    stride: int | None = None
    max_frames: int | None = None
    depth_source: str = "proj"
    nan_poses: str = "drop"
    align: str = "median"
    icp: bool = True
    crop: int = 224
    points: str = "head"
    variant: str = "standard"
    long3d_every: int = 10
    long3d_pred_fraction: float | None = None
    depth_align: str = "scale"
    max_depth: float = 70.0
    pairing: str = "index"
    height_rounding: str | None = None
    max_diff: float = 0.02

    def __post_init__(self):
        choice("task", self.task, tuple(TASK_OUTPUTS))
        from fvkv.eval.depth import ALIGN_MODES

        choice("depth_source", self.depth_source, ("proj", "raw"))
        choice("nan_poses", self.nan_poses, ("drop", "identity"))
        choice("align", self.align, ("median", "umeyama"))
        choice("points", self.points, ("head", "depth"))
        choice("variant", self.variant, ("standard", "long3d"))
        choice("depth_align", self.depth_align, ALIGN_MODES)
        choice("pairing", self.pairing, ("index", "timestamp"))
        if self.height_rounding is not None:
            choice("height_rounding", self.height_rounding, ("round", "floor"))
        integer("crop", self.crop, minimum=1)
        integer("long3d_every", self.long3d_every, minimum=1)

    @property
    def rounding(self) -> str:
        """The convention (b) height rounding in effect."""
        if self.height_rounding is not None:
            return self.height_rounding
        return "floor" if self.task == "depth" else "round"

    def outputs(self) -> tuple[str, ...]:
        """Predictor outputs this run needs."""
        if self.task == "recon" and self.points == "depth":
            return ("depth", "pose_enc")
        return TASK_OUTPUTS[self.task]

    def reader_options(self, dataset: str) -> dict:
        """Keyword options of the dataset's reader."""
        return {
            "7scenes": {"depth_source": self.depth_source},
            "nrgbd": {"nan_poses": self.nan_poses},
            "bonn": {"pairing": self.pairing},
            "tum": {"max_diff": self.max_diff},
        }.get(dataset, {})

    def notes(self, dataset: str) -> list[str]:
        """Where this run follows one public evaluation code and not another, for ``dataset``.

        Printed with the protocol variant and written to ``summary.md`` and ``config.json``.
        """
        out = []
        if self.task == "recon":
            if dataset == "7scenes":
                if self.depth_source == "proj":
                    out.append(
                        "GT depth frame-*.depth.proj.png: the raw depth registered to the RGB camera by "
                        "SimpleRecon's data_scripts/7scenes_preprocessing.py (not shipped with 7-Scenes)"
                    )
                else:
                    out.append(
                        "GT depth: raw frame-*.depth.png registered to the RGB camera on load as SimpleRecon's "
                        "7scenes_preprocessing.py makes depth.proj.png (585 -> 525, its depth-to-colour "
                        "extrinsic, nearest point per pixel), in float metres instead of its mm truncation"
                    )
            if dataset == "nrgbd":
                if self.nan_poses == "drop":
                    out.append(
                        "frames with a nan pose dropped before the stride (StreamVGGT/CUT3R keep every frame, "
                        "a nan pose read as the identity: --nrgbd-nan-poses identity)"
                    )
                else:
                    out.append(
                        "frames with a nan pose kept with an identity pose, as StreamVGGT/CUT3R's loader "
                        "(their GT is placed at that pose)"
                    )
            if self.variant == "long3d":
                out.append(
                    "Long3D: the prediction is centred and scaled to the GT (mean distance to the centroid) "
                    "before the voxel grid and again after cleaning, so the score does not depend on the "
                    "prediction's scale; the GT keeps metres"
                )
        elif self.task == "depth":
            out.append(
                {
                    "scale": "one scale per sequence, IRLS L1 (10 it), as StreamVGGT/CUT3R's 'scale'",
                    "scale&shift": "scale&shift by least squares (CUT3R's lstsq reading; "
                    "StreamVGGT's 'scale&shift' is an L1 fit by Adam: --align scale&shift-adam, "
                    "or its converged minimum: scale&shift-l1)",
                    "scale&shift-l1": "scale&shift minimising the L1 error (exactly); StreamVGGT's Adam "
                    "(lr 1e-4, 1000 steps) stops short of this minimum: --align scale&shift-adam",
                    "scale&shift-adam": "scale&shift as StreamVGGT's code: Adam on the L1 error from "
                    "median(gt)/median(pred) and 0, lr 1e-4, at most 1000 steps (not its minimum: "
                    "scale&shift-l1)",
                }[self.depth_align]
            )
        return out

    def describe(self, dataset: str, selection: tuple | None = None) -> str:
        """One line naming the protocol variant used for ``dataset``.

        ``selection`` is the ``(start, stride, max_frames)`` the sequences were read with; by default the
        dataset's protocol values with this object's overrides.
        """
        from fvkv.eval.datasets import DATASETS

        info = DATASETS[dataset]
        if selection is None:
            selection = (
                info.start if self.start is None else self.start,
                info.stride if self.stride is None else self.stride,
                info.max_frames if self.max_frames is None else self.max_frames,
            )
        start, stride, cap = selection
        parts = [f"{info.title}", f"frames [{start}::{stride}][:{cap}]"]
        if self.task == "recon":
            parts.append(
                "images (a): principal-point crop, cover-resize, centre crop 518x392 (Lanczos RGB, nearest depth)"
            )
            if dataset == "7scenes":
                parts.append(
                    "GT depth frame-*.depth.proj.png"
                    if self.depth_source == "proj"
                    else "GT depth frame-*.depth.png registered to the RGB camera (585 -> 525)"
                )
            if dataset == "nrgbd":
                parts.append(
                    "nan-pose frames "
                    + ("dropped before the stride" if self.nan_poses == "drop" else "kept with an identity pose")
                )
            parts.append("points " + ("point head" if self.points == "head" else "depth head + predicted cameras"))
            if self.variant == "long3d":
                frac = "all" if self.long3d_pred_fraction is None else f"{self.long3d_pred_fraction:g}"
                parts.append(
                    f"Long3D: one frame in {self.long3d_every}, pred fraction {frac}, pred scaled to GT, "
                    "voxel 0.015, SOR 100/1.0, equal counts (seed 42), centre+scale, point-to-plane ICP "
                    "0.05/200"
                )
            else:
                parts.append(
                    "align "
                    + (
                        "median z + sigma scale (StreamVGGT/CUT3R)"
                        if self.align == "median"
                        else "Umeyama Sim(3), then median z + sigma scale"
                    )
                )
                parts.append(f"central {self.crop}x{self.crop} crop, GT-valid mask")
                parts.append("ICP point-to-point 0.1 m/30 it" if self.icp else "no ICP")
            parts.append("normals Open3D KNN30")
        elif self.task == "depth":
            h = "378" if self.rounding == "floor" else "392"
            parts.append(f"images (b): 518x{h} for 640x480 (height {self.rounding}ed to 14)")
            parts.append(f"RGB-depth pairing by {self.pairing}")
            how = {
                "scale": "IRLS L1, 10 it",
                "scale&shift": "least squares",
                "scale&shift-l1": "L1 minimum",
                "scale&shift-adam": "L1 by Adam, lr 1e-4, <= 1000 steps",
            }[self.depth_align]
            parts.append(f"align {self.depth_align} per sequence ({how})")
            parts.append(f"0 < GT < {self.max_depth:g} m, pred resized bicubic to GT, pixel-weighted mean")
        else:
            h = "378" if self.rounding == "floor" else "392"
            parts.append(f"images (b): 518x{h} for 640x480 (height {self.rounding}ed to 14)")
            parts.append(f"RGB-GT association <= {self.max_diff:g} s")
            parts.append("Sim(3) Umeyama on positions, ATE RMSE, RPE delta=1 frame, plain mean")
        return " | ".join(parts)

    def as_dict(self) -> dict:
        return asdict(self)


def load_inputs(seq: Sequence, options: EvalOptions):
    """Model frames and GT of one sequence.

    Returns
    -------
    frames : list[torch.Tensor [3, h, w]] in [0, 1]
    gt : dict
        recon: ``points [T, h, w, 3]`` (first camera's frame), ``valid [T, h, w]``, ``K [T, 3, 3]``;
        depth: ``depth [T, H, W]`` at the original resolution; pose: ``c2w [T, 4, 4]`` and ``image_hw``.
    """
    from fvkv.eval import images

    frames, gt = [], {}
    if options.task == "recon":
        if seq.depth_paths is None or seq.c2w is None or seq.intrinsics is None:
            raise ValueError(f"{seq.dataset}/{seq.name}: reconstruction needs depth, poses and intrinsics")
        depths, intr = [], []
        for img_path, depth_path in zip(seq.image_paths, seq.depth_paths, strict=True):
            depth = images.read_depth_png(
                depth_path,
                seq.depth_scale,
                min_depth=seq.depth_min,
                max_depth=seq.depth_max,
                invalid_raw=seq.invalid_raw,
            )
            rgb = images.read_rgb(img_path)
            if seq.depth_to_rgb is not None:
                # Raw depth of a separate depth camera (7-Scenes): into the RGB camera first, then the same
                # validity range as a registered file.
                depth = images.register_depth(
                    depth, seq.depth_intrinsics, seq.intrinsics, seq.depth_to_rgb, rgb.shape[:2]
                )
                depth[(depth < seq.depth_min) | (depth > seq.depth_max)] = 0.0
            rgb, depth, K = images.crop_resize_recon(rgb, depth, seq.intrinsics)
            frames.append(images.to_tensor(rgb))
            depths.append(depth)
            intr.append(K)
        from fvkv.eval.recon import backproject_depth

        # GT moves into the first evaluated camera's frame, where the model predicts.
        rel = np.linalg.inv(seq.c2w[0]) @ seq.c2w
        pts, valid = backproject_depth(np.stack(depths), np.stack(intr), rel)
        gt = {"points": pts.astype(np.float32), "valid": valid, "K": np.stack(intr)}
    elif options.task == "depth":
        if seq.depth_paths is None:
            raise ValueError(f"{seq.dataset}/{seq.name}: video depth needs GT depth")
        depths = []
        for img_path, depth_path in zip(seq.image_paths, seq.depth_paths, strict=True):
            rgb, _ = images.resize_video(images.read_rgb(img_path), rounding=options.rounding)
            frames.append(images.to_tensor(rgb))
            depths.append(
                images.read_depth_png(
                    depth_path,
                    seq.depth_scale,
                    min_depth=seq.depth_min,
                    max_depth=seq.depth_max,
                    invalid_raw=seq.invalid_raw,
                )
            )
        gt = {"depth": np.stack(depths)}
    else:
        if seq.c2w is None:
            raise ValueError(f"{seq.dataset}/{seq.name}: camera pose needs GT poses")
        for img_path in seq.image_paths:
            rgb, _ = images.resize_video(images.read_rgb(img_path), rounding=options.rounding)
            frames.append(images.to_tensor(rgb))
        gt = {"c2w": np.asarray(seq.c2w, dtype=np.float64), "image_hw": tuple(frames[0].shape[1:])}
    return frames, gt


def _per_frame(key: str, value, index: int) -> np.ndarray:
    """One frame's prediction as numpy without the batch dimension (see :data:`PREDICTION_SHAPES`)."""
    from fvkv.eval._util import to_numpy

    arr = to_numpy(f"prediction {key!r} of frame {index}", value, np.float32)
    if key == "depth" and arr.ndim == 4 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    want_ndim = {"depth": 3, "depth_conf": 3, "world_points": 4, "pose_enc": 2}[key]
    ok = arr.ndim == want_ndim and arr.shape[0] == 1
    ok = ok and (key != "world_points" or arr.shape[-1] == 3) and (key != "pose_enc" or arr.shape[-1] == 9)
    if not ok:
        raise ValueError(
            f"prediction {key!r} of frame {index} must be {PREDICTION_SHAPES[key]}, got shape {list(arr.shape)}"
        )
    return arr[0]


def collect(
    outputs, keys: tuple[str, ...], num_frames: int, *, desc: str = "", progress: bool = True, position: int = 0
) -> dict[str, np.ndarray]:
    """Drain per-frame prediction dicts into stacked arrays ``{key: [T, ...]}`` with a progress bar.

    Raises ValueError when the predictor yields another number of frames than it was given, or a frame
    lacks a needed key.
    """
    from tqdm.auto import tqdm

    stacks: dict[str, list] = {key: [] for key in keys}
    count = 0
    with tqdm(total=num_frames, desc=desc, disable=not progress, position=position, leave=True, unit="frame") as bar:
        for count, frame in enumerate(outputs, 1):
            if count > num_frames:
                raise ValueError(f"the predictor yielded more than the {num_frames} frames it was given")
            for key in keys:
                if key not in frame:
                    raise ValueError(f"the predictor's frame {count - 1} lacks {key!r} (it has {sorted(frame)})")
                stacks[key].append(_per_frame(key, frame[key], count - 1))
            bar.update(1)
    if count != num_frames:
        raise ValueError(f"the predictor yielded {count} frames for the {num_frames} it was given")
    return {key: np.stack(values) for key, values in stacks.items()}


def predicted_points(pred: dict, options: EvalOptions) -> np.ndarray:
    """Predicted points ``[T, h, w, 3]`` in the first camera's frame."""
    if options.points == "head":
        return pred["world_points"]
    from fvkv.eval.pose import pose_enc_to_c2w
    from fvkv.eval.recon import backproject_depth

    depth = pred["depth"]
    c2w, K = pose_enc_to_c2w(pred["pose_enc"], depth.shape[1:3])
    pts, _ = backproject_depth(depth, K, np.linalg.inv(c2w[0]) @ c2w)
    return pts


def score(seq: Sequence, options: EvalOptions, gt: dict, pred: dict) -> dict:
    """The task's metrics of one sequence (see the metric modules for the keys)."""
    if options.task == "recon":
        from fvkv.eval import recon

        pts = predicted_points(pred, options)
        if pts.shape != gt["points"].shape:
            raise ValueError(
                f"{seq.dataset}/{seq.name}: predicted points {list(pts.shape)} do not match the "
                f"GT grid {list(gt['points'].shape)}"
            )
        valid = gt["valid"] & np.isfinite(pts).all(-1)
        if options.variant == "long3d":
            every = slice(None, None, options.long3d_every)
            return recon.long3d_metrics(
                pts[every][valid[every]], gt["points"][every][valid[every]], pred_fraction=options.long3d_pred_fraction
            )
        p, g = recon.align_points(pts, gt["points"], valid, mode=options.align)
        p, g, v = (recon.center_crop(x, options.crop) for x in (p, g, valid))
        return recon.recon_metrics(p[v], g[v], icp=options.icp)
    if options.task == "depth":
        from fvkv.eval.depth import depth_metrics

        return depth_metrics(pred["depth"], gt["depth"], align=options.depth_align, max_depth=options.max_depth)
    from fvkv.eval.pose import pose_enc_to_c2w, pose_metrics

    # Pose decoding needs the model's input size: the size of the frames it was given.
    c2w, _ = pose_enc_to_c2w(pred["pose_enc"], gt["image_hw"])
    return pose_metrics(c2w, gt["c2w"])
