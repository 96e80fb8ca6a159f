"""Bonn RGB-D Dynamic reader (video depth).

Layout: ``ROOT/rgbd_bonn_<name>/rgb/<timestamp>.png`` and ``.../depth/<timestamp>.png`` (16-bit,
/5000 -> metres, 0 = invalid); the folder may also be called ``ROOT/<name>``. Sequences balloon2,
crowd2, crowd3, person_tracking2, synchronous; frames ``[30::1][:500]``.

RGB and depth run at slightly different rates. ``pairing="index"`` pairs the sorted lists by position,
as the common preparations (and so the published numbers) do; ``pairing="timestamp"`` associates them
by timestamp (max 0.02 s) instead.
"""

from __future__ import annotations

from pathlib import Path

from fvkv.eval._util import choice
from fvkv.eval.sequence import Sequence, associate, require_dir, select_frames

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


def sequence_dir(root: Path, name: str) -> Path:
    """``root/rgbd_bonn_<name>`` or ``root/<name>``; FileNotFoundError names both."""
    for candidate in (root / f"rgbd_bonn_{name}", root / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"expected Bonn sequence directory {root / f'rgbd_bonn_{name}'} (or {root / name})")


def list_sequences(root, *, sequences=SEQUENCES, pairing: str = "index", start: int = 30, stride: int = 1,
                   max_frames: int | None = 500) -> list[Sequence]:
    """The Bonn sequences under ``root`` with paired RGB and depth, frames ``[start::stride][:max_frames]``.

    Returns
    -------
    list[Sequence]
        ``depth_scale = 5000``; no poses or intrinsics (the depth task needs neither).
    """
    choice("pairing", pairing, PAIRINGS)
    root = require_dir(Path(root), "Bonn")
    out = []
    for name in sequences:
        seq_dir = sequence_dir(root, name)
        rgb = _sorted_pngs(require_dir(seq_dir / "rgb", f"Bonn {name} rgb"))
        depth = _sorted_pngs(require_dir(seq_dir / "depth", f"Bonn {name} depth"))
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
        out.append(Sequence(
            dataset=NAME, name=name, image_paths=[rgb[i] for i, _ in chosen],
            depth_paths=[depth[j] for _, j in chosen], depth_scale=5000.0, invalid_raw=(0,),
            frame_ids=[rgb[i].stem for i, _ in chosen]))
    return out
