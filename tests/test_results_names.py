"""Results files follow one naming scheme: ``<what>_<card>_<date><suffix>``, the card as torch names it, slugified."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import card_slug, results_path, results_tag  # noqa: E402

#: The cards that have run the benchmarks, by the name torch.cuda.get_device_name gives.
SEEN_CARDS = ("NVIDIA H200", "NVIDIA H100 80GB HBM3")


def test_card_slug_is_the_device_name_slugified():
    assert [card_slug(name) for name in SEEN_CARDS] == ["nvidia-h200", "nvidia-h100-80gb-hbm3"]
    assert card_slug("cpu") == "cpu"
    env = {"gpu": "NVIDIA H100 80GB HBM3", "date": "2026-12-13"}
    assert results_tag(env) == "nvidia-h100-80gb-hbm3_2026-12-13"
    assert results_path("kernels", env, directory=Path("out")) == Path(
        "out/kernels_nvidia-h100-80gb-hbm3_2026-12-13.csv"
    )


def test_every_results_file_names_its_card_one_way():
    """No file or folder under benchmarks/results names a card by a short name (``h100``, ``h200``)."""
    results = ROOT / "benchmarks" / "results"
    tracked = [p.relative_to(ROOT).as_posix() for p in results.rglob("*")]
    assert tracked, "no results files"
    known = {card_slug(name) for name in SEEN_CARDS} | {"cpu"}
    short = re.compile(r"(?<![\w-])h\d{3}(?![\w-])|_h\d{3}[_.]")
    assert not [p for p in tracked if short.search(p)]
    for path in tracked:
        for part in Path(path).parts[2:]:
            dated = re.fullmatch(r"[\w-]+?_([a-z0-9-]+)_\d{4}-\d{2}-\d{2}(?:_[\w]+)?(?:\.[\w.]+)?", part)
            if dated and dated.group(1).startswith(("nvidia", "cpu")):
                assert dated.group(1) in known, path


def test_run_gpu_names_its_logs_by_the_same_tag():
    text = (ROOT / "benchmarks" / "run_gpu.sh").read_text()
    assert 'tag="$(python3 benchmarks/_common.py tag)"' in text
    logs = re.findall(r'"\$out/([\w${}]+)\.(?:log|jsonl|err)"', text)
    assert logs and all(name.endswith("_$tag") for name in logs), logs
    done = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "_common.py"), "tag"], capture_output=True, text=True
    )
    assert done.returncode == 0 and re.fullmatch(r"[a-z0-9-]+_\d{4}-\d{2}-\d{2}", done.stdout.strip()), done
