"""The GPU session script names only tests, stream modes, ops and providers that exist.

A renamed test or mode would otherwise only surface on a GPU machine, as a lost part of a scarce device call.
"""

import ast
import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "run_gpu.sh"


def _tuple_constant(path: Path, name: str) -> set[str]:
    """The strings of a module-level ``NAME = (...)`` or ``{...}`` literal, read without importing the module."""
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == name for t in node.targets):
            return set(ast.literal_eval(node.value))
    raise AssertionError(f"{name} not found in {path}")


def _bench_names(path: Path) -> set[str]:
    """The op names bench_kernels registers with ``@bench("name")``."""
    return set(re.findall(r'^@bench\("([^"]+)"\)', path.read_text(), re.M))


def test_script_parses():
    done = subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_every_named_test_exists():
    text = SCRIPT.read_text()
    named = re.findall(r"(tests/[\w/]+\.py)(?:::(\w+))?", text)
    assert named, "the script names no test files"
    for file, function in named:
        path = ROOT / file
        assert path.is_file(), file
        if function:
            assert re.search(rf"^def {function}\(", path.read_text(), re.M), f"{file}::{function}"


def test_every_named_mode_op_and_provider_exists():
    text = SCRIPT.read_text()
    modes = _tuple_constant(ROOT / "benchmarks" / "bench_stream.py", "ALL_MODES")
    providers = _tuple_constant(ROOT / "benchmarks" / "bench_kernels.py", "PROVIDERS")
    ops = _bench_names(ROOT / "benchmarks" / "bench_kernels.py")
    assert ops, "no @bench registrations found"
    for listed in re.findall(r"MODES:[-=]([\w,-]+)\}", text):
        assert set(listed.split(",")) <= modes, listed
    for listed in re.findall(r"--ops ([\w,]+)", text):
        assert set(listed.split(",")) <= ops, listed
    for listed in re.findall(r"--providers ([\w.,-]+)", text):
        assert set(listed.split(",")) <= providers, listed


def test_every_named_dense_variant_exists():
    text = SCRIPT.read_text()
    variants = _tuple_constant(ROOT / "benchmarks" / "bench_dense.py", "VARIANTS")
    listed = re.findall(r"DENSE_VARIANTS:[-=]([\w,-]+)\}", text)
    assert listed, "the script names no dense variants"
    for names in listed:
        assert set(names.split(",")) <= variants, names


def _sequence_defaults(name: str) -> dict[str, str]:
    """The ``: "${VAR:=value}"`` defaults of one sequence (``all``, ``quick``, ``user``) of the script."""
    body = re.search(rf"^    {name}\)\n(.*?)^        ;;", SCRIPT.read_text(), re.M | re.S)
    assert body, f"no {name}) sequence in the script"
    return dict(re.findall(r"\$\{(\w+):=([^}]*)\}", body.group(1)))


def test_user_sequence_fits_one_device_call_and_runs_the_full_model():
    defaults = _sequence_defaults("user")
    # One command may run 600 s; the set-up (install, nvidia-smi) takes the rest of the margin.
    assert int(defaults["STREAM_TIMEOUT"]) + int(defaults["DENSE_TIMEOUT"]) <= 540
    modes = defaults["MODES"].split(",")
    full = _tuple_constant(ROOT / "benchmarks" / "bench_stream.py", "FULL_MODES")
    assert full <= set(modes) and "fvkv-graph" in modes  # the full model beside today's configuration
    # Each mode and variant stops at its own limit, so a slow one cannot take the later ones' time.
    assert "--mode-timeout" in defaults["STREAM_ARGS"] and "--variant-timeout" in defaults["DENSE_ARGS"]


def test_pending_runs_name_files_that_exist_and_parse():
    """benchmarks/run_pending.sh is the next device call: every test file and script it names must exist."""
    import re
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    script = root / "benchmarks" / "run_pending.sh"
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    text = script.read_text()
    named = set(re.findall(r"(tests/test_\w+\.py|benchmarks/\w+\.(?:py|sh))", text))
    assert {"benchmarks/bench_attention.py", "benchmarks/bench_lanes.py", "benchmarks/run_gpu.sh"} <= named
    missing = sorted(p for p in named if not (root / p).is_file())
    assert not missing, f"run_pending.sh names files that do not exist: {missing}"
