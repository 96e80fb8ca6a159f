"""What a dataset reader returns: one :class:`Sequence` per evaluated sequence, plus shared helpers.

A reader resolves file names, GT poses and depth decoding once (cheap: no image is decoded); the runner
loads the pixels of the frames it evaluates. Frame selection is always ``all[start::stride][:max_frames]``
(stride first, then the cap).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fvkv._validate import integer


@dataclass(eq=False)
class Sequence:
    """One sequence of a dataset, after frame selection.

    Attributes
    ----------
    dataset, name : str
        e.g. ``"7scenes"``, ``"chess/seq-03"``.
    image_paths : list[Path] [T]
    depth_paths : list[Path] [T] or None
    c2w : np.ndarray [T, 4, 4] or None
        GT camera-to-world poses, OpenCV axes, metres.
    intrinsics : np.ndarray [3, 3] or None
        Pinhole intrinsics of the original images.
    depth_scale : float
        Raw depth units per metre.
    depth_min, depth_max : float
        Valid GT depth range (others read as 0).
    invalid_raw : tuple[int, ...]
        Raw depth values meaning "no measurement".
    frame_ids : list[str] [T]
        Identifiers of the selected frames (index or timestamp), for logs.
    selection : (start, stride, max_frames) or None
        The frame selection that produced this sequence (set by :func:`fvkv.eval.datasets.load_dataset`).
    depth_intrinsics, depth_to_rgb : np.ndarray [3, 3], [4, 4] or None
        Set when the depth files are in a camera of their own (7-Scenes' raw Kinect depth): its intrinsics
        and the transform from its coordinates to the RGB camera's. The depth is then registered to the RGB
        camera on load (:func:`fvkv.eval.images.register_depth`).
    """

    dataset: str
    name: str
    image_paths: list[Path]
    depth_paths: list[Path] | None = None
    c2w: np.ndarray | None = None
    intrinsics: np.ndarray | None = None
    depth_scale: float = 1000.0
    depth_min: float = 0.0
    depth_max: float = float("inf")
    invalid_raw: tuple[int, ...] = (0,)
    frame_ids: list[str] = field(default_factory=list)
    selection: tuple | None = None
    depth_intrinsics: np.ndarray | None = None
    depth_to_rgb: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.image_paths)


@dataclass(frozen=True)
class Missing:
    """A sequence (or scene, or whole dataset) of the protocol that is not on disk, and why.

    Attributes
    ----------
    dataset : str
        e.g. ``"bonn"``.
    name : str
        The sequence (``"crowd3"``, ``"chess/seq-03"``), the scene (``"fire"``) or ``"*"`` for the dataset.
    reason : str
        The reader's message: the paths it looked for.
    """

    dataset: str
    name: str
    reason: str

    def __str__(self) -> str:
        return f"{self.dataset} {self.name}: {self.reason}"

    def as_dict(self) -> dict:
        return {"dataset": self.dataset, "name": self.name, "reason": self.reason}


def report_missing(
    title: str, root, found: list, problems: list[Missing], missing: list | None, unit: str = "sequences"
) -> list:
    """End a reader's scan: return ``found``; record ``problems`` in ``missing``, or raise if it is None.

    With ``missing=None`` (strict) any problem raises one FileNotFoundError that lists every missing
    sequence with the paths looked for, not only the first.
    """
    if missing is not None:
        missing.extend(problems)
        return found
    if problems:
        lines = "\n".join(f"  {m.name}: {m.reason}" for m in problems)
        raise FileNotFoundError(f"{title} under {root}: {len(problems)} missing ({len(found)} {unit} found):\n{lines}")
    return found


def select_frames(n: int, *, start: int = 0, stride: int = 1, max_frames: int | None = None) -> list[int]:
    """Indices ``range(n)[start::stride][:max_frames]`` (stride first, then the cap)."""
    start = integer("start", start, minimum=0)
    stride = integer("stride", stride, minimum=1)
    max_frames = integer("max_frames", max_frames, minimum=1, allow_none=True)
    return list(range(n))[start::stride][:max_frames]


def require_file(path: Path, what: str) -> Path:
    """Return ``path`` if it is a file; else raise FileNotFoundError naming it and what it should hold."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"expected {what} at {path} (file not found)")
    return Path(path)


def require_dir(path: Path, what: str) -> Path:
    """Return ``path`` if it is a directory; else raise FileNotFoundError naming it."""
    if not Path(path).is_dir():
        raise FileNotFoundError(f"expected {what} directory at {path} (not found)")
    return Path(path)


def associate(query, reference, max_diff: float = 0.02) -> list[tuple[int, int]]:
    """One-to-one timestamp association: pairs ``(i, j)`` with ``|query[i] - reference[j]| <= max_diff``.

    Candidate pairs are accepted greedily in order of increasing time difference, each timestamp used at
    most once (the rule of the TUM RGB-D benchmark tools). Returned sorted by ``i``.

    Parameters
    ----------
    query, reference : array [N], array [M]
        Timestamps in seconds; ``reference`` need not be sorted.
    max_diff : float
        Largest accepted difference in seconds.
    """
    q = np.asarray(query, dtype=np.float64)
    r = np.asarray(reference, dtype=np.float64)
    order = np.argsort(r)
    r_sorted = r[order]
    candidates = []
    for i, t in enumerate(q):
        # Only references inside [t - max_diff, t + max_diff] can pair with t.
        lo = np.searchsorted(r_sorted, t - max_diff, side="left")
        hi = np.searchsorted(r_sorted, t + max_diff, side="right")
        for k in range(lo, hi):
            candidates.append((abs(t - r_sorted[k]), i, int(order[k])))
    candidates.sort()
    used_q, used_r, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_q and j not in used_r:
            used_q.add(i)
            used_r.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def read_timestamp_list(path: Path) -> list[tuple[float, str]]:
    """Parse a TUM-style list (``timestamp filename`` per line, ``#`` comments): ``[(t, filename)]``."""
    out = []
    for lineno, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (IndexError, ValueError) as err:
            raise ValueError(f"{path}:{lineno}: expected 'timestamp filename', got {line!r}") from err
    return out
