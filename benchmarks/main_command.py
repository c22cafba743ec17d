"""The README's main command, `benchctl close-loop --r0 6cm`, as measured: seeds, r0, wind, leak.

    python benchmarks/main_command.py              # every case (about 15 runs of 1000 frames)
    python benchmarks/main_command.py --seeds 1    # one seed per r0
    python benchmarks/main_command.py --checkpoint FILE --out benchmarks/results/main_command_noise.json
                                                   # the same with another network (--checkpoint)

Every run is the packaged `sim` bench as a user gets it (its reconstructor, the shipped GCViT;
its gain, leak, wind and 1000 frames closed at frame 100), through the same session runner as
the command, without recording. Cases:

``default``  r0 = 6, 20 and 50 cm, the config's wind, seeds 1-3: how the plain command ends.
``frozen``   the same at ``--wind 0`` (r0 6 cm at every seed, 20 cm at seed 1): the outer ring
             against the inner pupil, and the last 50 frames against the fitting residual.
``no leak``  r0 = 6 cm with ``--leak 0``, wind and frozen: what the leak holds.
``leak on every mode`` r0 = 6 cm with ``--leak 0.01 --leak-from-order 1``, wind and frozen: the
             loop before the leak was taken off radial orders 1-3.
``symmetries`` r0 = 6 cm with ``--symmetry-average 1`` and ``4``, wind and frozen: the network's
             estimate alone and averaged over four of the pyramid's symmetries (the config's: two).
``snr``      r0 = 10 cm (D/r0 = 15) with ``--snr 1.41`` and ``--snr 0.57``: a dim source.
``modulated`` ``--config sim-modulated --wind 0`` at r0 = 6 cm: the linear 3 λ/D loop, whose
             outer ring the sensor sees less well than the inner pupil.

Columns: how the run ended (and at which frame), mean Strehl open and closed, the integrated
PSF's Strehl, the residual (nm, light-weighted, means over the closed frames) over the full
pupil, the inner pupil (r < 0.9 R) and the outer ring, the ring from the two as
σ_ring² = (W σ_full² − W_in σ_inner²) / (W − W_in) with W the flat pupil's light weights, and
the Maréchal estimates exp(−(2πσ/λ)²) of the full and the inner residual at the science
wavelength beside the measured closed-loop Strehl, and the full one times the core factor: the
peak's loss to the phase varying inside each model pixel, which the light-weighted residual
leaves out (``_ModelGrid.core_factor``). JSON: benchmarks/results/main_command.json.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json


class _ModelGrid:
    """The loop's model-grid view of the config's optics (its SLM modes on the 128 px command
    grid, ``loop.truth.ModelGridTruth``) and a flat wavefront's light weights there, built once
    for every case."""

    def __init__(self, config):
        from benchctl.loop.truth import ModelGridTruth
        from benchctl.optics.presets import get_preset
        from benchctl.optics.pupil import inner_pupil
        from calib.slm_modes import SLMModes

        n = get_preset(config.preset).subpupil_px
        self.modes = SLMModes(128, config.calibration.modes, 128)
        self.truth = ModelGridTruth(self.modes.basis.pupil, n, self.modes)
        self.flat_weight = self.truth.to_model(np.zeros((128, 128), np.float32))[1]
        # W_in / W: the inner pupil's share of a flat wavefront's light.
        self.inner_share = float((self.flat_weight * inner_pupil(n)).sum() / self.flat_weight.sum())

    def ring_nm(self, full_nm: float, inner_nm: float) -> float:
        """The outer ring's residual from the full and inner ones: (W σ_full² − W_in σ_inner²) / (W − W_in)."""
        share = self.inner_share
        return math.sqrt(max(full_nm**2 - share * inner_nm**2, 0.0) / (1 - share))

    def core_factor(self, loaded, r0_cm: float, seed: int, wind_m_s) -> float:
        """How much the phase varying inside each model pixel lowers the PSF's peak once the 209
        modes are corrected: (Σ area·coherence / Σ area)² of the 209-mode fitting residual of the
        run's first screen, coherence = |⟨exp(iφ)⟩| over the command-grid pixels a model pixel
        covers. The light-weighted residual leaves this light out; the science image does not."""
        from benchctl.turbulence import TurbulenceSequence, TurbulenceSpec

        cfg, loop = loaded.config, loaded.config.loop
        speeds = tuple(wind_m_s) if wind_m_s is not None else tuple(loop.wind_speeds_m_s)
        directions = tuple(loop.wind_directions_deg) if wind_m_s is None else (0.0,) * len(speeds)
        spec = TurbulenceSpec(
            r0_550_m=r0_cm / 100,
            wavelength_m=cfg.telescope.wavelength_m,
            diameter_m=cfg.telescope.diameter_m,
            wind_speeds_m_s=speeds,
            wind_directions_deg=directions,
            L0_m=loop.L0_m,
            rate_hz=loop.rate_hz,
            seed=seed,
        )
        truth = self.truth
        phase = TurbulenceSequence(spec).phase(0, 128)
        residual = phase - self.modes.grid_phase(truth.modes(*truth.to_model(phase)))
        _, weight = truth.to_model(residual)
        area = self.flat_weight
        return float((np.sum(np.sqrt(weight * area)) / np.sum(area)) ** 2)


def run_case(
    loaded,
    case: str,
    r0_cm: float,
    seed: int,
    wind_m_s,
    leak,
    leak_from_order,
    wavelength_m: float,
    grid: _ModelGrid,
    checkpoint: Path | None = None,
    snr: float | None = None,
    symmetries: int | None = None,
) -> dict:
    from benchctl.closed_loop_session import LoopRequest, run_session

    config = "sim-modulated" if case == "modulated" else None
    checkpoint = None if config else checkpoint
    request = LoopRequest(
        r0_550_m=r0_cm / 100,
        config=config,
        wind_m_s=wind_m_s,
        leak=leak,
        leak_from_order=leak_from_order,
        seed=seed,
        record=False,
        checkpoint=checkpoint,
        snr=snr,
        symmetry_average=None if config else symmetries,
    )
    started = time.perf_counter()
    outcome = run_session(request, log=lambda *a: None)
    r, s = outcome.result, outcome.summary
    full, inner = s.get("residual_rms_nm_mean_closed"), s.get("residual_inner_rms_nm_mean_closed")
    ring = grid.ring_nm(full, inner) if full is not None and inner is not None else None
    # The last 50 closed frames: where a drifting rim would have got to.
    last = slice(max(r.frames_run - 50, 0), r.frames_run)
    full_last = [x for x in r.residual_nm[last] if x is not None]
    inner_last = [x for x in r.residual_inner_nm[last] if x is not None]
    ring_last = None
    if full_last and inner_last:
        ring_last = grid.ring_nm(float(np.mean(full_last)), float(np.mean(inner_last)))

    def marechal(nm):
        return None if nm is None else math.exp(-((2 * math.pi * nm * 1e-9 / wavelength_m) ** 2))

    core = grid.core_factor(loaded, r0_cm, seed, wind_m_s)

    return {
        "case": case,
        "r0_cm": r0_cm,
        "seed": seed,
        "wind_m_s": wind_m_s,
        "leak": leak,
        "leak_from_order": leak_from_order,
        "snr": snr,
        "symmetry_average": None if config else (symmetries or loaded.config.loop.reconstructor.symmetry_average),
        "config": config or "sim",
        "reconstructor": s.get("reconstructor"),
        "state": r.state,
        "reason": r.reason,
        "frames_run": r.frames_run,
        "strehl_open": s.get("strehl_mean_open"),
        "strehl_closed": s.get("strehl_mean_closed"),
        "strehl_integrated": s.get("strehl_integrated"),
        "residual_full_nm": full,
        "residual_inner_nm": inner,
        "residual_ring_nm": ring,
        "residual_full_last50_nm": float(np.mean(full_last)) if full_last else None,
        "residual_inner_last50_nm": float(np.mean(inner_last)) if inner_last else None,
        "residual_ring_last50_nm": ring_last,
        "open_loop_nm": s.get("open_loop_residual_nm"),
        "fitting_nm": r.fitting_residual_nm,
        "marechal_full": marechal(full),
        "marechal_inner": marechal(inner),
        "core_factor": core,
        "marechal_full_core": None if full is None else marechal(full) * core,
        "loop_rate_hz": s.get("loop_rate_hz"),
        "wall_s": time.perf_counter() - started,
    }


Case = tuple[str, float, int, list[float] | None, tuple[float, int] | None, float | None, int | None]


def cases(seeds: list[int]) -> list[Case]:
    """(case, r0 cm, seed, wind (None: the config's), (leak, its first radial order) (None: the
    config's), SNR (None: noiseless), symmetry average (None: the config's))."""
    out: list[Case] = [("default", r0, seed, None, None, None, None) for r0 in (6.0, 20.0, 50.0) for seed in seeds]
    out += [("frozen", 6.0, seed, [0.0], None, None, None) for seed in seeds]
    out += [("frozen", 20.0, 1, [0.0], None, None, None)]
    out += [("no leak", 6.0, 1, wind, (0.0, 1), None, None) for wind in (None, [0.0])]
    out += [("leak on every mode", 6.0, 1, wind, (0.01, 1), None, None) for wind in (None, [0.0])]
    out += [("symmetries", 6.0, 1, wind, None, None, k) for k in (1, 4) for wind in (None, [0.0])]
    out += [("snr", 10.0, 1, None, None, snr, None) for snr in (1.41, 0.57)]
    out += [("modulated", 6.0, 1, [0.0], None, None, None)]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "main_command.json")
    parser.add_argument(
        "--checkpoint", type=Path, help="the sim bench's network from this file instead of the shipped one"
    )
    args = parser.parse_args(argv)
    from benchctl.config import load_config

    loaded = load_config(None)
    config = loaded.config
    wavelength_m = config.telescope.wavelength_m
    grid = _ModelGrid(config)
    machine = machine_description(["torch"])
    rows = []
    out = args.out.resolve()
    checkpoint = args.checkpoint.resolve() if args.checkpoint else None
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)  # the calibration goes under this run's own benchctl-data/
        todo = cases(args.seeds)
        for n, (case, r0, seed, wind, leak, snr, symmetries) in enumerate(todo, 1):
            leak_rate, leak_from_order = leak if leak is not None else (None, None)
            rows.append(
                run_case(
                    loaded,
                    case,
                    r0,
                    seed,
                    wind,
                    leak_rate,
                    leak_from_order,
                    wavelength_m,
                    grid,
                    checkpoint,
                    snr,
                    symmetries,
                )
            )
            r = rows[-1]
            print(
                f"  [{n}/{len(todo)}] {case} r0 {r0:g} cm seed {seed}: {r['state']} at {r['frames_run']}, "
                f"SR {r['strehl_closed']}, full {r['residual_full_nm']} nm ({r['wall_s']:.0f} s)",
                flush=True,
            )
    columns = [
        ("case", "case"),
        ("r0_cm", "r0 cm"),
        ("seed", "seed"),
        ("state", "end"),
        ("frames_run", "frames"),
        ("strehl_open", "SR open"),
        ("strehl_closed", "SR closed"),
        ("strehl_integrated", "SR integrated"),
        ("residual_full_nm", "full nm"),
        ("residual_full_last50_nm", "full nm (last 50)"),
        ("fitting_nm", "fitting nm"),
        ("residual_inner_nm", "inner nm"),
        ("residual_ring_last50_nm", "ring nm (last 50)"),
        ("marechal_full", "Maréchal full"),
        ("marechal_inner", "Maréchal inner"),
        ("marechal_full_core", "Maréchal full x core"),
        ("loop_rate_hz", "frames/s"),
    ]
    print(format_table(rows, columns))
    settings = {
        "seeds": args.seeds,
        "wavelength_m": wavelength_m,
        "inner_light_fraction": grid.inner_share,
        "config_leak": config.loop.leak,
        "config_leak_from_order": config.loop.leak_from_order,
        "config_symmetry_average": config.loop.reconstructor.symmetry_average,
        "checkpoint": None if checkpoint is None else str(args.checkpoint),
    }
    write_json(out, "main_command", rows, settings, machine=machine)
    print(f"written: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
