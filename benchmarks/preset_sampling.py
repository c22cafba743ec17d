"""How many model pixels per sub-pupil a 209-mode linear loop needs (README, "Design
choices": why the compact preset has 40 px sub-pupils, not 32).

    python benchmarks/preset_sampling.py

For sub-pupils of 32, 40, 48 and 64 px (FFT 4x, as both presets): a static D/r0 = 15 screen,
3 λ/D modulation, gain 0.5, no leak, closed at frame 100, 200 frames, noiseless; the residual
is taken as in tests/test_loop_physics.py, on the pupil minus its outermost ring of model
pixels (where the rim drifts, README "Pupil rim"), against the 209-mode weighted fitting
residual of the same phase on the same pixels. Columns: fitting residual, mean residual over
frames 150-199, their ratio, the residual at frames 150 and 199 (a drift shows as a rise), and
the full-pupil residual at frame 199 (rim ring included).
JSON: benchmarks/results/preset_sampling.json.
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

SUBPUPILS_PX = (32, 40, 48, 64)
D_M, D_OVER_R0 = 1.5, 15


def case(folder: Path, subpupil_px: int) -> dict:
    """One size, run as the compact preset (the preset table is replaced for this call only)."""
    from scipy.ndimage import binary_erosion

    from benchctl.closed_loop_session import LoopRequest, run_session
    from benchctl.config import write_sim_variant
    from benchctl.loop.truth import ModelGridTruth
    from benchctl.optics import presets
    from benchctl.optics.pupil import weighted_rms
    from calib.slm_modes import SLMModes
    from sessions.reader import SessionReader

    compact = presets.PRESETS["compact"]
    presets.PRESETS["compact"] = presets.Preset(
        "compact", subpupil_px, 4 * subpupil_px, compact.n_modes, compact.network_input_px
    )
    work = folder / f"{subpupil_px}px"
    work.mkdir()
    os.chdir(work)  # its own calibrations
    try:
        path = write_sim_variant(work / "sim.yaml", {"simulation.modulation_lambda_over_d": 3.0})
        outcome = run_session(
            LoopRequest(
                r0_550_m=D_M / D_OVER_R0,
                config=path,
                reconstructor="linear",
                frames=200,
                close_at=100,
                wind_m_s=[0.0, 0.0],
                gain=0.5,
                leak=0.0,
            ),
            log=lambda *a: None,
        )
        maps: dict[str, dict[int, np.ndarray]] = {"turbulence": {}, "residual": {}, "weight": {}}
        with SessionReader(outcome.path) as reader:
            for message in reader.messages(["/sim/truth/turbulence", "/sim/truth/residual", "/sim/truth/weight"]):
                maps[message.topic.rsplit("/", 1)[1]][int(message.frame_id)] = message.array
        nm_per_rad = 550.0 / (2 * np.pi)
        turbulence, weight0 = maps["turbulence"][0], maps["weight"][0]
        inner = binary_erosion(np.isfinite(turbulence), iterations=1)
        modes = SLMModes(560, compact.n_modes)
        fit = ModelGridTruth(modes.basis.pupil, subpupil_px, modes).fit_residual(turbulence, weight0)
        fitting = weighted_rms(fit, weight0 * inner) * nm_per_rad
        residual = {
            k: weighted_rms(maps["residual"][k], maps["weight"][k] * inner) * nm_per_rad for k in range(150, 200)
        }
        mean = float(np.mean(list(residual.values())))
        full = weighted_rms(maps["residual"][199], maps["weight"][199]) * nm_per_rad  # rim ring included
        return {
            "subpupil_px": subpupil_px,
            "fitting_nm": fitting,
            "residual_nm_150_199": mean,
            "ratio": mean / fitting,
            "residual_nm_150": residual[150],
            "residual_nm_199": residual[199],
            "full_pupil_nm_199": full,
            "state": outcome.result.state,
        }
    finally:
        presets.PRESETS["compact"] = compact
        os.chdir(folder)


def main() -> None:
    machine = machine_description()
    folder = Path(tempfile.mkdtemp(prefix="benchctl-sampling-"))
    os.chdir(folder)
    rows = []
    for n in SUBPUPILS_PX:
        rows.append(case(folder, n))
        print(f"  {n} px: {rows[-1]}", flush=True)
    print(f"\nStatic D/r0 = {D_OVER_R0}, 3 λ/D, no leak: inner-pupil residual against the 209-mode fitting residual\n")
    print(
        format_table(
            rows,
            [
                ("subpupil_px", "sub-pupil px"),
                ("fitting_nm", "fitting nm"),
                ("residual_nm_150_199", "residual nm"),
                ("ratio", "ratio"),
                ("residual_nm_150", "at 150"),
                ("residual_nm_199", "at 199"),
                ("full_pupil_nm_199", "full pupil at 199"),
                ("state", "state"),
            ],
        )
    )
    path = write_json(
        RESULTS_DIR / "preset_sampling.json",
        "preset_sampling",
        rows,
        {"subpupils_px": SUBPUPILS_PX, "d_over_r0": D_OVER_R0},
        machine=machine,
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
