"""Shared pytest configuration.

``--slow`` runs the tests marked ``@pytest.mark.slow`` (long physics statistics, end-to-end
runs); without it they are reported as skipped, with the reason, so the default suite stays
fast and a reader sees what was left out. The marker itself is declared in pyproject.toml.

The suite runs on one pytest-xdist worker per core (``-n auto`` in pyproject.toml); each
worker gets its share of the cores as its thread count.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--slow",
        action="store_true",
        default=False,
        help="also run tests marked @pytest.mark.slow (long physics statistics)",
    )


def pytest_configure(config: pytest.Config) -> None:
    # Every worker is a process of its own, and torch and BLAS start one thread per core in
    # each: n workers would run n² threads on n cores, where OpenMP's threads waiting for one
    # another turn a millisecond forward pass into seconds. The workers, and every process a
    # test starts, inherit these; a value set by the caller wins.
    workers = getattr(config.option, "numprocesses", None)
    if workers and not os.environ.get("PYTEST_XDIST_WORKER"):
        machine = _benchmark_helpers()
        share = str(max(1, machine.usable_cores() // workers))
        for variable in machine.THREAD_VARIABLES:
            os.environ.setdefault(variable, share)


def _benchmark_helpers():
    """benchmarks/_common.py (stdlib only): the thread variables and core count the benchmarks
    record with every timing, so that the suite sets the same ones."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_common", Path(__file__).parents[1] / "benchmarks" / "_common.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--slow"):
        return
    skip_slow = pytest.mark.skip(reason="slow test: run with --slow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip_slow)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    # pytest exits 5 when it collected nothing; a CI that treats that as a pass would pass a
    # broken checkout (wrong directory, an import error hidden by a filter). Make it a failure.
    if exitstatus == pytest.ExitCode.NO_TESTS_COLLECTED:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


@pytest.fixture(scope="session")
def _sim_calibrations(tmp_path_factory) -> Path:
    """benchctl-data/calibrations of the default sim bench, calibrated once per test session
    (once per worker)."""
    from benchctl.calibrate import calibrate_bench
    from benchctl.config import load_config

    folder = tmp_path_factory.mktemp("sim-calibrated")
    previous = os.getcwd()
    os.chdir(folder)
    try:
        calibrate_bench(load_config(None), plots=False, log=lambda *a: None)
    finally:
        os.chdir(previous)
    return folder / "benchctl-data" / "calibrations"


@pytest.fixture(scope="session")
def sim_calibration(_sim_calibrations) -> Path:
    """The session's calibration file of the default sim bench (read it, do not change it)."""
    return next(_sim_calibrations.glob("*.npz"))


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory, _sim_calibrations) -> Path:
    """A working folder of the module holding a copy of the session's sim calibration."""
    import shutil

    folder = tmp_path_factory.mktemp("bench")
    shutil.copytree(_sim_calibrations, folder / "benchctl-data" / "calibrations")
    return folder


@pytest.fixture
def calibrated_workdir(tmp_path, monkeypatch, _sim_calibrations):
    """The working directory of a test that runs the default sim bench: its calibration is
    there already (a copy of the session's one), so the run skips the push-pull."""
    import shutil

    shutil.copytree(_sim_calibrations, tmp_path / "benchctl-data" / "calibrations")
    monkeypatch.chdir(tmp_path)
    return tmp_path


@pytest.fixture(scope="session")
def blink_libraries(tmp_path_factory) -> dict:
    """The fake Blink C wrapper of every SDK variant, compiled once per session (variant → library)."""
    from fakes import blink

    if blink.compiler() is None:
        pytest.skip("no C compiler (cc/gcc/clang) on PATH: the fake Blink SDK libraries cannot be built")
    root = tmp_path_factory.mktemp("blink")
    return {variant: blink.build(variant, root / variant) for variant in blink.FORMS}


@pytest.fixture
def fake_blink(blink_libraries):
    """``fake_blink(variant)``: that variant's fake library, reset (no calls logged, no failures)."""
    from fakes.blink import FakeBlink

    return lambda variant="pcie-legacy-8-8": FakeBlink(blink_libraries[variant]).reset()
