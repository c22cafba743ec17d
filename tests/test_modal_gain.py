"""benchmarks/gcvit_loop_stall.py (f): the small-signal gain probe that measures which modes an
estimator reads, checked on estimators whose gains are known; its radial-order bands are Noll's."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from benchctl.networks.optics_spec import OpticsSpec
from benchctl.training.generator import WFSDataGenerator

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("gcvit_loop_stall", ROOT / "benchmarks" / "gcvit_loop_stall.py")
assert _spec is not None and _spec.loader is not None
stall = importlib.util.module_from_spec(_spec)
sys.modules["gcvit_loop_stall"] = stall  # its dataclasses look their module up there
_spec.loader.exec_module(stall)


@pytest.fixture(scope="module")
def generator():
    return WFSDataGenerator(OpticsSpec(), 96)


def test_the_probe_reads_a_calibrated_matrix_at_one_and_nothing_at_zero(generator):
    # At a flat wavefront the push-pull matrix (calibrated there, 0.1 rad) reads each mode's
    # small change in full: gain 1 within the pyramid's non-linearity over ±0.05 rad; an
    # estimator that ignores its frame reads nothing; at a turbulent base (r0 6 cm, no
    # correction) the non-modulated pyramid's optical gain falls far below 1.
    estimators = stall.estimators(torch.nn.Identity(), generator)
    probes = {"linear": estimators["linear"], "zero": lambda frames: torch.zeros((len(frames), generator.n_modes))}
    flat = torch.zeros((1, generator.spec.grid_px, generator.spec.grid_px))
    turbulent, _ = generator.phases(torch.tensor([0.06]), torch.Generator().manual_seed(0))
    gains, at_base = stall.modal_gains(probes, generator, torch.cat([flat, turbulent]), 0.05)
    assert np.median(gains["linear"][0]) == pytest.approx(1.0, abs=0.05)
    assert np.all(np.abs(gains["linear"][0] - 1) < 0.2)
    assert np.all(gains["zero"] == 0)
    assert np.median(gains["linear"][1]) < 0.3
    # What it reads of the base itself: nothing of a flat wavefront.
    assert np.abs(at_base["linear"][0]).max() < 1e-3
    summary = stall.gains_summary(
        {"flat": {k: v[:1] for k, v in gains.items()}}, {"flat": {k: v[:1] for k, v in at_base.items()}}, 100.0
    )
    assert summary["bands"]["n 1"] == [2, 3] and summary["bands"]["n 14-19"] == [106, 210]
    assert summary["by_band"]["flat"]["linear"]["n 14-19"] == pytest.approx(1.0, abs=0.1)
    assert summary["estimate_nm"]["flat"]["zero"]["n 1"] == 0.0
