"""tests._host: a host model (LingBot-Map, StreamVGGT) that is absent skips, one missing a third-party dependency
skips naming it, and a present checkout that does not import fails (an upstream rename must not read as a skip)."""

from __future__ import annotations

import sys

import pytest

from tests._host import import_lingbot, import_streamvggt, missing_dependency


def _checkout(root, files: dict[str, str]):
    for name, text in files.items():
        path = root / "lingbot_map" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


_GOOD = {
    "__init__.py": "",
    "heads/__init__.py": "",
    "heads/dpt_head.py": "class DPTHead: pass\n",
    "layers/__init__.py": "",
    "layers/rope.py": "class WanRotaryPosEmbed: pass\n",
    "models/__init__.py": "",
    "models/gct_stream.py": "class GCTStream: pass\n",
}


@pytest.fixture
def isolated(monkeypatch):
    """No lingbot_map importable but what a test puts on the path; sys.path and sys.modules restored after."""
    for name in [m for m in sys.modules if m == "lingbot_map" or m.startswith("lingbot_map.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if "lingbot" not in p])
    yield
    for name in [m for m in sys.modules if m == "lingbot_map" or m.startswith("lingbot_map.")]:
        del sys.modules[name]


def test_a_complete_checkout_imports(isolated, tmp_path):
    classes = import_lingbot(_checkout(tmp_path, _GOOD))
    assert [c.__name__ for c in classes] == ["GCTStream", "DPTHead", "WanRotaryPosEmbed"]


def test_no_checkout_skips_and_says_how_to_get_one(isolated, tmp_path):
    with pytest.raises(pytest.skip.Exception, match=r"LingBot-Map is not here: install it, or fetch"):
        import_lingbot(tmp_path / "absent")


@pytest.mark.parametrize(
    "broken",
    [
        {"models/gct_stream.py": "class GCTStreamRenamed: pass\n"},  # an upstream rename of the class
        {"layers/rope.py": "from lingbot_map.layers.gone import x\n"},  # a module of its own that is missing
        {"heads/dpt_head.py": "raise ImportError('something inside failed')\n"},
    ],
)
def test_a_present_checkout_that_does_not_import_fails(isolated, tmp_path, broken):
    with pytest.raises(ImportError, match=r"LingBot-Map is present \(.*\) but does not import"):
        import_lingbot(_checkout(tmp_path, {**_GOOD, **broken}))


def test_an_empty_checkout_folder_fails(isolated, tmp_path):
    (tmp_path / "lingbot-map").mkdir()
    with pytest.raises(ImportError, match="but does not import"):
        import_lingbot(tmp_path / "lingbot-map")


def test_a_missing_third_party_dependency_skips_naming_it(isolated, tmp_path):
    deps = {"models/gct_stream.py": "import fvkv_no_such_dependency.sub\n"}
    with pytest.raises(pytest.skip.Exception, match=r"needs fvkv_no_such_dependency, which is not installed"):
        import_lingbot(_checkout(tmp_path, {**_GOOD, **deps}))


def test_missing_dependency_names_only_other_packages():
    assert missing_dependency(ModuleNotFoundError("x", name="huggingface_hub.hub"), "lingbot_map") == "huggingface_hub"
    assert missing_dependency(ModuleNotFoundError("x", name="lingbot_map.models"), "lingbot_map") is None
    assert missing_dependency(ImportError("cannot import name 'GCTStream'"), "lingbot_map") is None


_STREAMVGGT = ("streamvggt.models.aggregator", "streamvggt.heads.camera_head")


@pytest.fixture
def no_streamvggt(monkeypatch, tmp_path):
    for name in [m for m in sys.modules if m == "streamvggt" or m.startswith("streamvggt.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setattr(sys, "path", [str(tmp_path)] + [p for p in sys.path if "third_party" not in p])
    yield tmp_path
    for name in [m for m in sys.modules if m == "streamvggt" or m.startswith("streamvggt.")]:
        del sys.modules[name]


def _streamvggt(root, heads: str | None):
    for name, text in {"__init__.py": "", "models/__init__.py": "", "models/aggregator.py": "A = 1\n"}.items():
        (root / "streamvggt" / name).parent.mkdir(parents=True, exist_ok=True)
        (root / "streamvggt" / name).write_text(text)
    if heads is not None:
        (root / "streamvggt" / "heads").mkdir()
        (root / "streamvggt" / "heads" / "__init__.py").write_text("")
        (root / "streamvggt" / "heads" / "camera_head.py").write_text(heads)


def test_streamvggt_absent_skips(no_streamvggt):
    with pytest.raises(pytest.skip.Exception, match="StreamVGGT is not installed"):
        import_streamvggt(_STREAMVGGT)


def test_streamvggt_present_imports_or_fails_or_names_a_dependency(no_streamvggt):
    _streamvggt(no_streamvggt, None)  # its camera head is gone (a rename upstream): a failure, not a skip
    with pytest.raises(ImportError, match=r"StreamVGGT is present \(.*\) but does not import"):
        import_streamvggt(_STREAMVGGT)


def test_streamvggt_present_and_complete_imports(no_streamvggt):
    _streamvggt(no_streamvggt, "C = 2\n")
    aggregator, camera = import_streamvggt(_STREAMVGGT)
    assert (aggregator.A, camera.C) == (1, 2)


def test_streamvggt_missing_a_third_party_package_skips_naming_it(no_streamvggt):
    _streamvggt(no_streamvggt, "import fvkv_no_such_dependency\n")
    with pytest.raises(pytest.skip.Exception, match="needs fvkv_no_such_dependency"):
        import_streamvggt(_STREAMVGGT)
