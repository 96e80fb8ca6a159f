"""Which parts of fvkv import which: the view needs no private module of eval, the adapters no eval at all."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest


def _modules_after_import(*modules: str) -> set[str]:
    """The fvkv modules a fresh interpreter holds after importing ``modules`` (nothing else imported first)."""
    code = textwrap.dedent(
        f"""
        import importlib, sys
        for name in {list(modules)!r}:
            importlib.import_module(name)
        print("\\n".join(sorted(m for m in sys.modules if m.startswith("fvkv"))))
        """
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(done.stdout.split())


def test_the_view_imports_no_private_module_of_eval():
    loaded = _modules_after_import("fvkv.view.cli", "fvkv.view.export", "fvkv.view.viser_scene")
    assert "fvkv.view.export" in loaded
    assert not {m for m in loaded if m.startswith("fvkv.eval._")}


@pytest.mark.parametrize("adapter", ["fvkv.integrations.streamvggt", "fvkv.integrations.lingbot_map"])
def test_an_adapter_and_its_runners_import_no_eval_and_not_the_other_adapter(adapter):
    runners = [f"{adapter}.streaming"] + (["fvkv.integrations.streamvggt.lanes"] if "streamvggt" in adapter else [])
    loaded = _modules_after_import(adapter, *runners)
    assert not {m for m in loaded if m.startswith("fvkv.eval")}
    other = "fvkv.integrations.lingbot_map" if "streamvggt" in adapter else "fvkv.integrations.streamvggt"
    assert not {m for m in loaded if m.startswith(other)}


def test_eval_and_the_view_raise_one_optional_dependency_error():
    # eval's `except OptionalDependencyError` must catch what the view's optional imports raise, and back.
    from fvkv._optional import OptionalDependencyError, optional_import
    from fvkv.eval import _util

    assert _util.OptionalDependencyError is OptionalDependencyError
    assert _util.optional_import is optional_import
