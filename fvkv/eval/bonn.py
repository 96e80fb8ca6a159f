"""Bonn RGB-D Dynamic reader (video depth).

Layout: each sequence folder holds ``rgb/<timestamp>.png`` and ``depth/<timestamp>.png`` (16-bit, /5000 ->
metres, 0 = invalid). Under the dataset folder ``ROOT`` the sequence folder may be (tried in this order)
``ROOT/rgbd_bonn_<name>`` (the unpacked sequence archives), ``ROOT/rgbd_bonn_dataset/rgbd_bonn_<name>`` (the
whole-dataset archive, and the public scripts' ``data/eval/bonn/rgbd_bonn_dataset``) or ``ROOT/<name>``.
Sequences balloon2, crowd2, crowd3, person_tracking2, synchronous; frames ``[30::1][:500]``.

RGB and depth run at slightly different rates. ``pairing="index"`` pairs the sorted lists by position,
as the common preparations (and so the published numbers) do; ``pairing="timestamp"`` associates them
by timestamp (max 0.02 s) instead.
"""

from __future__ import annotations

from pathlib import Path

from fvkv.eval._util import choice
from fvkv.eval.sequence import Missing, Sequence, associate, report_missing, require_dir, select_frames

NAME = "bonn"
SEQUENCES = ("balloon2", "crowd2", "crowd3", "person_tracking2", "synchronous")
PAIRINGS = ("index", "timestamp")


def _timestamp(path: Path) -> float | None:
    try:
        return float(path.stem)
    except ValueError:
        return None


def _sorted_pngs(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix == ".png"]
    if not files:
        raise FileNotFoundError(f"expected png files in {folder}; none found")
    # Timestamps sort numerically; other names (renamed preparations) lexicographically.
    return sorted(files, key=lambda p: (_timestamp(p) is None, _timestamp(p) or 0.0, p.name))


def sequence_layouts(root: Path, name: str) -> list[Path]:
    """Every folder that may hold Bonn sequence ``name`` under the dataset folder ``root``, in search order."""
    return [root / f"rgbd_bonn_{name}", root / "rgbd_bonn_dataset" / f"rgbd_bonn_{name}", root / name]


def sequence_dir(root: Path, name: str) -> Path:
    """The folder of sequence ``name`` (see :func:`sequence_layouts`); FileNotFoundError lists every layout."""
    candidates = sequence_layouts(Path(root), name)
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"expected Bonn sequence directory {' or '.join(map(str, candidates))} (not found)")


def list_sequences(
    root,
    *,
    sequences=SEQUENCES,
    pairing: str = "index",
    start: int = 30,
    stride: int = 1,
    max_frames: int | None = 500,
    missing: list | None = None,
) -> list[Sequence]:
    """The Bonn sequences under ``root`` with paired RGB and depth, frames ``[start::stride][:max_frames]``.

    Parameters
    ----------
    missing : list, optional
        Partial downloads. ``None`` (strict): missing sequences raise one FileNotFoundError listing every
        one with the layouts tried. A list: each is appended as a :class:`Missing` and skipped.

    Returns
    -------
    list[Sequence]
        ``depth_scale = 5000``; no poses or intrinsics (the depth task needs neither).
    """
    choice("pairing", pairing, PAIRINGS)
    root = require_dir(Path(root), "Bonn")
    out, problems = [], []
    for name in sequences:
        try:
            seq_dir = sequence_dir(root, name)
            rgb = _sorted_pngs(require_dir(seq_dir / "rgb", f"Bonn {name} rgb"))
            depth = _sorted_pngs(require_dir(seq_dir / "depth", f"Bonn {name} depth"))
        except FileNotFoundError as err:
            problems.append(Missing(NAME, name, str(err)))
            continue
        if pairing == "index":
            pairs = [(i, i) for i in range(min(len(rgb), len(depth)))]
        else:
            t_rgb, t_depth = [_timestamp(p) for p in rgb], [_timestamp(p) for p in depth]
            if None in t_rgb or None in t_depth:
                bad = next(p for p, t in zip(rgb + depth, t_rgb + t_depth) if t is None)
                raise ValueError(f"pairing='timestamp' needs timestamp file names; got {bad}")
            pairs = associate(t_rgb, t_depth, 0.02)
        chosen = [pairs[k] for k in select_frames(len(pairs), start=start, stride=stride, max_frames=max_frames)]
        if not chosen:
            raise ValueError(f"Bonn {name}: no frame left after start={start} (it has {len(pairs)} pairs)")
        out.append(
            Sequence(
                dataset=NAME,
                name=name,
                image_paths=[rgb[i] for i, _ in chosen],
                depth_paths=[depth[j] for _, j in chosen],
                depth_scale=5000.0,
                invalid_raw=(0,),
                frame_ids=[rgb[i].stem for i, _ in chosen],
            )
        )
    return report_missing("Bonn", root, out, problems, missing)
