"""A drift run's files: :func:`write_drift_outputs` (CSV, JSON, text, PNGs), :func:`read_drift_outputs` and
:func:`replot_drift`.

A run's CSVs and JSON hold its whole result, so the text and the plots can be made again from them elsewhere
(``fvkv drift --replot DIR``), e.g. for a run cut off before its plots on the machine that measured it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from fvkv._files import open_atomic, write_json, write_text
from fvkv.diagnostics.drift import ATTENTION_FIELDS, OUTPUT_FIELDS, PLOT_FLOOR, DriftResult
from fvkv.options import RetentionOptions


def write_drift_outputs(result: DriftResult, out: Path, *, plot: bool = True) -> list[Path]:
    """Write ``drift_attention.csv``, ``drift_outputs.csv`` (free runs), ``drift_summary.json``/``.txt`` and PNGs.

    PNGs: ``drift_attention.png`` (teacher-forced and, with free runs, free-running error over frames),
    ``drift_layers.png`` (the last frame's error per layer) and, with free runs, ``drift_outputs.png``
    (depth, point map, ATE, RPE over frames). Returns the paths written.
    """
    import csv

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    def fmt(v):
        return f"{v:.6g}" if isinstance(v, float) else v

    written = [out / "drift_attention.csv"]
    with open_atomic(written[0], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(ATTENTION_FIELDS))
        writer.writeheader()
        writer.writerows({k: fmt(v) for k, v in r.items()} for r in result.attention_rows)
    if result.output_rows:
        written.append(out / "drift_outputs.csv")
        with open_atomic(written[-1], "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(OUTPUT_FIELDS))
            writer.writeheader()
            writer.writerows({k: fmt(v) for k, v in r.items()} for r in result.output_rows)
    summary = result.summary()
    summary["retention"] = {name: options.to_dict() for name, options in result.variants.items()}
    written.append(out / "drift_summary.json")
    write_json(written[-1], summary, indent=2, allow_nan=False)
    return written + _write_text_and_plots(result, out, plot=plot)


def _write_text_and_plots(result: DriftResult, out: Path, *, plot: bool = True) -> list[Path]:
    text = out / "drift_summary.txt"
    write_text(text, result.summary_text() + "\n")
    return [text, *(_plot(result, out) if plot else ())]


def replot_drift(folder: Path) -> tuple[DriftResult, list[Path]]:
    """Write ``drift_summary.txt`` and the PNGs of the drift run in ``folder`` again, from its CSVs and JSON.

    For a run whose plots were not made where it ran (cut off at a time limit, or ``--no-plot``). Returns the
    result read back and the paths written; raises as :func:`read_drift_outputs`.
    """
    result = read_drift_outputs(folder)
    return result, _write_text_and_plots(result, Path(folder))


def read_drift_outputs(folder: Path) -> DriftResult:
    """The :class:`DriftResult` that :func:`write_drift_outputs` wrote to ``folder`` (its CSVs and JSON).

    For plotting a run again elsewhere, e.g. one whose plots were cut off on the machine that measured it.
    Raises ``FileNotFoundError`` naming the missing file, ``ValueError`` naming a file that is not a drift run's.
    """
    import csv

    folder = Path(folder)
    paths = {name: folder / name for name in ("drift_summary.json", "drift_attention.csv")}
    for path in paths.values():
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: not the folder of a drift run")
    summary = json.loads(paths["drift_summary.json"].read_text())
    try:
        variants = {name: RetentionOptions(**fields) for name, fields in summary["retention"].items()}
        result = DriftResult(
            source=summary["source"],
            frames=int(summary["frames"]),
            num_layers=int(summary["global_layers"]),
            queries=int(summary["queries_per_frame"]),
            budget_frames=int(summary["budget_frames_per_layer"]),
            variants=variants,
            notes=list(summary["notes"]),
            device=summary["device"],
        )
    except (KeyError, TypeError) as err:
        raise ValueError(f"{paths['drift_summary.json']} is not a drift summary: {err!r}") from None
    ints = {"frame", "anchors", "layer"}
    strings = {"variant", "policy"}

    def rows(path: Path, fields: tuple[str, ...]) -> list[dict]:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            if tuple(reader.fieldnames or ()) != fields:
                raise ValueError(f"{path} has columns {reader.fieldnames}, expected {list(fields)}")
            return [{k: v if k in strings else int(v) if k in ints else float(v) for k, v in r.items()} for r in reader]

    result.attention_rows = rows(paths["drift_attention.csv"], ATTENTION_FIELDS)
    outputs = folder / "drift_outputs.csv"
    if outputs.is_file():
        result.output_rows = rows(outputs, OUTPUT_FIELDS)
    return result


def _styles(result: DriftResult) -> dict[str, tuple[str, str]]:
    """A policy and its ``+anchors`` variant share a colour (solid / dashed)."""
    colors: dict[str, str] = {}
    styles = {}
    for name, options in result.variants.items():
        color = colors.setdefault(options.policy, f"C{len(colors)}")
        styles[name] = (color, "--" if options.num_anchors else "-")
    return styles


def _plot(result: DriftResult, out: Path) -> list[Path]:
    from fvkv.plots import plot_drift

    styles = _styles(result)
    names = list(result.variants)
    tail = (
        f"{result.source} on {result.device}; budget {result.budget_frames} frames per layer; log scale, values below "
        f"{PLOT_FLOOR:g} (fp32 rounding, before the first eviction) not drawn"
    )
    panels = [
        (
            "teacher-forced: each cache fed the unbounded run's K/V and queries",
            "relative error, mean over layers",
            {n: result.per_frame(n, "teacher_forced") for n in names},
        )
    ]
    if result.free_running:
        panels.append(
            (
                "free-running: each variant's own stream",
                "relative error, mean over layers",
                {
                    n: result.per_frame(n, "free_running")
                    for n in names
                    if not all(math.isnan(v) for v in result.per_frame(n, "free_running")[1])
                },
            )
        )
    paths = [out / "drift_attention.png"]
    plot_drift(
        paths[0],
        panels,
        styles=styles,
        floor=PLOT_FLOOR,
        suptitle=f"attention drift ||o - o_full|| / ||o_full|| from the unbounded model ({tail})",
    )
    last = result.frames - 1
    layer_series = {n: (list(range(result.num_layers)), result.per_layer(n, "teacher_forced", last)) for n in names}
    paths.append(out / "drift_layers.png")
    plot_drift(
        paths[1],
        [
            (
                f"teacher-forced error per global layer at the last frame ({last})",
                "relative error",
                layer_series,
                "global layer",
            )
        ],
        styles=styles,
        floor=PLOT_FLOOR,
        suptitle=tail,
    )
    if result.output_rows:
        fr = sorted({r["variant"] for r in result.output_rows}, key=names.index)
        labels = {
            "depth_rel": ("depth (AbsRel after median scaling)", "AbsRel"),
            "points_rel": ("point map: mean |p - p_ref| / mean |p_ref|", "relative error"),
            "ate": ("ATE over the frames so far (Sim(3)-aligned)", "ATE (reference's units)"),
            "rpe_trans": ("RPE translation over the frames so far", "RPE (reference's units)"),
            "rpe_rot": ("RPE rotation over the frames so far", "degrees"),
        }
        paths.append(out / "drift_outputs.png")
        plot_drift(
            paths[-1],
            [(title, ylabel, {n: result.per_frame(n, m) for n in fr}) for m, (title, ylabel) in labels.items()],
            styles=styles,
            floor=PLOT_FLOOR,
            suptitle=f"free-running outputs against the unbounded model's ({tail})",
        )
    return paths
