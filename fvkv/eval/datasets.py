"""Which datasets each task evaluates, where they sit under ``--data ROOT``, and their protocol defaults.

``ROOT`` holds one folder per dataset (``ROOT/7scenes``, ``ROOT/neural_rgbd``, ``ROOT/bonn``,
``ROOT/tum``; a few common spellings are accepted, see :data:`DATASETS`); when one dataset is requested,
``ROOT`` may also be that dataset's own folder.

Partial downloads: :func:`resolve_roots` and :func:`load_dataset` take ``missing``, a list that collects
every dataset, scene or sequence of the protocol that is not on disk (:class:`~fvkv.eval.sequence.Missing`)
so that a run can evaluate what is there and say what is not; without it they raise, listing them all.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path

from fvkv.eval.sequence import Missing, Sequence


@dataclass(frozen=True)
class DatasetInfo:
    """A dataset of the protocol: its reader module, folder names and frame selection defaults."""

    name: str
    title: str
    task: str
    module: str
    folders: tuple[str, ...]
    start: int
    stride: int
    max_frames: int
    # Keyword of the reader's list_sequences that restricts which scenes/sequences are read.
    select_kw: str


DATASETS = {
    "7scenes": DatasetInfo(
        "7scenes",
        "7-Scenes",
        "recon",
        "fvkv.eval.sevenscenes",
        ("7scenes", "7-scenes", "7Scenes", "seven_scenes"),
        0,
        2,
        1000,
        "scenes",
    ),
    "nrgbd": DatasetInfo(
        "nrgbd",
        "NRGBD",
        "recon",
        "fvkv.eval.nrgbd",
        ("neural_rgbd", "nrgbd", "NRGBD", "neural_rgbd_data"),
        0,
        2,
        1000,
        "scenes",
    ),
    "bonn": DatasetInfo(
        "bonn", "Bonn", "depth", "fvkv.eval.bonn", ("bonn", "rgbd_bonn_dataset", "Bonn"), 30, 1, 500, "sequences"
    ),
    "tum": DatasetInfo(
        "tum", "TUM-dynamics", "pose", "fvkv.eval.tum", ("tum", "tum_dynamics", "TUM"), 0, 1, 300, "sequences"
    ),
}
TASKS = {"recon": ("7scenes", "nrgbd"), "depth": ("bonn",), "pose": ("tum",)}


def find_root(root, name: str, *, allow_self: bool) -> Path | None:
    """The folder of dataset ``name`` under ``root`` (``root`` itself if ``allow_self``), or None."""
    root = Path(root)
    for folder in DATASETS[name].folders:
        if (root / folder).is_dir():
            return root / folder
    return root if allow_self and root.is_dir() else None


def folder_candidates(root, name: str) -> list[Path]:
    """The folders under ``root`` that may hold dataset ``name``, in search order."""
    return [Path(root) / folder for folder in DATASETS[name].folders]


def resolve_roots(root, task: str, datasets=None, *, missing: list | None = None) -> dict[str, Path]:
    """Map each dataset of ``task`` to its folder under ``root``.

    Parameters
    ----------
    root : path given as ``--data``
    task : {"recon", "depth", "pose"}
    datasets : iterable of str, optional
        Restrict to these (each must be present); default: every dataset of the task that is present (at
        least one must be).
    missing : list, optional
        With the default ``datasets``, each absent dataset is appended as a
        :class:`~fvkv.eval.sequence.Missing` (name ``"*"``) naming the folders looked for.

    Raises
    ------
    FileNotFoundError
        Naming the folders that were looked for.
    """
    if task not in TASKS:
        raise ValueError(f"task must be one of {', '.join(TASKS)}; got {task!r}")
    wanted = list(TASKS[task] if datasets is None else datasets)
    for name in wanted:
        if name not in TASKS[task]:
            raise ValueError(f"dataset {name!r} is not evaluated by task {task!r} (choose from {TASKS[task]})")
    root = Path(root)
    if not root.is_dir():
        what = "a file, not a folder" if root.exists() else "not found"
        raise FileNotFoundError(f"expected the data directory {root} ({what})")
    single = len(wanted) == 1
    found = {name: find_root(root, name, allow_self=single) for name in wanted}
    absent = [name for name, path in found.items() if path is None]

    def looked(name: str) -> str:
        return "expected a folder " + " or ".join(map(str, folder_candidates(root, name))) + " (not found)"

    if datasets is None and len(absent) < len(wanted):
        if missing is not None:
            missing.extend(Missing(name, "*", looked(name)) for name in absent)
        return {name: path for name, path in found.items() if path is not None}
    if absent:
        lines = "\n".join(f"  {name}: {looked(name)}" for name in absent)
        what = f"no dataset of task {task!r} found" if len(absent) == len(wanted) else "missing dataset folders"
        raise FileNotFoundError(f"{what} under {root}:\n{lines}")
    return found


def load_dataset(
    name: str,
    root,
    *,
    sequences=None,
    start: int | None = None,
    stride: int | None = None,
    max_frames: int | None = None,
    missing: list | None = None,
    **reader_options,
) -> list[Sequence]:
    """Read the sequences of dataset ``name`` with the protocol's frame selection unless overridden.

    Parameters
    ----------
    name : a key of :data:`DATASETS`
    root : the dataset's folder
    sequences : iterable of str, optional
        Sequence names (``chess/seq-03``) or scene names (``chess``) to keep; default: all of the protocol.
    start, stride, max_frames : int, optional
        Override the protocol defaults (``all[start::stride][:max_frames]``).
    missing : list, optional
        Partial downloads: ``None`` raises one FileNotFoundError listing every missing sequence; a list
        collects them (:class:`~fvkv.eval.sequence.Missing`) and the sequences present are returned
        (possibly none).
    **reader_options
        Passed to the reader (``depth_source`` for 7-Scenes, ``nan_poses`` for NRGBD, ``pairing`` for Bonn,
        ``max_diff`` for TUM).
    """
    if name not in DATASETS:
        raise ValueError(f"dataset must be one of {', '.join(DATASETS)}; got {name!r}")
    info = DATASETS[name]
    reader = importlib.import_module(info.module)
    kwargs = dict(reader_options)
    kwargs["start"] = info.start if start is None else start
    kwargs["stride"] = info.stride if stride is None else stride
    kwargs["max_frames"] = info.max_frames if max_frames is None else max_frames
    if sequences is not None:
        wanted = list(sequences)
        # Read only the scenes asked for, then keep the exact sequences.
        kwargs[info.select_kw] = list(dict.fromkeys(s.split("/")[0] for s in wanted))
        local: list[Missing] = []
        seqs = reader.list_sequences(root, missing=local, **kwargs)
        keep = [s for s in seqs if s.name in wanted or s.name.split("/")[0] in wanted]
        gone = [m for m in local if m.name in wanted or m.name.split("/")[0] in wanted]
        if gone and missing is None:
            lines = "\n".join(f"  {m.name}: {m.reason}" for m in gone)
            raise FileNotFoundError(
                f"{info.title} under {root}: {len(gone)} of the sequences asked for missing:\n{lines}"
            )
        if missing is not None:
            missing.extend(gone)
        if not keep and not gone:
            raise ValueError(f"no {info.title} sequence matches {wanted}")
        seqs = keep
    else:
        seqs = reader.list_sequences(root, missing=missing, **kwargs)
    for seq in seqs:
        seq.selection = (kwargs["start"], kwargs["stride"], kwargs["max_frames"])
    return seqs
