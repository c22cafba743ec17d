"""Why the linear loop's pupil rim drifts, and what the remedies cost (README, "Pupil rim").

    python benchmarks/pupil_rim.py

Compact preset, sim bench, linear reconstructor, gain 0.5, closed at frame 100.

1. Diagnosis (static D/r0 = 15, 3 λ/D, no leak, 400 frames): the drift direction d (the
   command's change over the last 100 frames, normalised) and where its phase lies on the
   command grid; how many directions of the 209-mode space hold > 80, 90 and 95 % of their
   phase energy in the outer 5 % of the radius; the sensor's gain along d (d · Δestimate / Δcommand, push-pull
   of 0.05 rad along d) around the open-loop state, frames 150 and 399, and with the
   turbulence removed; the estimate along d.
2. Remedies: static (400 frames; SR over the last 50, full-pupil residual at the end) and with
   the paper's wind (5 λ/D, SNR 9.04, 1000 frames; mean SR over frames 100 … end): no leak,
   leak 0.01 (the sim default), the rim directions (> 95 % or > 80 % rim energy) projected out
   of the reconstructor, and a leak of 0.05 on the > 80 % directions only.

The remedies are experiments: they replace the reconstructor (or wrap the integrator) that
``run_session`` builds, here only. JSON: benchmarks/results/pupil_rim.json.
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

RIM_EDGE = 0.95  # outer 5 % of the pupil radius: the partly lit ring of compact model pixels
R0_M = 0.1  # D/r0 = 15


def rim_directions(fraction: float) -> np.ndarray:
    """(209, k) orthonormal coefficient directions holding more than ``fraction`` of their
    phase energy at r >= RIM_EDGE on the command grid (eigenvectors of the rim energy)."""
    from calib.slm_modes import SLMModes

    basis = SLMModes(560, 209).basis
    g = basis.pupil.shape[0]
    yy, xx = np.mgrid[:g, :g]
    r = np.hypot(yy - (g - 1) / 2, xx - (g - 1) / 2)[basis.pupil] / (g / 2)
    z = basis.matrix
    energy, vectors = np.linalg.eigh((z * (r >= RIM_EDGE)[:, None]).T @ z / basis.n_valid)
    return vectors[:, energy > fraction]


@contextmanager
def remedy(name: str):
    """Install one remedy into the session's reconstructor and integrator for the block."""
    import benchctl.closed_loop_session as session
    import benchctl.loop.controller as controller
    from benchctl.reconstructors import LinearReconstructor

    make, update = session.make_reconstructor, controller.Integrator.update
    if name.startswith("remove"):
        v = rim_directions(float(name.split()[-1]))
        keep = np.eye(209) - v @ v.T
        session.make_reconstructor = lambda name, ctx: LinearReconstructor(
            (keep @ make(name, ctx).matrix).astype(np.float32)
        )
    elif name.startswith("rim leak"):
        v = rim_directions(0.8)
        rim = (v @ v.T).astype(np.float32)

        def leaky(self, estimate):
            command = update(self, estimate)
            command -= 0.05 * (rim @ command)
            return command

        controller.Integrator.update = leaky
    try:
        yield
    finally:
        session.make_reconstructor, controller.Integrator.update = make, update


def config(folder: Path, modulation: float) -> Path:
    from importlib.resources import files

    import yaml

    cfg = yaml.safe_load((files("benchctl") / "configs" / "sim.yaml").read_text())
    cfg["simulation"]["modulation_lambda_over_d"] = modulation
    path = folder / f"sim-mod{modulation:g}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def run(folder: Path, modulation: float, leak: float, frames: int, wind: bool):
    from benchctl.closed_loop_session import LoopRequest, run_session

    request = LoopRequest(
        r0_550_m=R0_M,
        config=config(folder, modulation),
        frames=frames,
        close_at=100,
        gain=0.5,
        leak=leak,
        wind_m_s=None if wind else [0.0, 0.0],
        snr=9.04 if wind else None,
        record=False,
    )
    return run_session(request, log=lambda *a: None).result


def diagnose(folder: Path) -> dict:
    """Run the no-leak static loop and probe the sensor along its drift direction at the end."""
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
            return float(
                d
                @ (estimate(command + delta * d, turbulence) - estimate(command - delta * d, turbulence))
                / (2 * delta)
            )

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
        found["drift_rim_energy_fraction"] = float(energy[r[inside] >= RIM_EDGE].sum() / energy.sum())
        return result

    executor.LoopExecutor.run = probed
    try:
        run(folder, 3.0, 0.0, 400, wind=False)
    finally:
        executor.LoopExecutor.run = run_loop
    found["directions_by_rim_fraction"] = {f"> {f:g}": int(rim_directions(f).shape[1]) for f in (0.8, 0.9, 0.95)}
    return found


def main() -> None:
    machine = machine_description()
    work = Path(tempfile.mkdtemp(prefix="benchctl-rim-"))
    os.chdir(work)  # calibrations under this run's own benchctl-data/
    diagnosis = diagnose(work)
    print("Drift direction (static D/r0 = 15, 3 λ/D, no leak)")
    print(
        f"  rim energy fraction {diagnosis['drift_rim_energy_fraction']:.3f}; directions of the space by rim "
        f"energy fraction: {diagnosis['directions_by_rim_fraction']}"
    )
    for state, value in diagnosis["gain_along_drift"].items():
        print(f"  sensor gain along it, {state}: {value:.3f}")
    for state, value in diagnosis["estimate_along_drift_rad"].items():
        print(f"  estimate along it, {state}: {value:+.3f} rad")

    cases = [
        ("no leak", 0.0),
        ("leak 0.01", 0.01),
        ("remove 0.95", 0.0),
        ("remove 0.95", 0.01),
        ("remove 0.8", 0.0),
        ("rim leak 0.05", 0.0),
    ]
    rows = []
    for name, leak in cases:
        row = {"remedy": name, "leak": leak}
        with remedy(name):
            static = run(work, 3.0, leak, 400, wind=False)
            row.update(
                static_sr_last50=float(np.mean(static.strehl[-50:])), static_residual_nm_end=static.residual_nm[-1]
            )
            if name in ("no leak", "leak 0.01", "remove 0.95"):
                windy = run(work, 5.0, leak, 1000, wind=True)
                row.update(
                    wind_sr_mean=float(np.mean(windy.strehl[100:])),
                    wind_state=windy.state,
                    wind_frames=windy.frames_run,
                )
        rows.append(row)
        print(f"  {name}, leak {leak}: {row}", flush=True)
    long = run(work, 3.0, 0.01, 1000, wind=False)
    print(
        "\nRemedies (static: 400 frames, SR of the last 50, residual at the end; wind: 5 λ/D, SNR 9.04, "
        "mean SR of frames 100 … end)\n"
    )
    print(
        format_table(
            rows,
            [
                ("remedy", "remedy"),
                ("leak", "leak"),
                ("static_sr_last50", "static SR"),
                ("static_residual_nm_end", "residual nm"),
                ("wind_sr_mean", "wind SR"),
                ("wind_state", "wind state"),
                ("wind_frames", "frames"),
            ],
        )
    )
    print(f"\nleak 0.01, static, frame 1000: residual {long.residual_nm[-1]:.1f} nm")
    results = {
        "diagnosis": diagnosis,
        "remedies": rows,
        "leak_0.01_static_residual_nm_frame_1000": long.residual_nm[-1],
    }
    path = write_json(
        RESULTS_DIR / "pupil_rim.json", "pupil_rim", results, {"r0_m": R0_M, "rim_edge": RIM_EDGE}, machine=machine
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
