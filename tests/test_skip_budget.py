"""The skip budget (tests/_skip_budget.py): within it the run passes; one skip over, unbudgeted, or a CUDA skip
without the gpu marker, and it fails, after pytest's own summary line; no test collected stays exit 5."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests._skip_budget import read_rules

REPO = Path(__file__).resolve().parents[1]

TESTS = textwrap.dedent("""\
    import pytest

    @pytest.mark.gpu
    @pytest.mark.skipif(True, reason="needs a CUDA device")
    def test_gpu_one(): pass

    @pytest.mark.gpu
    @pytest.mark.skipif(True, reason="needs a CUDA device")
    def test_gpu_two(): pass

    def test_host():
        pytest.skip("the host source is absent")

    def test_runs():
        assert True
    """)


def _run(tmp_path, budget: str, tests: str = TESTS, *extra: str):
    (tmp_path / "test_sample.py").write_text(tests)
    (tmp_path / "budget.txt").write_text(budget)
    (tmp_path / "pytest.ini").write_text("[pytest]\nmarkers =\n    gpu: CUDA\n")
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-rs", "-p", "tests._skip_budget", "-p", "no:cacheprovider",
         "--skip-budget", str(tmp_path / "budget.txt"), *extra, str(tmp_path)],
        capture_output=True, text=True, cwd=tmp_path, env={"PYTHONPATH": str(REPO), "PATH": ""}, timeout=120,
    )  # fmt: skip


def _last_line(out: str) -> str:
    return [line for line in out.splitlines() if line.strip()][-1]


def test_within_the_budget_the_run_passes_and_reports_each_rule(tmp_path):
    done = _run(tmp_path, "2 marker:gpu\n1 reason:host source\n")
    assert done.returncode == 0, done.stdout + done.stderr
    assert "   2 of    2  marker:gpu" in done.stdout and "   1 of    1  reason:host source" in done.stdout
    assert re.fullmatch(r"=* ?1 passed, 3 skipped in [\d.]+s ?=*", _last_line(done.stdout)), done.stdout


@pytest.mark.parametrize(
    "budget,problem",
    [
        ("1 marker:gpu\n1 reason:host source\n", "allows 1 skips of marker:gpu, 2 did"),
        ("2 marker:gpu\n0 reason:host source\n", "allows 0 skips of reason:host source, 1 did"),
        ("2 marker:gpu\n", "test_sample.py::test_host skipped and no rule of"),
        ("3 path:*test_sample.py\n", None),  # one path rule may cover a whole module
    ],
)
def test_one_skip_over_or_outside_the_budget_fails_the_run(tmp_path, budget, problem):
    done = _run(tmp_path, budget)
    out = done.stdout + done.stderr
    if problem is None:
        assert done.returncode == 0, out
        return
    assert done.returncode == 1, out
    assert "OVER BUDGET: " in out and problem in out, out
    assert re.fullmatch(r"=* ?1 passed, 3 skipped in [\d.]+s ?=*", _last_line(done.stdout)), out  # CI parses it


def test_a_cuda_skip_without_the_gpu_marker_fails_whatever_the_rules(tmp_path):
    tests = TESTS.replace('@pytest.mark.gpu\n@pytest.mark.skipif(True, reason="needs a CUDA device")\ndef test_gpu_two',
                          '@pytest.mark.skipif(True, reason="needs a CUDA device")\ndef test_gpu_two')  # fmt: skip
    assert tests != TESTS
    done = _run(tmp_path, "9 reason:CUDA\n1 reason:host source\n", tests)
    assert done.returncode == 1, done.stdout
    assert "test_gpu_two skipped for want of CUDA but is not marked gpu" in done.stdout, done.stdout


def test_a_module_that_skips_whole_is_charged_by_path_or_reason(tmp_path):
    tests = 'import pytest\npytest.skip("no host here", allow_module_level=True)\n'
    assert _run(tmp_path, "1 reason:no host here\n", tests).returncode == 5  # no test ran: still exit 5
    done = _run(tmp_path, "0 reason:no host here\n", tests)
    assert done.returncode == 5 and "allows 0 skips of reason:no host here, 1 did" in done.stdout, done.stdout


def test_no_test_collected_stays_exit_5(tmp_path):
    assert _run(tmp_path, "0 marker:gpu\n", "").returncode == 5


def test_a_malformed_rule_is_a_usage_error_naming_its_line(tmp_path):
    done = _run(tmp_path, "2 marker:gpu\nlots reason:x\n")
    assert done.returncode == 4 and "budget.txt:2: expected" in done.stdout + done.stderr


def test_the_repository_budget_parses_and_names_the_expected_skips():
    rules = read_rules(REPO / "tests" / "skip_budget.txt")
    assert ("marker", "gpu") in {(r.kind, r.value) for r in rules}
    assert any(r.kind == "reason" and "StreamVGGT" in r.value for r in rules)
    assert any(r.kind == "reason" and "LingBot-Map" in r.value for r in rules)
