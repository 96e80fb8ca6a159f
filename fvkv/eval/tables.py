"""Result tables in the paper's layout (CSV + markdown), with the FrameVGGT paper's numbers beside."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from fvkv._files import open_atomic

# Columns of each dataset's table: (metric key, header). Arrows: lower / higher is better.
COLUMNS = {
    "7scenes": (
        ("acc", "Acc↓"),
        ("acc_med", "Acc med↓"),
        ("comp", "Comp↓"),
        ("comp_med", "Comp med↓"),
        ("nc", "NC↑"),
        ("nc_med", "NC med↑"),
    ),
    "bonn": (("abs_rel", "Abs Rel↓"), ("delta_1_25", "δ<1.25↑")),
    "tum": (("ate", "ATE↓"), ("rpe_trans", "RPE trans↓"), ("rpe_rot", "RPE rot (deg)↓")),
}
COLUMNS["nrgbd"] = COLUMNS["7scenes"]
TITLES = {"7scenes": "7-Scenes", "nrgbd": "NRGBD", "bonn": "Bonn", "tum": "TUM-dynamics"}

# The FrameVGGT paper's tables, by mid-term capacity M (see docs/eval.md). It reports no medians.
PAPER = {
    "7scenes": {
        12: {"acc": 0.035, "comp": 0.020, "nc": 0.562},
        16: {"acc": 0.033, "comp": 0.019, "nc": 0.564},
        24: {"acc": 0.028, "comp": 0.019, "nc": 0.564},
    },
    "nrgbd": {
        12: {"acc": 0.054, "comp": 0.031, "nc": 0.656},
        16: {"acc": 0.053, "comp": 0.030, "nc": 0.663},
        24: {"acc": 0.054, "comp": 0.030, "nc": 0.670},
    },
    "bonn": {
        12: {"abs_rel": 0.0526, "delta_1_25": 0.9793},
        16: {"abs_rel": 0.0525, "delta_1_25": 0.9801},
        24: {"abs_rel": 0.0512, "delta_1_25": 0.9799},
    },
    "tum": {
        12: {"ate": 0.0387, "rpe_trans": 0.0140, "rpe_rot": 0.346},
        16: {"ate": 0.0386, "rpe_trans": 0.0137, "rpe_rot": 0.342},
        24: {"ate": 0.0385, "rpe_trans": 0.0133, "rpe_rot": 0.336},
    },
}


def paper_numbers(dataset: str, mid_capacity) -> dict | None:
    """The paper's scores of ``dataset`` for capacity ``mid_capacity``, or None when it reports none."""
    return PAPER.get(dataset, {}).get(mid_capacity)


def fmt(value) -> str:
    """Numbers with 4 decimals, missing values as an en dash."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.4f}"
    return str(value)


def markdown_table(header: list[str], rows: list[list]) -> str:
    """A GitHub markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def summary_markdown(datasets: list[str], summaries: dict[str, dict], label: str, mid_capacity) -> str:
    """One row for this run and one for the paper, datasets side by side (the paper's layout)."""
    header, ours, paper = ["Method"], [label], [f"FrameVGGT paper (M={mid_capacity})"]
    have_paper = False
    for name in datasets:
        ref = paper_numbers(name, mid_capacity) or {}
        have_paper |= bool(ref)
        for key, title in COLUMNS[name]:
            header.append(f"{TITLES[name]} {title}")
            ours.append(summaries[name].get(key))
            paper.append(ref.get(key))
    rows = [ours, paper] if have_paper else [ours]
    text = markdown_table(header, rows)
    if not have_paper:
        why = "an unbounded run" if mid_capacity is None else f"M={mid_capacity}"
        text += f"\nThe FrameVGGT paper reports no numbers for {why} (it reports M = 12, 16, 24).\n"
    return text


def sequence_rows(dataset: str, rows: list[dict]) -> tuple[list[str], list[list]]:
    """Header and rows of a per-sequence table: sequence, frames, then the dataset's metrics."""
    keys = [key for key, _ in COLUMNS[dataset]]
    extra = ["valid_pixels", "scale"] if dataset == "bonn" else []
    header = ["sequence", "frames", *[t for _, t in COLUMNS[dataset]], *extra]
    body = [[row["sequence"], row["frames"], *[row.get(k) for k in keys], *[row.get(k) for k in extra]] for row in rows]
    return header, body


def write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    """Write ``rows`` under ``header``; floats keep full precision."""
    with open_atomic(path, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(header)
        writer.writerows(rows)
