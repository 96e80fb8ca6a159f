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


def test_torch_requests_and_cpu_tensors_never_look_for_triton(monkeypatch):
    # torch.compile (torch 2.11) cannot trace the importlib lookup, and ops resolve inside compiled code.
    import fvkv.backend

    def looked():
        raise AssertionError("triton_available() was called")

    monkeypatch.delenv("FVKV_BACKEND", raising=False)
    monkeypatch.setattr(fvkv.backend, "triton_available", looked)
    assert resolve_backend("torch", "cuda") == "torch"
    assert resolve_backend("auto", "cpu") == "torch"


def test_inputs_the_kernels_cannot_take_send_auto_to_torch_and_make_triton_raise(monkeypatch):
    import fvkv.backend

    monkeypatch.delenv("FVKV_BACKEND", raising=False)
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    monkeypatch.setattr(fvkv.backend, "triton_available", lambda: True)
    assert resolve_backend("auto", "cuda") == "triton"
    assert resolve_backend("auto", "cuda", "head dim 512 > 256") == "torch"
    with pytest.raises(ValueError, match="head dim 512 > 256"):
        resolve_backend("triton", "cpu", "head dim 512 > 256")


def test_wide_heads_leave_the_segment_mean_kernels(monkeypatch):
    import torch

    from fvkv import FrameKVCache, FrameKVConfig, ops
    from fvkv._spec import head_dim_unsupported

    monkeypatch.delenv("FVKV_BACKEND", raising=False)
    assert head_dim_unsupported(256) is None
    assert "head dim 257" in head_dim_unsupported(257)
    wide = FrameKVConfig(num_layers=1, num_heads=1, head_dim=320, tokens_per_frame=3, mid_capacity=2)
    assert "head dim 320" in FrameKVCache._triton_unsupported(wide)
    assert FrameKVCache._triton_unsupported(wide.replace(head_dim=64)) is None
    keys = torch.randn(2, 1, 3, 320)
    torch.testing.assert_close(ops.segment_mean(keys), ops.segment_mean(keys, backend="torch"), rtol=0, atol=0)
    if triton_available():  # an explicit request names the limit instead of failing inside the kernel
        monkeypatch.setenv("TRITON_INTERPRET", "1")
        with pytest.raises(ValueError, match="head dim 320"):
            ops.segment_mean(keys, backend="triton")
        with pytest.raises(ValueError, match="head dim 320"):
            FrameKVCache(wide.replace(backend="triton"))


def test_import_fvkv_imports_neither_triton_nor_cuda():
    import subprocess
    import sys

    code = (
        "import sys, fvkv, fvkv.ops, fvkv.cache, fvkv.cli; "
        "import torch; assert 'triton' not in sys.modules, 'triton imported'; "
        "assert not torch.cuda.is_initialized(), 'cuda initialised'; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_a_policy_without_a_kernel_branch_runs_torch_under_auto_and_makes_triton_name_it(monkeypatch):
    import fvkv.backend
    import fvkv.cache
    from fvkv import FrameKVCache, FrameKVConfig
    from fvkv.cache import FrameSelector
    from fvkv.policies import FifoPolicy, policy_class

    class NoKernelBranch(FifoPolicy):
        kernel_code = None

    monkeypatch.delenv("FVKV_BACKEND", raising=False)
    monkeypatch.setattr(
        fvkv.cache, "policy_class", lambda name: NoKernelBranch if name == "fifo" else policy_class(name)
    )
    cfg = FrameKVConfig(num_layers=1, num_heads=1, head_dim=8, tokens_per_frame=3, mid_capacity=2, policy="fifo")
    assert "policy 'fifo'" in FrameKVCache._triton_unsupported(cfg)
    assert FrameKVCache._triton_unsupported(cfg.replace(policy="kcenter")) is None
    monkeypatch.setenv("TRITON_INTERPRET", "1")
    monkeypatch.setattr(fvkv.backend, "triton_available", lambda: True)
    assert resolve_backend("auto", "cuda", FrameKVCache._triton_unsupported(cfg)) == "torch"
    with pytest.raises(ValueError, match="policy 'fifo'"):
        FrameKVCache(cfg.replace(backend="triton"))
    with pytest.raises(ValueError, match="policy 'fifo'"):
        FrameSelector(cfg, "cpu", "triton")
    assert FrameKVCache(cfg).backend == "torch"
