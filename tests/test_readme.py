"""The README is executable documentation: its Python snippets run as printed, its set-up commands are there.

Every ```python block of README.md is executed exactly as printed, each in a fresh namespace, on the CPU. A
snippet that needs what a CI machine lacks starts with a marker line, ``# needs: <what>`` (one of
:data:`KNOWN_NEEDS`); it is compiled, so a syntax error still fails, but not run. The two set-up commands are
what ``.ci/run`` executes in spirit, so they must appear verbatim, each as a line of a ```bash block. Every
README snippet, and every marked snippet of the docs, must build each name it uses (a static check, for the
marked ones that cannot run here). Relative links of the README and of every doc must point to files of the
repository.
"""

from __future__ import annotations

import ast
import builtins
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

COMMANDS = (
    "pip install torch==2.13.0 && pip install -e . && fvkv demo",
    'pip install torch==2.13.0 && pip install -e ".[eval,dev,view,serve]" && python -m pytest -q',
)
#: What a marked snippet may need; anything else in a ``# needs:`` line is a typo, and fails.
# "a running fvkv serve": tests/test_serve_streamvggt.py runs that snippet against a tiny StreamVGGT server.
KNOWN_NEEDS = ("streamvggt checkpoint", "lingbot-map checkpoint", "cuda", "a running fvkv serve")

_FENCE = re.compile(r"^```([\w+-]*)[ \t]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
_MARKER = re.compile(r"#\s*needs:\s*(.*?)\s*$")
_LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _blocks(text: str, language: str) -> list[tuple[int, str]]:
    """``(first line number, source)`` of every fenced block of ``language`` in ``text``."""
    return [(text.count("\n", 0, m.start()) + 1, m.group(2)) for m in _FENCE.finditer(text) if m.group(1) == language]


def _need(source: str) -> str | None:
    """What a snippet's marker line says it needs, or None for a snippet CI runs."""
    first = source.lstrip("\n").splitlines()[0] if source.strip() else ""
    match = _MARKER.fullmatch(first.strip())
    return match.group(1) if match else None


README_TEXT = README.read_text(encoding="utf-8")
SNIPPETS = _blocks(README_TEXT, "python")


def test_every_python_fence_is_extracted():
    # A block the pattern missed (indented, or a stray character after the language) would silently not run.
    opening = [line for line in README_TEXT.splitlines() if line.strip().startswith(("```python", "```py"))]
    assert len(opening) == len(SNIPPETS), f"{len(opening)} python fences, {len(SNIPPETS)} extracted"


def test_readme_has_runnable_snippets():
    runnable = [line for line, src in SNIPPETS if _need(src) is None]
    assert len(runnable) >= 2, f"the README should show the API with snippets CI runs; runnable at lines {runnable}"


@pytest.mark.parametrize(("line", "source"), SNIPPETS, ids=[f"README.md:{line}" for line, _ in SNIPPETS])
def test_snippet_runs_as_printed(line, source, monkeypatch):
    code = compile(source, f"README.md:{line}", "exec")  # a marked snippet still has to be valid Python
    need = _need(source)
    if need is not None:
        assert need in KNOWN_NEEDS, f"README.md:{line}: unknown marker '# needs: {need}' (known: {KNOWN_NEEDS})"
        return
    # Unmarked means "runs on a CPU-only machine as printed": no device but the CPU, the default backend.
    assert "cuda" not in source, f"README.md:{line} uses CUDA: mark it '# needs: cuda' or run it on the CPU"
    monkeypatch.delenv("FVKV_BACKEND", raising=False)
    namespace = {"__name__": "__readme__"}
    exec(code, namespace)
    assert len(namespace) > 2, f"README.md:{line} defined nothing: did it run?"


def _unbound_names(source: str) -> set[str]:
    """Names a snippet reads but neither imports, assigns, defines nor gets from Python's builtins.

    A flat approximation of scoping (a name bound anywhere counts as bound everywhere), enough for a snippet:
    it catches an input that the text forgot to build (``model.inference(views)`` with no ``views``).
    """
    bound, read = set(dir(builtins)), set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Name):
            (read if isinstance(node.ctx, ast.Load) else bound).add(node.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            bound.update((alias.asname or alias.name).split(".")[0] for alias in node.names)
        elif isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            bound.add(node.name)
        elif isinstance(node, ast.arg):
            bound.add(node.arg)
    return read - bound


#: The documents whose marked snippets (``# needs: ...``) are checked like the README's: known markers and no
#: name they forget to build. Their unmarked blocks are sketches (a policy template), not run.
DOCS = ("docs/eval.md", "docs/lingbot-map.md", "docs/view.md", "docs/adding-a-policy.md", "docs/design.md")
MARKED = [
    (f"{doc}:{line}", source)
    for doc in ("README.md", *DOCS)
    for line, source in _blocks((ROOT / doc).read_text(encoding="utf-8"), "python")
    if doc == "README.md" or _need(source) is not None
]


@pytest.mark.parametrize(("where", "source"), MARKED, ids=[where for where, _ in MARKED])
def test_snippet_builds_every_name_it_uses(where, source):
    need = _need(source)
    assert need is None or need in KNOWN_NEEDS, f"{where}: unknown marker '# needs: {need}' (known: {KNOWN_NEEDS})"
    assert not _unbound_names(source), f"{where} uses names it never builds: {sorted(_unbound_names(source))}"


def test_unbound_names_finds_a_forgotten_input():
    assert _unbound_names("import torch\nx = torch.ones(2)\nmodel.inference(views)\n") == {"model", "views"}
    assert not _unbound_names("def f(a, *, b=1):\n    return [a + b for _ in range(a)]\nprint(f(2))\n")


@pytest.mark.parametrize("command", COMMANDS)
def test_setup_command_is_printed_verbatim(command):
    lines = {line.strip() for _, src in _blocks(README_TEXT, "bash") for line in src.splitlines()}
    assert command in lines, f"README.md must show, as a line of a bash block: {command}"


@pytest.mark.parametrize(
    "doc",
    ["README.md", *(str(p.relative_to(ROOT)) for p in sorted((ROOT / "docs").glob("*.md")))],
)
def test_relative_links_point_to_files(doc):
    path = ROOT / doc
    text = path.read_text(encoding="utf-8")
    missing = []
    for target in _LINK.findall(text):
        if re.match(r"[a-z]+://|mailto:|#", target):
            continue
        if not (path.parent / target.split("#", 1)[0]).exists():
            missing.append(target)
    assert not missing, f"{doc} links to files that do not exist: {missing}"
