"""Importing a host model's own source in tests: absent skips, present but broken fails.

A host model (StreamVGGT, LingBot-Map) comes from an installed package or from a checkout under ``.third_party``. When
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
    dpt, rope, gct = import_present(
        "LingBot-Map",
        "lingbot_map",
        ("lingbot_map.heads.dpt_head", "lingbot_map.layers.rope", "lingbot_map.models.gct_stream"),
        checkout,
    )
    try:
        return gct.GCTStream, dpt.DPTHead, rope.WanRotaryPosEmbed
    except AttributeError as err:
        raise ImportError(
            f"LingBot-Map is present ({_where('lingbot_map', checkout)}) but does not import: {err}"
        ) from err


def import_streamvggt(modules: tuple[str, ...]):
    """StreamVGGT's ``modules`` (installed, or its ``src/`` on PYTHONPATH); absent skips, broken fails."""
    if importlib.util.find_spec("streamvggt") is None:
        pytest.skip(
            "StreamVGGT is not installed (put github.com/wzzheng/StreamVGGT's src/ on PYTHONPATH to run these)",
            allow_module_level=True,
        )
    return import_present("StreamVGGT", "streamvggt", modules, None)


def import_present(label: str, package: str, modules: tuple[str, ...], where: Path | None) -> list:
    """Import ``modules`` of a host package that is there: a missing third-party dependency skips, naming it;
    anything else (a module of its own missing, a renamed name, an error inside) raises ``ImportError``."""
    try:
        return [importlib.import_module(name) for name in modules]
    except ImportError as err:
        dependency = missing_dependency(err, package)
        if dependency is None:
            raise ImportError(
                f"{label} is present ({_where(package, where)}) but does not import: {err}. A broken "
                "checkout or an upstream rename fails here instead of skipping"
            ) from err
        pytest.skip(
            f"{label} is present but needs {dependency}, which is not installed (pip install {dependency})",
            allow_module_level=True,
        )


def _where(package: str, fallback: Path | None) -> str:
    try:
        spec = importlib.util.find_spec(package)
    except (ImportError, ValueError):
        spec = None
    return str(spec.origin if spec is not None and spec.origin else fallback)
