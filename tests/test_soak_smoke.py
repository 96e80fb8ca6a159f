"""The autograd soak benchmark runs end to end on the CPU for a few hundred frames (the 10,000-frame run: the script).

Its inputs require grad: the check is that the script writes its tagged result, that the pool never got a
``grad_fn`` and that nothing accumulates frame by frame (Python objects flat, RSS within the target).
"""

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "soak_grad.py"


def test_soak_grad_smoke_on_cpu(tmp_path):
    done = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--frames",
            "300",
            "--sample-every",
            "100",
            "--baseline-frame",
            "100",
            "--out",
            str(tmp_path),
            "--strict",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    [path] = tmp_path.glob("soak_grad_cpu_*.json")
    assert len(list(tmp_path.glob("soak_grad_cpu_*.csv"))) == 1
    result = json.loads(path.read_text())
    assert [s["frame"] for s in result["samples"]] == [1, 100, 200, 300]
    assert result["config"]["num_anchors"] > 0 and result["config"]["inputs_require_grad"]
    assert not any(s["pool_has_grad_fn"] for s in result["samples"])
    assert result["samples"][-1]["anchors_held"] > 0  # the stats path (which must detach too) ran
    assert result["gc_objects_growth"] <= 100, result["gc_objects_growth"]  # ~17 objects per frame before the fix
    assert result["within_target"], result["rss_growth_fraction"]
    env = result["env"]
    assert env["torch"] and env["date"] and env["machine"] and env["cpu_model"]
    assert "RSS" in done.stdout and "growth" in done.stdout


def test_soak_grad_rejects_bad_arguments(tmp_path):
    done = subprocess.run(
        [sys.executable, str(SCRIPT), "--frames", "10", "--baseline-frame", "20", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2 and "--baseline-frame" in done.stderr
    assert not list(tmp_path.iterdir())
