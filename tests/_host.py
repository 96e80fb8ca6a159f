"""Importing a host model's own source in tests: absent skips, present but broken fails.

A host model (LingBot-Map) comes from an installed package or from a checkout under ``.third_party``. When
neither is there, its tests skip and say how to get it. When one is there but does not import, the tests fail:
an upstream rename or a half-fetched checkout must read as a failure, not as one more skip. The one exception
is a third-party package the host model needs and this environment lacks (``huggingface_hub``): that skips,
naming the package to install, since the checkout itself is fine.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

import pytest

LINGBOT_CHECKOUT = Path(__file__).resolve().parents[1] / ".third_party" / "lingbot-map"
LINGBOT_FETCH = "install it, or fetch github.com/Robbyant/lingbot-map into .third_party/lingbot-map"


def missing_dependency(err: ImportError, package: str) -> str | None:
    """The top-level module ``err`` says is not installed, when it is not ``package`` itself (else None)."""
    name = getattr(err, "name", None) if isinstance(err, ModuleNotFoundError) else None
    if name and name.split(".")[0] != package:
        return name.split(".")[0]
    return None


def import_lingbot(checkout: Path = LINGBOT_CHECKOUT):
    """``(GCTStream, DPTHead, WanRotaryPosEmbed)`` from LingBot-Map; skip when it is absent, raise when it is broken."""
    if importlib.util.find_spec("lingbot_map") is None:
        if not checkout.is_dir():
            pytest.skip(f"LingBot-Map is not here: {LINGBOT_FETCH}", allow_module_level=True)
        if str(checkout) not in sys.path:
            sys.path.insert(0, str(checkout))
    try:
        from lingbot_map.heads.dpt_head import DPTHead
        from lingbot_map.layers.rope import WanRotaryPosEmbed
        from lingbot_map.models.gct_stream import GCTStream
    except ImportError as err:
        dependency = missing_dependency(err, "lingbot_map")
        if dependency is None:
            raise ImportError(
                f"LingBot-Map is present ({_where('lingbot_map', checkout)}) but does not import: {err}. A broken "
                "checkout or an upstream rename fails here instead of skipping"
            ) from err
        pytest.skip(
            f"LingBot-Map is present but needs {dependency}, which is not installed (pip install {dependency})",
            allow_module_level=True,
        )
    return GCTStream, DPTHead, WanRotaryPosEmbed


def _where(package: str, checkout: Path) -> str:
    spec = importlib.util.find_spec(package)
    return str(spec.origin if spec is not None and spec.origin else checkout)
