"""CI runs the README's test command, then the static checks (.ci/checks), and fails on a
violation of any of them: shown on a copy of the tree with one deliberate break per check."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]


def _readme_test_command() -> str:
    """The README's test command: the shell block that runs pytest."""
    blocks = re.findall(r"```bash\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    (command,) = [b.strip() for b in blocks if "pytest" in b]
    return command


def test_ci_runs_the_readme_test_command_then_the_checks():
    lines = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    code = [line for line in lines if line and not line.startswith("#")]
    install, run_tests = (part.strip() for part in _readme_test_command().split("&&"))
    assert any(line.startswith(install + " ") for line in code), f"{install!r} not in .ci/run"
    at_tests = next(i for i, line in enumerate(code) if line.startswith(run_tests + " ") or line == run_tests)
    at_checks = next(i for i, line in enumerate(code) if line.startswith(".ci/checks"))
    assert at_tests < at_checks


def test_every_registered_driver_is_checked_statically():
    """tests/static_conformance.py (mypy) names every class of the benchctl.drivers entry points."""
    entry_points = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["benchctl.drivers"]
    checked = (ROOT / "tests" / "static_conformance.py").read_text()
    missing = [
        target
        for target in entry_points.values()
        if not re.search(rf"from {re.escape(target.split(':')[0])} import .*\b{target.split(':')[1]}\b", checked)
    ]
    assert not missing, f"add {missing} to tests/static_conformance.py"


def _copy_tree(dest: Path) -> Path:
    skip = shutil.ignore_patterns("__pycache__", "*.egg-info", ".*_cache", "benchctl-data")
    for package in ("benchctl", "drivers", "calib", "sessions"):
        shutil.copytree(ROOT / package, dest / package, ignore=skip)
    shutil.copytree(ROOT / ".ci", dest / ".ci")
    shutil.copy(ROOT / "pyproject.toml", dest)
    (dest / "tests").mkdir()
    shutil.copy(ROOT / "tests" / "static_conformance.py", dest / "tests")
    return dest


def test_checks_fail_on_each_kind_of_violation(tmp_path):
    tree = _copy_tree(tmp_path / "tree")
    optics = tree / "benchctl" / "optics"
    # Each break is clean for the other checks, so each failure below is its own check's.
    (optics / "broken_lint.py").write_text('"""Unused import."""\n\nimport os\n')
    (optics / "broken_format.py").write_text('"""Unformatted."""\n\nSIZES = {"a":1}\n')
    (optics / "broken_layers.py").write_text(
        '"""Physics importing the recorder."""\n\nfrom sessions import writer\n\n__all__ = ["writer"]\n'
    )
    (tree / "benchctl" / "loop" / "broken_twin.py").write_text(
        '"""Runtime code naming the twin."""\n\nfrom drivers.sim import slm\n\n__all__ = ["slm"]\n'
    )
    with (tree / "calib" / "frames.py").open("a") as frames:
        frames.write("\n\ndef broken_types(camera: Camera) -> int:\n    return camera.serial\n")

    done = subprocess.run([str(tree / ".ci" / "checks")], cwd=tree, capture_output=True, text=True, timeout=600)
    out = done.stdout
    assert done.returncode != 0
    assert done.stderr.strip().splitlines()[-1] == ".ci/checks: FAILED: ruff check ruff format mypy lint-imports"
    assert re.search(r"broken_lint\.py:3:8: F401", out), out
    assert "benchctl/optics/broken_format.py" in out
    assert re.search(r'calib/frames\.py:\d+: error: Incompatible return value type \(got "str", expected "int"\)', out)
    assert "benchctl.optics.broken_layers -> sessions.writer" in out
    assert "benchctl.loop.broken_twin -> drivers.sim.slm" in out
    assert "Contracts: 2 kept, 2 broken." in out
