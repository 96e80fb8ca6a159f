"""The skip budget: ``pytest --skip-budget FILE`` fails the run when more tests skip than FILE allows.

FILE (``tests/skip_budget.txt``) holds one rule a line, ``COUNT SELECTOR``: at most COUNT skips may match the
selector. A selector is ``marker:NAME`` (a test carrying that marker, e.g. ``gpu``), ``path:GLOB`` (the skipped
node id, e.g. a module that skips whole at collection) or ``reason:TEXT`` (text in the skip's reason). Each skip
is charged to the first rule it matches; a skip that matches none, or a rule charged more than its COUNT, fails
the session (exit status 1) after pytest's own summary of the skips. A test that skips for want of CUDA must
carry the ``gpu`` marker: such a skip without it is reported and fails too, whatever the rules say.

So a new skip is a decision: it either fits a rule already there, or the rule (and its count) is written down.
``tests/conftest.py`` takes the option from here; elsewhere ``-p tests._skip_budget`` loads it.
"""

from __future__ import annotations

import fnmatch
import re
from dataclasses import dataclass, field
from pathlib import Path

import pytest

_SELECTORS = ("marker", "path", "reason")


@dataclass
class Rule:
    count: int
    kind: str
    value: str
    line: int
    hits: list[str] = field(default_factory=list)

    def matches(self, nodeid: str, keywords, reason: str) -> bool:
        if self.kind == "marker":
            return self.value in keywords
        if self.kind == "path":
            return fnmatch.fnmatch(nodeid, self.value) or fnmatch.fnmatch(nodeid.split("::")[0], self.value)
        return self.value in reason


def read_rules(path: Path) -> list[Rule]:
    """The rules of a budget file; a malformed line is a ``pytest.UsageError`` naming it."""
    rules = []
    for number, raw in enumerate(Path(path).read_text().splitlines(), 1):
        text = raw.split("#", 1)[0].strip()
        if not text:
            continue
        match = re.fullmatch(r"(\d+)\s+(\w+):(.+)", text)
        if match is None or match[2] not in _SELECTORS:
            raise pytest.UsageError(f"{path}:{number}: expected 'COUNT marker:|path:|reason:TEXT', got {raw!r}")
        rules.append(Rule(int(match[1]), match[2], match[3].strip(), number))
    return rules


def _reason(report) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        reason = str(longrepr[2])
        return reason[len("Skipped: ") :] if reason.startswith("Skipped: ") else reason
    return str(longrepr)


def _needs_cuda(reason: str) -> bool:
    return re.search(r"\bCUDA\b", reason) is not None and "without CUDA" not in reason


class SkipBudget:
    """The plugin ``--skip-budget`` registers (see the module docstring)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.rules = read_rules(self.path)
        self.unbudgeted: list[tuple[str, str]] = []
        self.unmarked_cuda: list[tuple[str, str]] = []

    def _charge(self, report, keywords) -> None:
        reason = _reason(report)
        if keywords is not None and _needs_cuda(reason) and "gpu" not in keywords:
            self.unmarked_cuda.append((report.nodeid, reason))
        for rule in self.rules:
            if rule.matches(report.nodeid, keywords or (), reason):
                rule.hits.append(report.nodeid)
                return
        self.unbudgeted.append((report.nodeid, reason))

    def pytest_runtest_logreport(self, report) -> None:
        if report.skipped and not hasattr(report, "wasxfail"):
            self._charge(report, report.keywords)

    def pytest_collectreport(self, report) -> None:
        if report.skipped:
            self._charge(report, None)  # a module that skips whole: its markers are not known, path or reason

    def failures(self) -> list[str]:
        out = [f"{n} skipped for want of CUDA but is not marked gpu: {r}" for n, r in self.unmarked_cuda]
        out += [f"{n} skipped and no rule of {self.path} covers it: {r}" for n, r in self.unbudgeted]
        out += [
            f"{self.path}:{rule.line} allows {rule.count} skips of {rule.kind}:{rule.value}, {len(rule.hits)} did"
            for rule in self.rules
            if len(rule.hits) > rule.count
        ]
        return out

    def pytest_terminal_summary(self, terminalreporter) -> None:
        write = terminalreporter.write_line
        terminalreporter.section("skip budget")
        for rule in self.rules:
            write(f"{len(rule.hits):4d} of {rule.count:4d}  {rule.kind}:{rule.value}")
        problems = self.failures()
        for problem in problems:
            write(f"OVER BUDGET: {problem}", red=True)
        if not problems:
            write(f"within the budget of {self.path}")

    @pytest.hookimpl(trylast=True)
    def pytest_sessionfinish(self, session) -> None:
        if self.failures() and session.exitstatus == pytest.ExitCode.OK:
            session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_addoption(parser) -> None:
    parser.addoption(
        "--skip-budget",
        metavar="FILE",
        default=None,
        help="fail when the skips exceed the counts FILE allows by marker, path or reason (tests/skip_budget.txt)",
    )


def pytest_configure(config) -> None:
    path = config.getoption("--skip-budget")
    if path:
        config.pluginmanager.register(SkipBudget(path), "fvkv-skip-budget")
