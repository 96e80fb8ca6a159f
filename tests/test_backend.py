"""Backend resolution: auto falls back silently, explicit requests that cannot run raise."""

from __future__ import annotations

import pytest

from fvkv.backend import resolve_backend, triton_available


def test_auto_on_cpu_is_torch(monkeypatch):
    monkeypatch.delenv("FVKV_BACKEND", raising=False)
    assert resolve_backend("auto", "cpu") == "torch"


def test_env_overrides_argument(monkeypatch):
    monkeypatch.setenv("FVKV_BACKEND", "torch")
    assert resolve_backend("triton", "cpu") == "torch"
    monkeypatch.setenv("FVKV_BACKEND", "cuda")
    with pytest.raises(ValueError, match="FVKV_BACKEND"):
        resolve_backend("auto", "cpu")


def test_bad_name_raises(monkeypatch):
    monkeypatch.delenv("FVKV_BACKEND", raising=False)
    with pytest.raises(ValueError, match="backend"):
        resolve_backend("cudnn", "cpu")


@pytest.mark.skipif(not triton_available(), reason="triton is not installed")
def test_triton_on_cpu_needs_the_interpreter(monkeypatch):
    monkeypatch.delenv("FVKV_BACKEND", raising=False)
    monkeypatch.delenv("TRITON_INTERPRET", raising=False)
    with pytest.raises(RuntimeError, match="TRITON_INTERPRET"):
        resolve_backend("triton", "cpu")
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    assert resolve_backend("triton", "cpu") == "triton"
    assert resolve_backend("auto", "cpu") == "torch"  # auto picks Triton for CUDA tensors only


def test_import_fvkv_imports_neither_triton_nor_cuda():
    import subprocess
    import sys

    code = ("import sys, fvkv, fvkv.ops, fvkv.cache, fvkv.cli; "
            "import torch; assert 'triton' not in sys.modules, 'triton imported'; "
            "assert not torch.cuda.is_initialized(), 'cuda initialised'; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr
