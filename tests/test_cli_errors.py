"""Every ``fvkv`` command turns a user error into one line on stderr and exit status 2, never a traceback."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch

CASES = [
    ["demo", "--frames", "0"],
    ["demo", "--mid-capacity", "0"],
    ["demo", "--recent", "5", "--mid-capacity", "2"],
    ["demo", "--policy", "nope"],
    ["diagnose", "--frames", "0"],
    ["diagnose", "--window", "0"],
    ["stream", "no-such-input", "--checkpoint", "no-such.pth", "--out", "OUT"],
    ["eval", "pose", "--data", "no-such-root"],
    ["eval", "pose", "--data", "no-such-root", "--checkpoint", "no-such.pth"],
    ["eval"],  # no task
    ["eval", "pose", "--bogus"],
    ["--bogus"],
    # argparse's own refusals: one line too, not usage + error
    ["stream", "x", "--checkpoint", "c.pth", "--mid-capacity", "0"],
    ["stream", "x", "--checkpoint", "c.pth", "--max-frames", "0"],
    ["stream", "x", "--checkpoint", "c.pth", "--cloud-every", "0"],
    ["stream", "x", "--checkpoint", "c.pth", "--cloud-quantile", "2"],
    ["stream", "x", "--checkpoint", "c.pth", "--lanes", "x"],
    ["stream", "x"],  # no --checkpoint
    ["drift", "--frames", "x"],
]
if not torch.cuda.is_available():
    CASES += [["demo", "--device", "cuda"], ["demo", "--backend", "triton"]]


def _run(args: list[str], tmp_path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("TRITON_INTERPRET", "FVKV_TRACEBACK", "FVKV_BACKEND")}
    args = [str(tmp_path / "out") if a == "OUT" else a for a in args]
    return subprocess.run(
        [sys.executable, "-m", "fvkv", *args], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120
    )


@pytest.mark.parametrize("args", CASES, ids=[" ".join(c) for c in CASES])
def test_user_error_is_one_line_with_status_2(args, tmp_path):
    result = _run(args, tmp_path)
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    command = "fvkv" if args[0].startswith("-") else f"fvkv {args[0]}"
    assert len(lines) == 1 and lines[0].startswith(f"{command}") and ": error: " in lines[0], result.stderr
    assert "usage:" not in result.stderr


def test_traceback_on_request(tmp_path):
    env_args = ["demo", "--frames", "0"]
    env = {**os.environ, "FVKV_TRACEBACK": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "fvkv", *env_args], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120
    )
    # SystemExit(message) is a refusal, not an exception: it stays one line even then.
    assert result.returncode == 2 and "Traceback" not in result.stderr
