"""Machinery shared by the kernel tests: interpreter subprocess, GPU gating, a runner that needs no pytest.

Why a subprocess: triton 3.6 reads ``TRITON_INTERPRET`` when ``@triton.jit`` *decorates* a kernel, i.e.
when ``fvkv.kernels.<op>`` is first imported (``triton.runtime.jit.jit`` checks
``knobs.runtime.interpret``, which reads the environment at that moment). A process therefore holds
either interpreted or compiled kernels, never both, and the custom ops cannot be registered twice. So
each kernel test module declares its checks as named *cases*:

- CPU cases run the kernels in the interpreter on CPU tensors. Unless this process was itself started
  with ``TRITON_INTERPRET=1``, the first CPU case of a module runs all of that module's CPU cases in one
  child process (``python <module> --worker <json>`` with ``TRITON_INTERPRET=1`` in its environment) and
  each pytest test then reports its own case's outcome, traceback included. Setting the variable in
  this process instead would leak into every other test of the suite.
- GPU cases run the compiled kernels in this process; without CUDA they skip with the reason.

Run ``python tests/test_kernels_harness.py [--cpu-only | --gpu-only] [--require-gpu]`` to run every
kernel test module without pytest (e.g. on a GPU machine where pytest is missing); ``python tests/test_kernels_<op>.py``
runs one module the same way.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import torch

try:
    import pytest
except ImportError:  # the plain-script runner below works without it
    pytest = None

MODULES = ("segment_mean", "cosine_distance", "kcenter", "paged", "end_frame")
_WORKER_TIMEOUT_S = 1200


def interpreting() -> bool:
    """Whether this process runs Triton kernels in the interpreter (``TRITON_INTERPRET=1``)."""
    return os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")


def gpu_skip_reason() -> str | None:
    """Why GPU cases cannot run here, or None."""
    if not torch.cuda.is_available():
        return "needs a CUDA device (torch.cuda.is_available() is False)"
    if interpreting():
        return "TRITON_INTERPRET=1 is set: the GPU cases need compiled kernels"
    return None


def interpreted_kernels_loaded() -> list[str]:
    """Kernel modules of this process whose kernels were decorated in interpreter mode.

    They stay interpreted even after ``TRITON_INTERPRET`` is unset, so GPU cases would silently run the
    interpreter on CUDA tensors: the harness fails them instead.
    """
    if "triton" not in sys.modules:
        return []
    from triton.runtime.interpreter import InterpretedFunction

    return sorted(
        name
        for name, mod in list(sys.modules.items())
        if name.startswith("fvkv.kernels.")
        and mod is not None
        and any(isinstance(v, InterpretedFunction) for v in vars(mod).values())
    )


class Skip(Exception):
    """Raised by a case that cannot run here; the message is the reason."""


def run_cases(cases: dict[str, Callable[[], None]]) -> dict[str, str | None]:
    """Run cases in order; map each name to None (passed), ``"SKIP: reason"`` or a formatted traceback."""
    results: dict[str, str | None] = {}
    for name, fn in cases.items():
        try:
            fn()
            results[name] = None
        except Skip as skip:
            results[name] = f"SKIP: {skip}"
        except Exception:  # noqa: BLE001 - every failure is reported with its traceback
            results[name] = traceback.format_exc()
    return results


class CaseSet:
    """The named CPU (interpreter) and GPU cases of one test module.

    Parameters
    ----------
    module_file : str
        ``__file__`` of the test module; the interpreter worker re-runs it as a script.
    """

    def __init__(self, module_file: str):
        self.module_file = str(Path(module_file).resolve())
        self.cpu: dict[str, Callable[[], None]] = {}
        self.gpu: dict[str, Callable[[], None]] = {}
        self._cpu_results: dict[str, str | None] | None = None

    def add_cpu(self, name: str, fn: Callable, **kwargs) -> None:
        """Register ``fn(**kwargs)`` as CPU case ``name`` (run under the Triton interpreter)."""
        if name in self.cpu:
            raise ValueError(f"duplicate CPU case {name!r}")
        self.cpu[name] = lambda: fn(**kwargs)

    def add_gpu(self, name: str, fn: Callable, **kwargs) -> None:
        """Register ``fn(**kwargs)`` as GPU case ``name`` (compiled kernels, CUDA tensors)."""
        if name in self.gpu:
            raise ValueError(f"duplicate GPU case {name!r}")
        self.gpu[name] = lambda: fn(**kwargs)

    def add_op_contract(
        self, *, ops_dispatch: Callable, compile: Callable, opcheck: Callable, meta_only: Callable, rejects: Callable
    ) -> None:
        """Register the cases every kernel op has, on the CPU and the GPU.

        ``ops_dispatch(device, backend)`` (``fvkv.ops`` picks the kernel: explicitly in the interpreter, by
        ``"auto"`` on CUDA), ``compile(device, backend)`` (``torch.compile(fullgraph=True)``: aot_eager in
        the interpreter, inductor on CUDA), ``opcheck(device)``, ``meta_only(device)`` (CPU only: fake
        tensors need no device) and ``rejects(device)`` (bad input raises, naming the argument).
        """
        self.add_cpu("ops-dispatch-triton", ops_dispatch, device="cpu", backend="triton")
        self.add_cpu("compile-fullgraph-aot_eager", compile, device="cpu", backend="aot_eager")
        self.add_cpu("opcheck", opcheck, device="cpu")
        self.add_cpu("meta-only", meta_only, device="cpu")
        self.add_cpu("rejects", rejects, device="cpu")
        self.add_gpu("ops-dispatch-auto", ops_dispatch, device="cuda", backend="auto")
        self.add_gpu("compile-fullgraph-inductor", compile, device="cuda", backend="inductor")
        self.add_gpu("opcheck", opcheck, device="cuda")
        self.add_gpu("rejects", rejects, device="cuda")

    # -- CPU cases: interpreter subprocess ---------------------------------------------------------
    def cpu_results(self) -> dict[str, str | None]:
        """Outcomes of all CPU cases, computed once (in a child process unless already interpreting)."""
        if self._cpu_results is None:
            if interpreting():
                self._cpu_results = run_cases(self.cpu)
            else:
                self._cpu_results = self._run_worker()
        return self._cpu_results

    def _run_worker(self) -> dict[str, str | None]:
        env = dict(os.environ, TRITON_INTERPRET="1")
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "results.json"
            cmd = [sys.executable, self.module_file, "--worker", str(out)]
            try:
                proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=_WORKER_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                return dict.fromkeys(self.cpu, f"interpreter worker timed out after {_WORKER_TIMEOUT_S} s")
            if not out.exists():
                failure = f"interpreter worker exited with {proc.returncode}:\n{proc.stdout}\n{proc.stderr}"
                return dict.fromkeys(self.cpu, failure)
            results = json.loads(out.read_text())
        missing = set(self.cpu) - set(results)
        if missing:
            raise RuntimeError(f"interpreter worker did not report cases {sorted(missing)}")
        return results

    def check_cpu(self, name: str) -> None:
        """Raise AssertionError with the case's traceback if CPU case ``name`` failed (skip if it skipped)."""
        outcome = self.cpu_results()[name]
        if outcome is None:
            return
        if outcome.startswith("SKIP: "):
            _skip(outcome[len("SKIP: ") :])
        raise AssertionError(f"CPU case {name!r} failed in the Triton interpreter:\n{outcome}")

    def check_gpu(self, name: str) -> None:
        """Run GPU case ``name`` here, or skip with the reason."""
        reason = gpu_skip_reason()
        if reason:
            _skip(reason)
        interpreted = interpreted_kernels_loaded()
        assert not interpreted, (
            f"{interpreted} were imported in interpreter mode earlier in this process: "
            "run the GPU cases in a process that never set TRITON_INTERPRET=1"
        )
        try:
            self.gpu[name]()
        except Skip as skip:
            _skip(str(skip))

    # -- pytest and script entry points -------------------------------------------------------------
    def pytest_tests(self):
        """``(test_interpreter, test_gpu)``: parametrised pytest tests over the cases (None without pytest)."""
        if pytest is None:
            return None, None

        @pytest.mark.parametrize("case", list(self.cpu))
        def test_interpreter(case):
            self.check_cpu(case)

        @pytest.mark.gpu
        @pytest.mark.parametrize("case", list(self.gpu))
        def test_gpu(case):
            self.check_gpu(case)

        return test_interpreter, test_gpu

    def main(self, argv: list[str] | None = None) -> int:
        """Script entry point: ``--worker JSON`` (internal), else run and print every case; exit status."""
        parser = argparse.ArgumentParser(description=f"kernel test cases of {Path(self.module_file).name}")
        parser.add_argument("--worker", help=argparse.SUPPRESS)
        parser.add_argument("--cpu-only", action="store_true", help="only the interpreter cases")
        parser.add_argument("--gpu-only", action="store_true", help="only the GPU cases")
        parser.add_argument(
            "--require-gpu",
            action="store_true",
            help="fail instead of skipping the GPU cases when they cannot run here",
        )
        args = parser.parse_args(argv)
        if args.worker:
            if not interpreting():
                raise SystemExit("--worker needs TRITON_INTERPRET=1 in the environment")
            Path(args.worker).write_text(json.dumps(run_cases(self.cpu)))
            return 0
        failed = 0
        if not args.gpu_only:
            started = time.perf_counter()
            results = self.cpu_results()
            failed += _print_results("cpu", results, time.perf_counter() - started)
        if not args.cpu_only:
            reason = gpu_skip_reason()
            if reason and args.require_gpu:
                print(f"FAIL gpu: --require-gpu given but the GPU cases cannot run: {reason}")
                return 1
            started = time.perf_counter()
            results = dict.fromkeys(self.gpu, f"SKIP: {reason}") if reason else run_cases(self.gpu)
            failed += _print_results("gpu", results, time.perf_counter() - started)
        return 1 if failed else 0


def _skip(reason: str):
    if pytest is not None:
        pytest.skip(reason)
    raise Skip(reason)


def _print_results(kind: str, results: dict[str, str | None], seconds: float) -> int:
    failed = skipped = 0
    for name, outcome in results.items():
        if outcome is None:
            print(f"PASS {kind} {name}")
        elif outcome.startswith("SKIP: "):
            skipped += 1
            print(f"SKIP {kind} {name}: {outcome[6:]}")
        else:
            failed += 1
            print(f"FAIL {kind} {name}\n{outcome}")
    passed = len(results) - failed - skipped
    print(f"-- {kind}: {passed} passed, {skipped} skipped, {failed} failed in {seconds:.1f} s", flush=True)
    return failed


# -- tests of the harness itself: a failure inside a case must reach the test report ----------------------
def _failing_case():
    raise AssertionError("deliberate failure")


def test_run_cases_reports_pass_skip_and_failure():
    def skipping():
        raise Skip("no device")

    results = run_cases({"ok": lambda: None, "skip": skipping, "bad": _failing_case})
    assert results["ok"] is None
    assert results["skip"] == "SKIP: no device"
    assert "AssertionError: deliberate failure" in results["bad"]


def test_check_cpu_raises_the_case_traceback():
    cases = CaseSet(__file__)
    cases.add_cpu("bad", _failing_case)
    cases.add_cpu("ok", lambda: None)
    cases._cpu_results = run_cases(cases.cpu)  # in-process: the worker path is what run_cases does
    cases.check_cpu("ok")
    with pytest.raises(AssertionError, match="deliberate failure"):
        cases.check_cpu("bad")


def main(argv: list[str] | None = None) -> int:
    """Run every kernel test module as a script (no pytest needed); exit status 1 if any case failed."""
    args = list(sys.argv[1:] if argv is None else argv)
    here = Path(__file__).resolve().parent
    status = 0
    for module in MODULES:
        print(f"== tests/test_kernels_{module}.py", flush=True)
        status |= subprocess.run([sys.executable, str(here / f"test_kernels_{module}.py"), *args]).returncode
    print("== kernel tests", "FAILED" if status else "passed")
    return status


if __name__ == "__main__":
    sys.exit(main())
