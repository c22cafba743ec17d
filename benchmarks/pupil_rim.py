"""Why the linear loop's pupil rim drifts, and what the remedies cost (README, "Pupil rim").

    python benchmarks/pupil_rim.py [--part diagnosis|remedies|wind ...]

Compact preset, sim bench, linear reconstructor, gain 0.5, closed at frame 100. Each part
replaces its own section of benchmarks/results/pupil_rim.json (so they can run apart).

1. ``diagnosis`` (static D/r0 = 15, 3 λ/D, no leak, no rim filter, 400 frames): the drift
   direction d (the command's change over the last 100 frames, normalised) and where its phase
   lies on the command grid; how many directions of the 209-mode space hold > 80, 90 and 95 %
   of their phase energy in the outer 5 % of the radius; the sensor's gain along d
   (d · Δestimate / Δcommand, push-pull of 0.05 rad along d) around the open-loop state,
   frames 150 and 399, and with the turbulence removed; the estimate along d.
2. ``remedies`` (the default non-modulated bench, r0 = 20 cm frozen, 1000 frames): the full
   pupil, the inner pupil (r < 0.9 R) and the outer ring residuals (light-weighted, mean of
   the last 50 frames) and the SR of the last 50, for: the integrator leak of 0.01 (the old
   default); nothing; the rim filter (``loop.rim_filter_energy``: the directions with more
   than 98, 95 or 90 % of their energy in the outermost ring of model pixels left out of the
   linear reconstructor); a leak of 0.05 on the 95 % directions only; a light-weighted
   filter (the directions whose light-weighted norm on the model grid is below 0.5 left
   out); the truth reconstructor (the ceiling) and the truth with the 95 % directions left
   out (what the filter itself costs).
3. ``wind`` (the default bench as ``benchctl close-loop --r0 50cm`` and ``--r0 20cm``: the
   paper's two layers, 1000 frames, seeds 1-3): how each run ends, mean SR of the closed
   frames, inner and full residuals.

The remedies other than the leak and the rim filter are experiments: they wrap the
integrator here only. JSON: benchmarks/results/pupil_rim.json.
"""

from __future__ import annotations

import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

R0_DIAGNOSIS_M = 0.1  # D/r0 = 15
R0_REMEDIES_M = 0.2  # D/r0 = 7.5, the case
INNER = 0.9  # inner pupil r < 0.9 R; the outer ring is the rest of the pupil
PARTS = ("diagnosis", "remedies", "wind")


def rim_directions(fraction: float) -> np.ndarray:
    """(209, k) directions with more than ``fraction`` of their energy in the outermost ring of
    compact model pixels (benchctl.loop.modal_filter, as the linear reconstructor filters them)."""
    from benchctl.loop.modal_filter import rim_directions as directions
    from benchctl.loop.modal_filter import rim_edge
    from benchctl.optics.presets import get_preset
    from benchctl.optics.zernike import zernike_basis

    return directions(zernike_basis(128, j_max=210), rim_edge(get_preset("compact").subpupil_px), fraction)


def light_weighted_directions(threshold: float) -> np.ndarray:
    """(209, k) eigen-directions of the light-weighted Gram matrix of the modes as the model
    grid sees them (each model pixel weighted by its lit area) with eigenvalue < threshold."""
    from benchctl.loop.truth import ModelGridTruth
    from calib.slm_modes import SLMModes

    modes = SLMModes(560, 209)
    truth = ModelGridTruth(modes.basis.pupil, 40, modes)
    truth.prepare()
    views = truth._fit_matrix[:, :-1]
    area = truth._area[truth._ok].astype(np.float64)
    w = area / area.sum()
    centred = views - (w @ views)[None, :]
    energy, vectors = np.linalg.eigh(centred.T @ (centred * w[:, None]))
    return vectors[:, energy < threshold]


@contextmanager
def wrapped_integrator(kind: str | None):
    """``project D``: the estimate's directions D left out (any reconstructor); ``rim leak``:
    a leak of 0.05 on the 95 % rim directions only."""
    import benchctl.loop.controller as controller

    update = controller.Integrator.update
    if kind is not None and kind.startswith("project"):
        which = kind.split()[1]
        v = light_weighted_directions(0.5) if which == "light" else rim_directions(float(which))
        keep = (np.eye(209) - v @ v.T).astype(np.float32)
        controller.Integrator.update = lambda self, estimate: update(self, keep @ estimate)
    elif kind == "rim leak":
        v = rim_directions(0.95)
        rim = (v @ v.T).astype(np.float32)

        def leaky(self, estimate):
            command = update(self, estimate)
            command -= 0.05 * (rim @ command)
            return command

        controller.Integrator.update = leaky
    try:
        yield
    finally:
        controller.Integrator.update = update


@contextmanager
def outer_ring_log(log: list):
    """Append (inner, outer) residual rms, nm, of every frame the truth sees."""
    import benchctl.loop.truth as truth_module
    from benchctl.optics.pupil import inner_pupil, weighted_rms

    residual_model = truth_module.WavefrontTruth.residual_model
    nm_per_rad = 550.0 / (2 * np.pi)

    def logged(self):
        phase, weight = residual_model(self)
        inner = inner_pupil(phase.shape[0], INNER)
        log.append(
            (weighted_rms(phase, weight * inner) * nm_per_rad, weighted_rms(phase, weight * ~inner) * nm_per_rad)
        )
        return phase, weight

    truth_module.WavefrontTruth.residual_model = logged
    try:
        yield
    finally:
        truth_module.WavefrontTruth.residual_model = residual_model


def config(folder: Path, modulation: float, rim_filter: float | None, leak: float) -> Path:
    from benchctl.config import write_sim_variant

    return write_sim_variant(
        folder / f"sim-mod{modulation:g}-rim{rim_filter}-leak{leak:g}.yaml",
        {
            "simulation.modulation_lambda_over_d": modulation,
            "loop.rim_filter_energy": rim_filter,
            "loop.leak": leak,
            "loop.leak_from_order": 1,  # on every mode: the rim's directions mix all orders
        },
    )


def run(
    folder: Path,
    r0_m: float,
    modulation: float,
    frames: int,
    wind: bool,
    rim_filter: float | None = 0.95,
    leak: float = 0.0,
    reconstructor: str = "linear",
    seed: int | None = None,
):
    from benchctl.closed_loop_session import LoopRequest, run_session

    request = LoopRequest(
        r0_550_m=r0_m,
        config=config(folder, modulation, rim_filter, leak),
        frames=frames,
        close_at=100,
        gain=0.5,
        wind_m_s=None if wind else [0.0, 0.0],
        record=False,
        reconstructor=reconstructor,
        seed=seed,
    )
    return run_session(request, log=lambda *a: None).result


def diagnose(folder: Path) -> dict:
    """Run the no-leak, unfiltered static loop and probe the sensor along its drift direction at the end."""
    import benchctl.loop.executor as executor

    found: dict = {}
    run_loop = executor.LoopExecutor.run

    def probed(self):
        commands = []
        update = self.controller.update
        self.controller.update = lambda e: commands.append(update(e).copy()) or commands[-1]
        result = run_loop(self)
        c = np.array(commands)
        d = c[-1] - c[-101]
        d /= np.linalg.norm(d)
        turb = self._turbulence_grid(0)

        def estimate(command, turbulence):
            self.bench.slm.write(self.modes.to_slm(turbulence + self.modes.grid_phase(command)))
            return self.rec.estimate(self.pre.signal(self.bench.wfs_camera.grab(1.0).data))

        def gain(command, turbulence, delta=0.05):
            plus, minus = estimate(command + delta * d, turbulence), estimate(command - delta * d, turbulence)
            return float(d @ (plus - minus) / (2 * delta))

        zero, flat = np.zeros_like(c[0]), np.zeros_like(turb)
        found["gain_along_drift"] = {
            "open loop": gain(zero, turb),
            "frame 150": gain(c[50], turb),
            "frame 399": gain(c[-1], turb),
            "no turbulence, flat": gain(zero, flat),
            "no turbulence, frame 399": gain(c[-1], flat),
        }
        found["estimate_along_drift_rad"] = {
            "frame 150": float(d @ estimate(c[50], turb)),
            "frame 399": float(d @ estimate(c[-1], turb)),
        }
        grid = self.modes.grid_phase(d)
        g = grid.shape[0]
        yy, xx = np.mgrid[:g, :g]
        r = np.hypot(yy - (g - 1) / 2, xx - (g - 1) / 2) / (g / 2)
        inside = self.modes.basis.pupil
        energy = grid[inside] ** 2
        found["drift_rim_energy_fraction"] = float(energy[r[inside] >= 0.95].sum() / energy.sum())
        return result

    executor.LoopExecutor.run = probed
    try:
        run(folder, R0_DIAGNOSIS_M, 3.0, 400, wind=False, rim_filter=None)
    finally:
        executor.LoopExecutor.run = run_loop
    found["directions_by_rim_fraction"] = {f"> {f:g}": int(rim_directions(f).shape[1]) for f in (0.8, 0.9, 0.95)}
    return found


REMEDIES = [  # (name, rim filter, leak, integrator wrapper, reconstructor)
    ("leak 0.01 (old default)", None, 0.01, None, "linear"),
    ("nothing", None, 0.0, None, "linear"),
    ("rim filter 0.98", 0.98, 0.0, None, "linear"),
    ("rim filter 0.95 (default)", 0.95, 0.0, None, "linear"),
    ("rim filter 0.9", 0.9, 0.0, None, "linear"),
    ("rim leak 0.05 on the 0.95 directions", None, 0.0, "rim leak", "linear"),
    ("light-weighted filter < 0.5", None, 0.0, "project light", "linear"),
    ("truth (ceiling)", None, 0.0, None, "truth"),
    ("truth, 0.95 directions left out", None, 0.0, "project 0.95", "truth"),
]


def remedies(folder: Path) -> list[dict]:
    rows = []
    for name, rim_filter, leak, wrapper, reconstructor in REMEDIES:
        log: list = []
        with wrapped_integrator(wrapper), outer_ring_log(log):
            result = run(
                folder,
                R0_REMEDIES_M,
                0.0,
                1000,
                wind=False,
                rim_filter=rim_filter,
                leak=leak,
                reconstructor=reconstructor,
            )
        last = np.array(log[-50:])
        row = {
            "remedy": name,
            "state": result.state,
            "frames": result.frames_run,
            "sr_last50": float(np.mean(result.strehl[-50:])),
            "inner_nm": float(last[:, 0].mean()),
            "outer_nm": float(last[:, 1].mean()),
            "full_nm": float(np.mean(result.residual_nm[-50:])),
            "fitting_nm": result.fitting_residual_nm,
        }
        rows.append(row)
        print(f"  {row}", flush=True)
    return rows


def wind_runs(folder: Path) -> list[dict]:
    rows = []
    for r0_m in (0.5, 0.2):
        for seed in (1, 2, 3):
            result = run(folder, r0_m, 0.0, 1000, wind=True, seed=seed)
            closed = slice(result.closed_at, None)
            row = {
                "r0_m": r0_m,
                "seed": seed,
                "state": result.state,
                "reason": result.reason,
                "frames": result.frames_run,
                "sr_mean_closed": float(np.mean(result.strehl[closed])),
                "open_loop_strehl": result.open_loop_strehl,
                "inner_nm": float(np.mean(result.residual_inner_nm[closed])),
                "full_nm": float(np.mean(result.residual_nm[closed])),
            }
            rows.append(row)
            print(f"  {row}", flush=True)
    return rows


def main() -> None:
    import argparse
    import json

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--part", choices=PARTS, action="append", help="run only this part (repeatable)")
    parts = parser.parse_args().part or list(PARTS)
    machine = machine_description()
    work = Path(tempfile.mkdtemp(prefix="benchctl-rim-"))
    os.chdir(work)  # calibrations under this run's own benchctl-data/
    path = RESULTS_DIR / "pupil_rim.json"
    results: dict = {}
    if "diagnosis" in parts:
        results["diagnosis"] = diagnosis = diagnose(work)
        print("Drift direction (static D/r0 = 15, 3 λ/D, no leak, no rim filter)")
        print(
            f"  rim energy fraction {diagnosis['drift_rim_energy_fraction']:.3f}; directions of the space by rim "
            f"energy fraction: {diagnosis['directions_by_rim_fraction']}"
        )
        for state, value in diagnosis["gain_along_drift"].items():
            print(f"  sensor gain along it, {state}: {value:.3f}")
    if "remedies" in parts:
        results["remedies"] = remedies(work)
        print("\nRemedies (non-modulated, r0 = 20 cm frozen, 1000 frames; means of the last 50 frames)\n")
        print(
            format_table(
                results["remedies"],
                [
                    ("remedy", "remedy"),
                    ("state", "state"),
                    ("sr_last50", "SR"),
                    ("inner_nm", "inner nm"),
                    ("outer_nm", "outer nm"),
                    ("full_nm", "full nm"),
                ],
            )
        )
    if "wind" in parts:
        results["wind"] = wind_runs(work)
        print("\nThe default bench with the paper's wind (rim filter 0.95, no leak)\n")
        print(
            format_table(
                results["wind"],
                [
                    ("r0_m", "r0 m"),
                    ("seed", "seed"),
                    ("state", "state"),
                    ("sr_mean_closed", "SR"),
                    ("open_loop_strehl", "open SR"),
                    ("inner_nm", "inner nm"),
                    ("full_nm", "full nm"),
                ],
            )
        )
    # The other parts' sections as they are now (another part may have run meanwhile).
    earlier = json.loads(path.read_text())["results"] if path.is_file() else {}
    earlier.pop("leak_0.01_static_residual_nm_frame_1000", None)
    results = {**earlier, **results}
    out = write_json(
        path,
        "pupil_rim",
        results,
        {"r0_diagnosis_m": R0_DIAGNOSIS_M, "r0_remedies_m": R0_REMEDIES_M, "inner_fraction": INNER},
        machine=machine,
    )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
