"""Run one task over datasets: stream every sequence through a predictor, score, write the tables.

A *predictor* is any callable ``predictor(frames) -> iterator of per-frame dicts``: ``frames`` is a list
of ``Tensor[3, H, W]`` in [0, 1] (one sequence, in temporal order) and each yielded dict holds torch
tensors ``depth [1, H, W]`` (or ``[1, H, W, 1]``), ``depth_conf [1, H, W]``, ``world_points [1, H, W, 3]``
and ``pose_enc [1, 9]`` (only the keys the task needs are read). :func:`fvkv.cli._predictors.streamvggt_predictor`
builds the StreamVGGT one for ``fvkv eval``; tests pass stand-ins.

Under ``torchrun`` (``WORLD_SIZE > 1``) sequences are dealt round-robin over ranks; the results are
gathered with ``torch.distributed`` (gloo) and rank 0 writes the tables, so they are identical to a
one-rank run's. Timings and memory go to ``log.csv``, never into the tables.
"""

from __future__ import annotations

import json
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from fvkv._files import write_text
from fvkv.distributed import end_distributed, gather_objects, init_distributed, shard
from fvkv.eval import tables
from fvkv.eval.sequence import Sequence
from fvkv.eval.tables import TITLES
from fvkv.eval.tasks import EvalOptions, collect, load_inputs, score
from fvkv.options import RetentionOptions

LOG_FIELDS = (
    "dataset",
    "sequence",
    "frames",
    "rank",
    "load_s",
    "predict_s",
    "score_s",
    "predict_fps",
    "peak_gpu_mib",
    "peak_rss_mib",
)


def _peak_memory() -> tuple[float | None, float | None]:
    """Peak CUDA memory allocated since the last reset (MiB, None without CUDA) and peak RSS (MiB)."""
    import torch

    gpu = torch.cuda.max_memory_allocated() / 2**20 if torch.cuda.is_initialized() else None
    try:
        import resource

        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux
    except ImportError:  # pragma: no cover - not on Linux
        rss = None
    return gpu, rss


def evaluate_sequence(
    seq: Sequence, predictor, options: EvalOptions, *, progress: bool = True, rank: int = 0
) -> tuple[dict, dict]:
    """Load, predict and score one sequence.

    Returns
    -------
    row : dict
        ``dataset, sequence, frames`` and the task's metrics.
    log : dict
        Timings (s), prediction frame rate and peak memory (MiB); see :data:`LOG_FIELDS`.
    """
    import torch

    t0 = time.perf_counter()
    frames, gt = load_inputs(seq, options)
    t1 = time.perf_counter()
    if torch.cuda.is_initialized():
        torch.cuda.reset_peak_memory_stats()
    pred = collect(
        predictor(frames),
        options.outputs(),
        len(frames),
        desc=f"{seq.dataset}/{seq.name}",
        progress=progress,
        position=rank,
    )
    t2 = time.perf_counter()
    metrics = score(seq, options, gt, pred)
    t3 = time.perf_counter()
    gpu, rss = _peak_memory()
    row = {"dataset": seq.dataset, "sequence": seq.name, "frames": len(frames), **metrics}
    log = {
        "dataset": seq.dataset,
        "sequence": seq.name,
        "frames": len(frames),
        "rank": rank,
        "load_s": round(t1 - t0, 3),
        "predict_s": round(t2 - t1, 3),
        "score_s": round(t3 - t2, 3),
        "predict_fps": round(len(frames) / max(t2 - t1, 1e-9), 3),
        "peak_gpu_mib": None if gpu is None else round(gpu, 1),
        "peak_rss_mib": None if rss is None else round(rss, 1),
    }
    return row, log


def dataset_summary(task: str, rows: list[dict]) -> dict:
    """The dataset score of ``rows`` (mean over sequences; Bonn weighted by valid pixels)."""
    if task == "recon":
        from fvkv.eval.recon import average_recon_metrics as average
    elif task == "depth":
        from fvkv.eval.depth import average_depth_metrics as average
    else:
        from fvkv.eval.pose import average_pose_metrics as average
    return {**average(rows), "sequences": len(rows)}


def run_evaluation(
    options: EvalOptions,
    datasets: dict[str, list[Sequence]],
    predictor,
    out_dir,
    *,
    label: str = "fvkv",
    retention=None,
    progress: bool = True,
    run_info: dict | None = None,
    missing: list | None = None,
) -> dict | None:
    """Evaluate every sequence of ``datasets`` and write the tables under ``out_dir``.

    Parameters
    ----------
    options : EvalOptions
        Task and protocol variant.
    datasets : dict[str, list[Sequence]]
        Sequences per dataset name (see :func:`fvkv.eval.datasets.load_dataset`), in table order.
    predictor : callable
        ``predictor(frames) -> iterator of per-frame dicts`` (see the module docstring).
    out_dir : path
        Receives ``summary.md``, ``summary.csv``, ``sequences.md``, ``sequences.csv``, ``log.csv`` and
        ``config.json`` (rank 0 only).
    label : str
        Name of this run's row in the tables.
    retention : fvkv.RetentionOptions or None
        The run's retention, to print the paper's numbers for the same M. None: not an fvkv run (another
        predictor). The tables' and ``config.json``'s ``mid_capacity`` is M for a bounded run and empty (null)
        for an unbounded one or another predictor: there it is a label, never a capacity (``config.json``'s
        ``retention`` says which; an unbounded run is ``RetentionOptions.unbounded()``, not ``mid_capacity=None``).
    run_info : dict, optional
        Extra facts recorded in ``config.json`` (checkpoint, cache options, ...).
    missing : list of :class:`~fvkv.eval.sequence.Missing`, optional
        What the protocol asks for but the data folder lacks (a partial download): printed as a warning and
        recorded in ``summary.md`` and ``config.json`` (``missing``), so that a partial score is never
        mistaken for the dataset's.

    Returns
    -------
    dict or None
        On rank 0: ``{"datasets": {name: summary}, "sequences": [rows], "log": [rows]}``; None elsewhere.
    """
    if retention is not None and not isinstance(retention, RetentionOptions):
        raise TypeError(f"retention must be a RetentionOptions or None, got {type(retention).__name__}")
    mid_capacity = None if retention is None or retention.is_unbounded else retention.mid_capacity
    rank, world, created = init_distributed()
    try:
        jobs = [(name, seq) for name, seqs in datasets.items() for seq in seqs]
        if not jobs:
            raise ValueError("datasets holds no sequence to evaluate")
        # Describe the frame selection the sequences were actually read with.
        variants = {
            name: options.describe(name, next((s.selection for s in seqs if s.selection), None))
            for name, seqs in datasets.items()
        }
        notes = {name: options.notes(name) for name in datasets}
        missing = list(missing or [])
        if rank == 0:
            for name, line in variants.items():
                print(f"[fvkv eval {options.task}] protocol variant: {line}", flush=True)
                for note in notes[name]:
                    print(f"[fvkv eval {options.task}] note ({name}): {note}", flush=True)
            for item in missing:
                print(
                    f"[fvkv eval {options.task}] warning: not evaluated (missing): {item}", file=sys.stderr, flush=True
                )
            print(
                f"[fvkv eval {options.task}] {len(jobs)} sequences over {world} rank(s); predictor: {label}", flush=True
            )
        results, error = [], None
        for index in shard(len(jobs), rank, world):
            name, seq = jobs[index]
            try:
                row, log = evaluate_sequence(seq, predictor, options, progress=progress, rank=rank)
            except Exception as err:
                if world == 1:
                    raise
                error = f"rank {rank}, {name}/{seq.name}: {err!r}\n{traceback.format_exc()}"
                break
            print(
                f"[fvkv eval {options.task}] rank {rank} {name}/{seq.name}: {log['frames']} frames, "
                f"load {log['load_s']} s, predict {log['predict_s']} s ({log['predict_fps']} fps), "
                f"score {log['score_s']} s, peak GPU {log['peak_gpu_mib']} MiB, peak RSS {log['peak_rss_mib']} MiB",
                flush=True,
            )
            results.append((index, row, log))
        gathered = gather_objects((results, error), world)
        errors = [err for _, err in gathered if err is not None]
        if errors:
            raise RuntimeError("evaluation failed on " + "\n".join(errors))
        if rank != 0:
            return None
        done = sorted((item for part, _ in gathered for item in part), key=lambda item: item[0])
        rows = [row for _, row, _ in done]
        logs = [log for _, _, log in done]
        summaries = {
            name: dataset_summary(options.task, [r for r in rows if r["dataset"] == name])
            for name in datasets
            if any(r["dataset"] == name for r in rows)
        }
        info = {
            "task": options.task,
            "label": label,
            "mid_capacity": mid_capacity,
            "world_size": world,
            "options": options.as_dict(),
            "variants": variants,
            "protocol_notes": notes,
            "missing": [m.as_dict() for m in missing],
            "complete": not missing,
            "environment": _environment(),
            **(run_info or {}),
        }
        write_outputs(Path(out_dir), options.task, list(summaries), rows, logs, summaries, info)
        return {"datasets": summaries, "sequences": rows, "log": logs}
    finally:
        end_distributed(created)


def write_outputs(
    out_dir: Path,
    task: str,
    names: list[str],
    rows: list[dict],
    logs: list[dict],
    summaries: dict[str, dict],
    info: dict,
) -> None:
    """Write the summary/sequence tables (CSV + markdown), the time/memory log and the run config."""
    out_dir.mkdir(parents=True, exist_ok=True)
    label, mid = info["label"], info["mid_capacity"]
    summary_md = tables.summary_markdown(names, summaries, label, mid)
    variant_lines = "\n".join(f"- {info['variants'][name]}" for name in names)
    notes = info.get("protocol_notes", {})
    note_lines = "\n".join(f"- {TITLES[name]}: {note}" for name in names for note in notes.get(name, []))
    text = f"# fvkv eval {task}\n\nProtocol variant:\n{variant_lines}\n\n"
    if note_lines:
        text += f"Where the public evaluation codes differ, this run follows:\n{note_lines}\n\n"
    missing = info.get("missing", [])
    if missing:
        lines = "\n".join(f"- {m['dataset']} {m['name']}: {m['reason']}" for m in missing)
        text += (
            f"**Incomplete data: {len(missing)} dataset(s)/sequence(s) of the protocol were not found and not "
            f"evaluated; the scores below are over what was found.**\n{lines}\n\n"
        )
    write_text(out_dir / "summary.md", text + summary_md)
    summary_rows = []
    for name in names:
        ref = tables.paper_numbers(name, mid) or {}
        for key, _ in tables.COLUMNS[name]:
            summary_rows.append(
                [name, key, summaries[name][key], ref.get(key), mid, label, summaries[name]["sequences"]]
            )
    tables.write_csv(
        out_dir / "summary.csv",
        ["dataset", "metric", "value", "paper", "mid_capacity", "label", "sequences"],
        summary_rows,
    )
    md_parts, csv_rows, csv_header = [], [], None
    for name in names:
        header, body = tables.sequence_rows(name, [r for r in rows if r["dataset"] == name])
        mean_row = ["mean", sum(r[1] for r in body), *[summaries[name].get(k) for k, _ in tables.COLUMNS[name]]]
        mean_row += [summaries[name].get(k) for k in header[len(mean_row) :]]
        md_parts.append(f"## {tables.TITLES[name]}\n\n" + tables.markdown_table(header, [*body, mean_row]))
        csv_header = ["dataset", "sequence", "frames", *[k for k, _ in tables.COLUMNS[name]]]
        csv_header += [k for k in ("valid_pixels", "scale") if name == "bonn"]
        csv_rows += [[name, *row] for row in body]
    write_text(out_dir / "sequences.md", "\n".join(md_parts))
    tables.write_csv(out_dir / "sequences.csv", csv_header, csv_rows)
    tables.write_csv(out_dir / "log.csv", list(LOG_FIELDS), [[log.get(k) for k in LOG_FIELDS] for log in logs])
    write_text(out_dir / "config.json", json.dumps(info, indent=2, default=_json_default) + "\n")
    print(summary_md, flush=True)
    if missing:
        print(
            f"[fvkv eval {task}] warning: incomplete data, {len(missing)} missing (listed in summary.md and "
            "config.json); the scores are over what was found",
            file=sys.stderr,
            flush=True,
        )
    print(
        f"[fvkv eval {task}] wrote {out_dir}/summary.md, summary.csv, sequences.md, sequences.csv, log.csv, "
        "config.json",
        flush=True,
    )


def _environment() -> dict:
    """Versions, date and accelerator of this run, recorded in ``config.json``."""
    import datetime
    import platform

    import torch

    import fvkv

    env = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "fvkv": fvkv.__version__,
        "numpy": np.__version__,
        "gpu": torch.cuda.get_device_name() if torch.cuda.is_initialized() else None,
    }
    for name in ("open3d", "cv2"):
        module = sys.modules.get(name)
        env[name] = getattr(module, "__version__", None)
    return env


def _json_default(value):
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    return str(value)
