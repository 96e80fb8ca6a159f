"""benchmarks/bench_lingbot.py: its arguments (anywhere) and a tiny end-to-end run (when LingBot-Map imports)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    spec = importlib.util.spec_from_file_location("bench_lingbot", ROOT / "benchmarks" / "bench_lingbot.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--tiny", "--modes", "sdpa,nope"], "unknown modes"),
        (["--tiny", "--frames", "3"], "--frames must exceed"),
        (["--tiny", "--window", "1"], "--window must be >= 2"),
    ],
)
def test_bad_arguments_exit_with_the_reason(argv, message, capsys):
    with pytest.raises(SystemExit):
        _bench().main(argv)
    assert message in capsys.readouterr().err


def test_tiny_run_writes_rows_and_summaries(tmp_path, monkeypatch):
    from tests.test_lingbot_map import _import_lingbot

    _import_lingbot()  # skips when LingBot-Map does not import
    monkeypatch.setenv("PYTHONPATH", ":".join(p for p in sys.path if p))  # the subprocesses find what we found
    bench = _bench()
    assert (
        bench.main(
            ["--tiny", "--frames", "5", "--modes", "sdpa,flashinfer,fvkv,fvkv-graph", "--out-dir", str(tmp_path)]
        )
        == 0
    )
    (result,) = tmp_path.glob("lingbot_tiny_*.json")
    data = json.loads(result.read_text())
    by_mode = {r["mode"]: r for r in data["results"]}
    assert by_mode["sdpa"]["summary"]["frames"] == 5
    assert by_mode["fvkv"]["summary"]["fvkv_bytes"] > 0
    assert "summary" in by_mode["flashinfer"] or "skipped" in by_mode["flashinfer"]
    assert by_mode["fvkv-graph"].get("skipped") == "CUDA graphs need a CUDA device"  # the CPU: no graphs
    assert {"gpu", "torch", "date", "flashinfer"} <= set(data["env"])
    (rows,) = tmp_path.glob("lingbot_tiny_*.csv")
    assert len(rows.read_text().splitlines()) == 1 + 2 * (5 - 2)  # header + streamed frames of two modes


def test_the_gpu_script_parses_and_names_modes_and_tests_that_exist():
    import ast
    import re
    import subprocess

    script = ROOT / "benchmarks" / "run_lingbot_gpu.sh"
    done = subprocess.run(["bash", "-n", str(script)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    text = script.read_text()
    (default_modes,) = re.findall(r'modes="\$\{MODES:-([^}]+)\}"', text)
    tree = ast.parse((ROOT / "benchmarks" / "bench_lingbot.py").read_text())
    (known,) = [
        ast.literal_eval(node.value)
        for node in tree.body
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "MODES" for t in node.targets)
    ]
    assert set(default_modes.split(",")) <= set(known)
    for path in re.findall(r"\btests/\S+\.py\b", text):
        assert (ROOT / path).is_file(), path
