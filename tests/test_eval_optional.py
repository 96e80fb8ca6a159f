"""Optional dependencies that are installed but fail to load (open3d without libusb): clear errors, skips, fallbacks."""

from __future__ import annotations

import builtins
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

LIBUSB = "libusb-1.0.so.0: cannot open shared object file: No such file or directory"


@pytest.fixture
def broken_open3d(monkeypatch):
    """``import open3d`` fails inside the package as it does on a machine without libusb (ctypes -> OSError)."""
    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "open3d" or name.startswith("open3d."):
            raise OSError(LIBUSB)
        return real_import(name, *args, **kwargs)

    for name in [m for m in sys.modules if m == "open3d" or m.startswith("open3d.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(builtins, "__import__", fake_import)


def test_a_library_that_fails_to_load_names_the_extra_the_library_and_the_package(broken_open3d):
    from fvkv.eval._util import optional_import, require_open3d

    for call in (lambda: optional_import("open3d", "eval"), require_open3d):
        with pytest.raises(RuntimeError) as info:
            call()
        assert str(info.value) == (
            f"open3d (the fvkv[eval] extra) failed to load: {LIBUSB}; on Debian/Ubuntu: apt-get install libusb-1.0-0"
        )
        assert isinstance(info.value, ImportError)  # `except ImportError` fallbacks keep working
        assert isinstance(info.value.__cause__, OSError)


def test_the_metrics_raise_the_clear_error_not_an_oserror(broken_open3d):
    from fvkv.eval.recon import recon_metrics

    pts = np.random.default_rng(0).normal(size=(50, 3))
    with pytest.raises(RuntimeError, match=r"open3d \(the fvkv\[eval\] extra\) failed to load: libusb"):
        recon_metrics(pts, pts)


def test_write_ply_falls_back_to_its_own_writer(broken_open3d, tmp_path):
    from fvkv.eval.recon import write_ply

    write_ply(tmp_path / "c.ply", np.zeros((4, 3)), np.zeros((4, 3), np.uint8))
    assert (tmp_path / "c.ply").read_bytes().startswith(b"ply\nformat binary_little_endian")


def test_an_importerror_from_inside_the_package_and_not_installed(monkeypatch):
    from fvkv.eval._util import optional_import

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "cv2":
            raise ImportError("libGL.so.1: cannot open shared object file: No such file or directory")
        return real_import(name, *args, **kwargs)

    monkeypatch.delitem(sys.modules, "cv2", raising=False)
    monkeypatch.setattr(builtins, "__import__", fake_import)
    with pytest.raises(
        RuntimeError,
        match=r"opencv \(cv2\) \(the fvkv\[eval\] extra\) failed to load: libGL\.so\.1.*"
        r"apt-get install libgl1",
    ):
        optional_import("cv2", "eval", what="opencv (cv2)")
    monkeypatch.setattr(builtins, "__import__", real_import)
    monkeypatch.setitem(sys.modules, "open3d", None)  # not installed
    with pytest.raises(RuntimeError, match=r"open3d \(the fvkv\[eval\] extra\) is not installed: pip install"):
        optional_import("open3d", "eval")


def test_the_test_wrapper_skips_with_the_loaders_message(broken_open3d):
    from tests._optional import require

    with pytest.raises(pytest.skip.Exception, match=r"open3d \(the fvkv\[eval\] extra\) failed to load: libusb"):
        require("open3d")


def test_the_eval_suite_collects_and_skips_when_open3d_cannot_load(tmp_path):
    """pytest.importorskip errored at collection here ("2 errors", no test run); now only what needs open3d skips.

    The recon metrics module skips whole (every test there scores clouds with open3d); in the runner module only
    the reconstruction tests skip, each with the loader's message, and its depth runner and extras tests still run.
    """
    fake = tmp_path / "site" / "open3d"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text(
        textwrap.dedent(f"""\
        from ctypes import CDLL
        raise OSError({LIBUSB!r})
        """)
    )
    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": f"{fake.parent}{os.pathsep}{repo}"}
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-v",
            "-rs",
            "-p",
            "no:cacheprovider",
            "tests/test_eval_recon.py",
            "tests/test_eval_runner.py",
            "tests/test_eval_depth.py",
            "-k",
            "not test_eval_runner or recon_runner or depth_runner or missing_extras",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        cwd=repo,
    )
    out = run.stdout + run.stderr
    assert run.returncode == 0, out
    assert re.search(r"\d+ passed, 4 skipped(, \d+ deselected)? in", out) and not re.search(r"\d+ errors?\b", out), out
    runner = dict(re.findall(r"^tests/test_eval_runner\.py::(\w+)\S* (PASSED|SKIPPED)", out, re.M))
    assert {name for name, what in runner.items() if what == "SKIPPED"} == {
        "test_recon_runner_with_ground_truth_predictor_scores_zero",
        "test_recon_runner_long3d_and_depth_head_points_on_ground_truth",
        "test_recon_runner_with_known_noise_matches_an_independent_computation",
    }, out
    assert runner.get("test_depth_runner_with_known_noise_matches_an_independent_computation") == "PASSED", out
    assert runner.get("test_missing_extras_name_the_eval_extra") == "PASSED", out
    assert "tests/test_eval_recon.py::" not in out, out  # that module skipped whole, at collection
    skips = [line for line in out.splitlines() if line.startswith("SKIPPED")]
    assert skips and all("apt-get install libusb-1.0-0" in line for line in skips), out
    assert sum(int(n) for n in re.findall(r"^SKIPPED \[(\d+)\]", out, re.M)) == 4, out
