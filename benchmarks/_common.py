"""Helpers shared by the benchmark scripts: the machine's tags (GPU, versions, date) and CSV output.

Every results row carries ``gpu``, ``torch``, ``triton``, ``cuda`` and ``date`` so that numbers from
different cards or versions are never mixed up. Every results file is named ``<what>_<card>_<date><suffix>``
(:func:`results_path`), the card being :func:`card_slug` of ``torch.cuda.get_device_name()``:
``nvidia-h200``, ``nvidia-h100-80gb-hbm3``, ``cpu``. The shell scripts get the same name from
``python3 benchmarks/_common.py tag`` (``<card>_<date>``). Importing this module touches neither CUDA nor triton.
"""

from __future__ import annotations

import csv
import datetime
import importlib.metadata
import os
import platform
import re
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path

import torch

from fvkv.cli.options import add_retention_arguments, retention_from_args
from fvkv.options import RetentionOptions

RESULTS_DIR = Path(__file__).resolve().parent / "results"
#: The README's retention (``mid_capacity=16, num_anchors=4``): what the user-facing benchmarks run by default.
README_RETENTION = RetentionOptions(num_anchors=4)


def add_retention_flags(parser, which, defaults: RetentionOptions = README_RETENTION, **kwargs):
    """The retention flags ``which`` (keys as in :func:`fvkv.cli.options.add_retention_arguments`) on ``parser``.

    Their spelling, bounds and help are fvkv's own (one flag per knob, one meaning in every command); their
    defaults are the configuration the benchmark measures (``defaults``), shown in ``--help``.
    """
    return add_retention_arguments(parser, which=which, defaults=defaults, show_defaults=True, **kwargs)


def retention_of(args) -> RetentionOptions:
    """The retention that flags added by :func:`add_retention_flags` name (a one-line error if they contradict)."""
    return retention_from_args(args, command=Path(sys.argv[0]).stem)


def gpu_name(device: int | None = None) -> str:
    """Name of the CUDA device (``"cpu"`` without CUDA), e.g. ``"NVIDIA H100 80GB HBM3"``."""
    if not torch.cuda.is_available():
        return "cpu"
    return torch.cuda.get_device_name(device)


def package_version(name: str) -> str:
    """Installed version of a distribution, or ``"absent"``."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "absent"


def environment(device: int | None = None) -> dict[str, str]:
    """Tags for results rows: gpu, torch, triton, cuda, python and date (ISO, local)."""
    return {
        "gpu": gpu_name(device),
        "torch": torch.__version__,
        "triton": package_version("triton"),
        "cuda": torch.version.cuda or "none",
        "python": platform.python_version(),
        "date": datetime.date.today().isoformat(),
    }


def slug(text: str) -> str:
    """A file-name-safe form of ``text``: ``"NVIDIA H100 80GB HBM3"`` -> ``"nvidia-h100-80gb-hbm3"``."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "unknown"


def card_slug(gpu: str) -> str:
    """The card's part of a results file name: its ``torch.cuda.get_device_name`` name, slugified.

    ``"NVIDIA H200"`` -> ``"nvidia-h200"``, ``"NVIDIA H100 80GB HBM3"`` -> ``"nvidia-h100-80gb-hbm3"``; ``"cpu"``
    (what :func:`gpu_name` says without CUDA) stays ``"cpu"``. The full name, not a short one (``h100``): two
    cards of one family (80 GB HBM3, 94 GB NVL) must not share a name.
    """
    return slug(gpu)


def results_tag(env: Mapping[str, str]) -> str:
    """``<card>_<date>``: what every results file name carries after its prefix (see :func:`results_path`)."""
    return f"{card_slug(env['gpu'])}_{env['date']}"


def results_path(prefix: str, env: Mapping[str, str], suffix: str = ".csv", directory: Path | None = None) -> Path:
    """``<directory>/<prefix>_<card>_<date><suffix>``, e.g. ``results/kernels_nvidia-h100-80gb-hbm3_2026-01-31.csv``."""
    directory = RESULTS_DIR if directory is None else Path(directory)
    return directory / f"{prefix}_{results_tag(env)}{suffix}"


def write_csv(path: Path, rows: Iterable[Mapping[str, object]]) -> Path:
    """Write ``rows`` (dicts; the header is the union of their keys in first-seen order) to ``path``."""
    rows = list(rows)
    header: list[str] = []
    for row in rows:
        header += [key for key in row if key not in header]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=header)
        writer.writeheader()
        writer.writerows(rows)
    return path


def streamvggt_on_path() -> None:
    """Put StreamVGGT's public ``src/`` on ``sys.path``: ``STREAMVGGT_SRC``, default ``.third_party/src``."""
    src = os.environ.get("STREAMVGGT_SRC", str(Path(__file__).resolve().parents[1] / ".third_party" / "src"))
    sys.path.insert(0, src)


def sync(device: torch.device) -> None:
    """Wait for ``device``'s queued work (a no-op off CUDA): what a wall-clock reading needs first."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def gib(nbytes: int | None) -> float | None:
    """Bytes in GiB, rounded to 4 decimals (None stays None)."""
    return None if nbytes is None else round(nbytes / 2**30, 4)


def dynamo_stats() -> dict[str, int]:
    """Graphs dynamo has compiled and graph breaks it has met in this process so far (zeros without its counters).

    Process-wide totals: a caller that compiles after others (a test, several modes in one process) reports the
    difference of two readings.
    """
    try:
        from torch._dynamo.utils import counters

        return {
            "graphs": int(counters["stats"]["unique_graphs"]),
            "graph_breaks": int(sum(counters["graph_break"].values())),
        }
    except (ImportError, KeyError, TypeError):
        return {"graphs": 0, "graph_breaks": 0}


def add_pool_kernel_flag(parser) -> None:
    """``--auto-pool-kernel``: measure ``attention="auto"`` as it runs once the pool kernel is its default."""
    parser.add_argument(
        "--auto-pool-kernel",
        action="store_true",
        help="run attention='auto' as if fvkv.integrations.streamvggt.patch.AUTO_USES_POOL_KERNEL were True "
        "(the pool kernel where auto_prefers_pool_kernel says, cuDNN's SDPA elsewhere)",
    )


def apply_pool_kernel_flag(args) -> dict:
    """Set the adapter's auto rule from ``args.auto_pool_kernel``; returns the results' ``auto_pool_kernel`` tag."""
    from fvkv.integrations.streamvggt import patch as streamvggt_patch

    if args.auto_pool_kernel:
        streamvggt_patch.AUTO_USES_POOL_KERNEL = True
    return {"auto_pool_kernel": streamvggt_patch.AUTO_USES_POOL_KERNEL}


def add_compile_heads_flag(parser) -> None:
    """``--compile-heads``: measure the frame step with its DPT heads compiled too."""
    parser.add_argument(
        "--compile-heads",
        action="store_true",
        help="compile the DPT heads too, as if fvkv.integrations.streamvggt.step.COMPILE_HEADS were True",
    )


def apply_compile_heads_flag(args) -> dict:
    """Set the step's ``COMPILE_HEADS`` from ``args.compile_heads``; returns the results' ``compile_heads`` tag."""
    from fvkv.integrations.streamvggt import step as streamvggt_step

    if args.compile_heads:
        streamvggt_step.COMPILE_HEADS = True
    return {"compile_heads": streamvggt_step.COMPILE_HEADS}


if __name__ == "__main__":  # ``python3 benchmarks/_common.py tag``: the shell scripts' part of a results name
    if sys.argv[1:] != ["tag"]:
        sys.exit("usage: python3 benchmarks/_common.py tag")
    print(results_tag(environment()))
