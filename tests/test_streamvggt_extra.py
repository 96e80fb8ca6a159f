"""The `streamvggt` extra installs what StreamVGGT's source imports, and the README says to install it."""

from __future__ import annotations

import ast
import importlib.util
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Import names whose distribution is named otherwise.
DISTRIBUTIONS = {"cv2": "opencv-python-headless", "PIL": "pillow"}


def _requirements(spec: list[str]) -> set[str]:
    return {re.split(r"[<>=;\[ ]", s, maxsplit=1)[0].strip().lower().replace("_", "-") for s in spec}


def _project():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def test_the_extra_exists_and_the_readme_installs_it():
    extras = _project()["optional-dependencies"]
    assert {"huggingface-hub", "transformers"} <= _requirements(extras["streamvggt"])
    section = (ROOT / "README.md").read_text().split("## StreamVGGT", 1)[1].split("\n## ", 1)[0]
    assert 'pip install -e ".[streamvggt]"' in section and "--random-weights --model-size tiny" in section


def _imports(path: Path) -> tuple[set[str], set[str]]:
    """(top-level modules, streamvggt modules) that the file imports at its top level or in functions."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    outside, inside = set(), set()
    package = ".".join(path.with_suffix("").parts[path.parts.index("streamvggt") :][:-1])
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: inside the package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                names = [".".join(base + ([node.module] if node.module else []))]
            else:
                names = [node.module]
        for name in names:
            (inside if name.split(".")[0] == "streamvggt" else outside).add(name)
    return {n.split(".")[0] for n in outside}, inside


def test_the_extra_covers_the_third_party_imports_of_streamvggts_model():
    spec = importlib.util.find_spec("streamvggt")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("StreamVGGT's source is not importable (put its src/ on PYTHONPATH); the extra's own test runs")
    src = Path(next(iter(spec.submodule_search_locations))).parent
    todo, seen, third = ["streamvggt.models.streamvggt"], set(), set()
    while todo:  # the modules load_streamvggt and random_streamvggt import, and what they import in turn
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        path = src.joinpath(*name.split("."))
        path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
        if not path.is_file():  # ``from streamvggt.layers import Mlp``: a name of the package, not a module
            continue
        outside, inside = _imports(path)
        third |= outside
        todo += sorted(inside)
    third -= set(sys.stdlib_module_names)
    project = _project()
    have = _requirements(project["dependencies"]) | _requirements(project["optional-dependencies"]["streamvggt"])
    wanted = {DISTRIBUTIONS.get(m, m).lower().replace("_", "-") for m in third}
    assert wanted <= have, f"StreamVGGT's model imports {sorted(wanted - have)}, which no dependency installs"
