"""The truth reconstructor is the ceiling of every estimator: on frozen turbulence, through
the same one-frame delay, integrator and SLM, it ends at the 209-mode fitting residual of the
turbulence (Noll: the part of the phase no 209-mode correction can remove), measured here by
an independent least-squares fit of the turbulence on the model grid each tenth closed frame.
The loop's residual and that fit share only the light-weighted rms; the loop knows nothing
of the fit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchctl.closed_loop_session import LoopRequest, run_session

CONFIGS = Path(__file__).resolve().parents[1] / "benchctl" / "configs"
D_M = 1.5


@pytest.mark.slow
def test_truth_reconstructor_frozen_ends_at_the_fitting_residual(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # The sim bench as shipped: its per-mode command clip is each mode's SLM limit; at D/r0 = 75
    # tip and tilt alone are ~20 rad rms, past the fixed 10 rad clip the bench once had.
    path = CONFIGS / "sim.yaml"
    for d_over_r0 in (7.5, 25, 75):
        request = LoopRequest(
            r0_550_m=D_M / d_over_r0,
            config=path,
            reconstructor="truth",
            frames=120,
            close_at=20,
            wind_m_s=[0.0],
            record=False,
        )
        result = run_session(request, log=lambda *a: None).result
        assert result.state == "completed", result.reason
        final = float(np.mean(result.residual_nm[-20:]))
        fitting = result.fitting_residual_nm
        print(
            f"D/r0 {d_over_r0}: open loop {result.open_loop_residual_nm:.0f} nm, truth loop {final:.1f} nm, "
            f"fitting {fitting:.1f} nm"
        )
        assert final == pytest.approx(fitting, rel=0.10), d_over_r0
        assert final < 0.5 * result.open_loop_residual_nm
