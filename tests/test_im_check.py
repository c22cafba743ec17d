"""The calibration's check of the measured interaction matrix against the twin's model
(calib/im_check.py): the orientation candidates act on Zernike modes as the analytic
polynomials say; every orientation error injected into a simulated IM is named; a mirrored SLM
on the simulated bench is reported by the calibration itself."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from _drivers_fixtures import sim_bench

from benchctl.optics.presets import get_preset
from calib.im_check import TRANSFORMS, check_interaction_matrix, model_interaction_matrix, orientation_matrices
from calib.procedure import CalibrationPlan, calibrate, model_sensor
from calib.slm_modes import SLMModes

PRESET = get_preset("compact")
N_MODES = 65  # radial orders 1-10: the set the orientation search uses


def test_candidates_move_zernike_modes_as_the_polynomials_do():
    # Z2 ∝ x, Z3 ∝ y, Z5 ∝ xy, Z6 ∝ x² − y² (Noll; x along columns, y along rows). Under
    # (Tφ)(p) = φ(T⁻¹p): +90° (from +x toward +y) sends x → y, y → −x; a flip in x sends x → −x;
    # the transpose swaps x and y; 180° negates both.
    p = orientation_matrices(SLMModes(560, 5).basis, 5)  # j = 2 … 6
    expected = {
        "rotated by 90°": {2: (3, 1), 3: (2, -1), 5: (5, -1), 6: (6, -1)},
        "rotated by 180°": {2: (2, -1), 3: (3, -1), 5: (5, 1), 6: (6, 1)},
        "rotated by 270°": {2: (3, -1), 3: (2, 1), 5: (5, -1), 6: (6, -1)},
        "flipped in x": {2: (2, -1), 3: (3, 1), 5: (5, -1), 6: (6, 1)},
        "flipped in y": {2: (2, 1), 3: (3, -1), 5: (5, -1), 6: (6, 1)},
        "transposed (x ↔ y)": {2: (3, 1), 3: (2, 1), 5: (5, 1), 6: (6, -1)},
        "anti-transposed (x ↔ −y)": {2: (3, -1), 3: (2, -1), 5: (5, 1), 6: (6, -1)},
    }
    for name, moves in expected.items():
        for j, (k, sign) in moves.items():
            column = p[name][:, j - 2]
            assert column[k - 2] == pytest.approx(sign, abs=1e-6), (name, j)
            assert np.abs(np.delete(column, k - 2)).max() < 1e-6, (name, j)
    assert np.allclose(p["as modelled"], np.eye(5), atol=1e-9)


class _TransformedModes:
    """The modes a bench that applies ``transform`` (and ``sign``) to the phase really shows."""

    def __init__(self, modes: SLMModes, transform, sign: float):
        self._modes, self._transform, self._sign = modes, transform, sign
        self.n_modes = modes.n_modes

    def grid_phase(self, coeffs):
        return self._sign * np.ascontiguousarray(self._transform(self._modes.grid_phase(coeffs)))


@pytest.fixture(scope="module")
def model_im():
    modes = SLMModes(560, N_MODES)
    plan = CalibrationPlan(preset=PRESET, wavelength_m=550e-9)
    sensor = model_sensor(plan)
    valid = sensor.subpupil_mask()
    return modes, sensor, valid, model_interaction_matrix(sensor, modes, valid, plan.amplitude_rad)


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("name", list(TRANSFORMS))
def test_an_injected_orientation_error_is_named(model_im, name, sign):
    # The "measured" IM is the model sensor's push-pull of the transformed phases (through the
    # forward model, not through P_T), plus white noise at 30 % of each column's rms (a noisy
    # measurement): the check must name the transform, and nothing for the modelled orientation.
    modes, sensor, valid, model = model_im
    measured = model_interaction_matrix(sensor, _TransformedModes(modes, TRANSFORMS[name], sign), valid, 0.1)
    rng = np.random.default_rng(2 * list(TRANSFORMS).index(name) + (sign < 0))
    measured = measured + 0.3 * measured.std(axis=0) * rng.standard_normal(measured.shape)
    report = check_interaction_matrix(measured, model, modes.basis)
    label = name if sign > 0 else ("sign inverted" if name == "as modelled" else f"{name}, sign inverted")
    assert report.best == label, sorted(report.scores.items(), key=lambda kv: -kv[1])[:3]
    if label == "as modelled":
        assert report.orientation_error is None
        assert report.median > 0.9  # 30 % noise: correlation 1/√(1 + 0.09) = 0.958
        assert not any("WARNING" in line for line in report.summary())
    else:
        assert report.orientation_error == label
        assert any("WARNING" in line and label in line for line in report.summary())
        assert report.scores["as modelled"] < 0.7  # the other candidates do not explain it


def test_the_model_explains_an_unrelated_matrix_by_nothing(model_im):
    modes, _, _, model = model_im
    noise = np.random.default_rng(3).standard_normal(model.shape)
    report = check_interaction_matrix(noise, model, modes.basis)
    assert report.orientation_error is None and report.best_score < 0.5
    assert any("no orientation explains" in line for line in report.summary())


class _MirroredSLM:
    """The simulated SLM mounted mirrored: every phase written shows flipped in x on its pupil."""

    def __init__(self, slm):
        self._slm = slm

    def __getattr__(self, name):
        return getattr(self._slm, name)

    def write(self, phase_rad, wait: bool = True):
        # The pupil region (d, d) or the full frame, as SLM.write takes either.
        phase = np.array(phase_rad, copy=True)
        rows, cols = self._slm.pupil_slices if phase.shape == tuple(self._slm.shape) else (slice(None), slice(None))
        phase[rows, cols] = phase[rows, cols][:, ::-1]
        return self._slm.write(phase, wait)


def test_the_calibration_reports_a_mirrored_slm():
    # 20 modes (radial orders 1-5, closed under every candidate) keep the push-pull short; the
    # unmirrored bench's report is checked on the full calibration in test_calibration.py.
    plan = dataclasses.replace(CalibrationPlan(preset=PRESET, wavelength_m=550e-9, reference_frames=2), n_modes=20)
    bench = sim_bench()
    lines: list[str] = []
    with bench:
        bench.slm = _MirroredSLM(bench.slm)
        cal = calibrate(bench, plan, log=lines.append)
    assert cal.metadata["im_check"]["orientation_error"] == "flipped in x"
    assert any("WARNING" in line and "flipped in x" in line for line in lines), lines
