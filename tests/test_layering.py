"""The package layering of the README's Layout section, as the import-linter contracts in
pyproject.toml, and the two rules import-linter cannot state: every module of ours sits in a
layer, and the training code is imported by nothing but itself and the CLI."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import grimp

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
CONFIG = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
PACKAGES = CONFIG["root_packages"]
TRAINING = "benchctl.training"


def _layers() -> list[list[str]]:
    """The layers contract's layers, top first, each as its module names (optional ones too)."""
    (contract,) = [c for c in CONFIG["contracts"] if c.get("id") == "layers"]
    layers = []
    for layer in contract["layers"]:
        names = layer.replace("|", ":").split(":")
        layers.append([name.strip().strip("()") for name in names])
    return layers


def _in(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _graph() -> grimp.ImportGraph:
    return grimp.build_graph(*PACKAGES, cache_dir=None)


def test_import_contracts_are_kept():
    # import-linter is a test dependency (the `test` extra): missing, this fails, it does not skip
    lint_imports = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")
    assert lint_imports, "lint-imports not found: install the test extra, pip install -e '.[test]'"
    done = subprocess.run([lint_imports, "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert "0 broken" in done.stdout


def test_every_module_is_in_a_layer():
    """A new module has to be placed in the layers contract, so the contract stays exhaustive."""
    placed = [name for layer in _layers() for name in layer]
    graph = _graph()
    # The package roots hold no code of their own (benchctl's holds the version only).
    unplaced = sorted(m for m in graph.modules if m not in PACKAGES and not any(_in(m, p) for p in placed))
    assert not unplaced, (
        f"{', '.join(unplaced)}: in no layer of the 'layers' contract in pyproject.toml; "
        "add each to the layer it belongs to"
    )
    assert graph.find_modules_directly_imported_by("benchctl") == set()


def test_the_layers_contract_covers_all_four_packages_top_to_bottom():
    layers = _layers()
    assert layers[0] == ["benchctl.__main__"] and layers[1] == ["benchctl.cli"]
    # The bottom layer: the physics, beside helpers every layer uses (files, progress) that
    # import nothing of ours.
    bottom = layers[-1]
    assert bottom[0] == "benchctl.optics" and layers[-2] == ["drivers"]
    graph = _graph()
    for helper in bottom[1:]:
        ours = {m for m in graph.find_modules_directly_imported_by(helper) if m.split(".")[0] in PACKAGES}
        assert not ours, f"{helper} sits beside the physics but imports {sorted(ours)}"
    flat = [name for layer in layers for name in layer]
    assert {"calib", "sessions"} <= set(flat)


def test_no_runtime_module_imports_the_training_code():
    """Only the CLI and its command modules (the contract's top three layers) may import
    benchctl.training: the loop, replay and calibration run without it."""
    allowed = [name for layer in _layers()[:3] for name in layer] + [TRAINING]
    graph = _graph()
    training = [m for m in graph.modules if _in(m, TRAINING)]
    importers = {
        importer
        for module in training
        for importer in graph.find_modules_that_directly_import(module)
        if not any(_in(importer, a) for a in allowed)
    }
    assert not importers, f"{', '.join(sorted(importers))} import {TRAINING}; only the CLI may"
