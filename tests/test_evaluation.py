"""benchctl evaluate: the per-mode error table and where in the pupil the error falls."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import benchctl
from benchctl.optics.zernike import zernike_basis
from benchctl.training.evaluation import border_and_inner_nm, pupil_error_map

WAVELENGTH_M = 550e-9
NM_PER_RAD = WAVELENGTH_M / (2 * math.pi) * 1e9


def test_the_error_map_is_the_rms_of_each_samples_error_phase():
    basis = zernike_basis(32, j_max=30)
    error = np.random.default_rng(3).normal(0, 0.1, (50, basis.n_modes)) * np.linspace(2, 0.2, basis.n_modes)
    phases = basis.reconstruct(error)  # (50, 32, 32), one error phase per sample
    direct = np.sqrt(np.mean(phases**2, axis=0)) * NM_PER_RAD
    mapped = pupil_error_map(error, basis, WAVELENGTH_M)
    np.testing.assert_allclose(mapped[basis.pupil], direct[basis.pupil], rtol=1e-9)
    assert np.all(np.isnan(mapped[~basis.pupil]))


def test_a_tilt_error_is_larger_at_the_border_as_r_squared_says():
    # Z2 = 2 r cos θ: <r²> over 0.9 < r < 1 is (1 − 0.9⁴) / (2 (1 − 0.9²)), over r < 0.9 it is 0.9² / 2.
    basis = zernike_basis(128, j_max=3)
    error = np.zeros((1, basis.n_modes))
    error[0, 0] = 0.2
    border, inner = border_and_inner_nm(pupil_error_map(error, basis, WAVELENGTH_M))
    expected = math.sqrt(((1 - 0.9**4) / (2 * (1 - 0.9**2))) / (0.9**2 / 2))
    assert border / inner == pytest.approx(expected, rel=0.01)
    # and the whole pupil's mean square is the coefficient's: unit-rms modes.
    assert (0.19 * border**2 + 0.81 * inner**2) == pytest.approx((0.2 * NM_PER_RAD) ** 2, rel=0.02)


@pytest.mark.timeout(600)
def test_evaluate_writes_the_table_the_maps_and_strict_json(tmp_path):
    data = tmp_path / "heldout"
    run = {"cwd": tmp_path, "capture_output": True, "text": True, "timeout": 500}
    made = subprocess.run([sys.executable, "-m", "benchctl", "dataset", "--samples", "48", "--out", str(data)], **run)
    assert made.returncode == 0, made.stderr
    out = tmp_path / "eval"
    command = [sys.executable, "-m", "benchctl", "evaluate", "--dataset", str(data), "--modulations", "0"]
    command += ["--snrs", "none", "--out", str(out), "--json"]
    model = Path(benchctl.__file__).parent / "models" / "compact-mod0-gcvit.safetensors"
    evaluated = subprocess.run([*command, "--model", f"gcvit={model}"], **run)
    assert evaluated.returncode == 0, evaluated.stderr
    table = json.loads(evaluated.stdout)
    assert {p.name for p in out.iterdir()} == {"evaluation.json", "evaluation.md", "evaluation.png", "error_maps.png"}
    rows = {row["estimator"]: row for row in table["rows"]}
    assert set(rows) == {"zero (open loop)", "gcvit", "linear 0 λ/D"}
    # Estimating zero leaves the turbulence: its border and inner rms are the phases' own,
    # and a trained network leaves less than that everywhere.
    zero, net = rows["zero (open loop)"]["pupil_error"], rows["gcvit"]["pupil_error"]
    assert net["border_nm"] < zero["border_nm"] and net["inner_nm"] < zero["inner_nm"]
    assert "Where the noiseless error falls" in (out / "evaluation.md").read_text()
