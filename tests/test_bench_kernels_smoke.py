"""The kernel microbenchmark script runs end to end on CPU (``--device cpu --small``, Triton interpreter).

No timing is asserted: the check is that every op's providers run, the Triton outputs that can be compared
match the torch reference, and the CSV carries the machine tags. The GPU numbers come from the same script.
"""

import csv
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_kernels.py"


def test_bench_kernels_smoke_on_cpu(tmp_path):
    ops = "update,end_frame,segment_mean,greedy_kcenter,paged_gather"
    done = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--device",
            "cpu",
            "--small",
            "--ops",
            ops,
            "--providers",
            "torch,triton",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    [path] = tmp_path.glob("kernels_cpu_*.csv")
    rows = list(csv.DictReader(path.open()))
    assert rows[0]["op"] == "copy" and float(rows[0]["gbps"]) > 0
    timed = {(r["op"], r["provider"]): r for r in rows[1:]}
    assert set(timed) == {(op, p) for op in ops.split(",") for p in ("torch", "triton")}
    for (op, provider), row in timed.items():
        assert float(row["median_us"]) > 0, (op, provider)
        assert row["gpu"] == "cpu" and row["torch"] and row["date"]
        if provider == "triton" and op in ("segment_mean", "greedy_kcenter", "paged_gather"):
            assert row["matches_torch"] == "True", op
