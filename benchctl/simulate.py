"""``benchctl simulate``: one frozen turbulent wavefront through the bench's model optics.

A von Kármán screen (r0 at 550 nm, the config's L0) on the preset's pupil grid is sent
through the model PyWFS without modulation and with modulation, and imaged by the science
camera model. Noise-free model images (the twin adds noise, misregistration and latency;
this shows the optics). Writes four PNGs and prints their paths and a one-line summary.

The Strehl ratio is the project's (peak of the PSF over the diffraction-limited peak at
equal flux). The Maréchal estimate exp(−σ²) uses the piston-removed phase rms σ: it
predicts the on-axis intensity, so it matches the peak only while tip/tilt moves the image
by less than a pixel; the tip/tilt-removed rms is printed beside it for the other case.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchctl.optics.units import argparse_type, nm_per_rad, parse_lambda_over_d, parse_length_m, whole_number

DEFAULT_R0_M = 0.06
DEFAULT_MODULATION_LAMBDA_OVER_D = 3.0
SCREEN_OVERSIZE = 4  # screen side / pupil side: keeps the FFT screen's periodicity off the pupil


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="bench config (default: the packaged sim.yaml)")
    parser.add_argument(
        "--r0",
        type=argparse_type(parse_length_m, positive=True, bare_max=1.0),
        default=DEFAULT_R0_M,
        metavar="LENGTH",
        help="Fried parameter at 550 nm: 6cm, 0.06, 60mm (default 6cm)",
    )
    parser.add_argument(
        "--modulation",
        type=argparse_type(parse_lambda_over_d, positive=True),
        metavar="RADIUS",
        help="radius of the modulated image: 3lambda/D or 3 (default: the config's modulation, "
        f"or {DEFAULT_MODULATION_LAMBDA_OVER_D:g} lambda/D when the bench is not modulated)",
    )
    parser.add_argument(
        "--seed", type=whole_number(0), help="seed of the phase screen (default: the config's simulation seed)"
    )
    parser.add_argument("--out", metavar="DIR", type=Path, help="output folder (default: <data_dir>/simulate)")
    parser.add_argument("--force", action="store_true", help="replace the PNGs of an earlier run in that folder")


@dataclass(frozen=True)
class Snapshot:
    """One simulated frame. Phases are rad at the WFS wavelength; frames and PSFs are
    fractions of the pupil flux per pixel.

    ``pupil`` (N, N) bool; ``phase_rad`` (N, N), piston removed, NaN outside the pupil;
    ``frames`` modulation radius (λ/D) → PyWFS frame (F, F); ``psf`` and ``psf_reference``
    (M, M), M = pad·N, ``pad`` px per λ/D; ``rms_rad`` and ``rms_tt_removed_rad`` phase rms
    over the pupil without piston and without piston, tip and tilt.
    """

    pupil: np.ndarray
    phase_rad: np.ndarray
    frames: dict[float, np.ndarray]
    psf: np.ndarray
    psf_reference: np.ndarray
    pad: int
    rms_rad: float
    rms_tt_removed_rad: float
    strehl: float
    d_over_r0: float
    wavelength_m: float

    @property
    def marechal(self) -> float:
        """exp(−σ²) of the piston-removed phase: the on-axis intensity it predicts."""
        return math.exp(-(self.rms_rad**2))

    @property
    def marechal_tt_removed(self) -> float:
        """exp(−σ²) without tip/tilt: the peak wherever the image has moved to."""
        return math.exp(-(self.rms_tt_removed_rad**2))

    def nm(self, rad: float) -> float:
        """Wavefront nm of a phase in rad at the WFS wavelength."""
        return rad * nm_per_rad(self.wavelength_m)


def snapshot(config, simulation, r0_550_m: float, modulation_lambda_over_d: float, seed: int) -> Snapshot:
    """Simulate one frame of the bench ``config`` (a ``BenchConfig``: telescope, L0) on the
    twin's optics (``simulation``: its ``SimulationSettings``; preset, science sampling) at
    r0 (at 550 nm, m), with the screen drawn from ``seed``."""
    from benchctl.optics.phasescreen import phase_screen, r0_at_wavelength
    from benchctl.optics.presets import get_preset
    from benchctl.optics.psf import ImagingModel, strehl_ratio
    from benchctl.optics.pupil import circular_pupil
    from benchctl.optics.pywfs import PyramidWFS
    from benchctl.optics.zernike import zernike_basis

    preset = get_preset(simulation.preset)
    telescope = config.telescope
    n = preset.subpupil_px
    pupil = circular_pupil(n, telescope.central_obstruction)
    r0_m = r0_at_wavelength(r0_550_m, telescope.wavelength_m)
    screen = phase_screen(
        (SCREEN_OVERSIZE * n,) * 2, telescope.diameter_m / n, r0_m, config.loop.L0_m, np.random.default_rng(seed)
    )[:n, :n]
    phase = np.where(pupil, screen - screen[pupil].mean(), 0.0)
    tip_tilt = zernike_basis(n, j_max=3, obstruction=telescope.central_obstruction)
    without_tt = phase - tip_tilt.reconstruct(tip_tilt.project(phase))

    frames = {}
    for radius in (0.0, modulation_lambda_over_d):
        sensor = PyramidWFS(
            n,
            preset.fft_px,
            preset.separation_px,
            modulation_lambda_over_d=radius,
            obstruction=telescope.central_obstruction,
        )
        frames[radius] = sensor.forward(phase)
    # The whole focal plane, not the camera's crop: the seeing halo fits, and the Strehl is
    # then at equal total flux exactly.
    pad = simulation.science.pad_factor
    imaging = ImagingModel(pupil, pad_factor=pad)
    psf = imaging.psf(phase)
    return Snapshot(
        pupil=pupil,
        phase_rad=np.where(pupil, phase, np.nan),
        frames=frames,
        psf=psf,
        psf_reference=imaging.reference,
        pad=pad,
        rms_rad=float(phase[pupil].std()),
        rms_tt_removed_rad=float(without_tt[pupil].std()),
        strehl=strehl_ratio(psf, imaging.reference),
        d_over_r0=telescope.diameter_m / r0_550_m,
        wavelength_m=telescope.wavelength_m,
    )


FIGURES = ("phase.png", "pywfs-unmodulated.png", "pywfs-modulated.png", "psf.png")


def write_figures(shot: Snapshot, out_dir: Path) -> list[Path]:
    """The phase, the two PyWFS frames and the PSF as PNGs in ``out_dir``."""
    from benchctl.plots import save_image

    d_over_r0 = f"D/r0 = {shot.d_over_r0:.1f} at 550 nm"
    paths = [
        save_image(
            out_dir / "phase.png",
            shot.phase_rad,
            f"Turbulent phase, {d_over_r0}\nrms {shot.rms_rad:.3g} rad = {shot.nm(shot.rms_rad):.0f} nm",
            "phase (rad)",
            cmap="RdBu_r",
            symmetric=True,
        )
    ]
    for radius, frame in shot.frames.items():
        name = "pywfs-unmodulated.png" if radius == 0 else "pywfs-modulated.png"
        label = "non-modulated" if radius == 0 else f"modulated {radius:g} λ/D"
        paths.append(
            save_image(
                out_dir / name,
                frame,
                f"PyWFS frame, {label}, {d_over_r0}",
                "fraction of pupil flux per px",
                cmap="gray",
            )
        )
    m = shot.psf.shape[0]
    half = m / 2 / shot.pad
    paths.append(
        save_image(
            out_dir / "psf.png",
            shot.psf / shot.psf_reference.max(),
            f"PSF, {d_over_r0}, SR {shot.strehl:.3f}\nMaréchal exp(−σ²) {shot.marechal:.3f}, "
            f"tip/tilt removed {shot.marechal_tt_removed:.3f}",
            "intensity / diffraction-limited peak",
            cmap="inferno",
            log_floor=1e-5,
            extent=(-half, half, -half, half),
            axis_label="λ/D",
        )
    )
    return paths


def check_outputs(out_dir: Path, force: bool) -> None:
    """Refuse, before any work, a folder that holds this command's PNGs already (unless ``force``)."""
    from benchctl.files import OutputExistsError, check_new

    if out_dir.exists() and not out_dir.is_dir():
        raise NotADirectoryError(f"--out {out_dir}: is a file; give a folder for the PNGs")
    existing = [name for name in FIGURES if (out_dir / name).exists()]
    if existing and not force:
        raise OutputExistsError(
            f"{out_dir}: holds {', '.join(existing)} of an earlier run; choose another --out, "
            "or pass --force to replace them"
        )
    for name in FIGURES:
        check_new(out_dir / name, force=True, what="PNG")


def run(args: argparse.Namespace) -> int:
    from benchctl.config import load_config

    loaded = load_config(args.config)
    config = loaded.config
    simulation = config.simulation
    if simulation is None:  # a real bench's config: simulate it with the twin's defaults
        from drivers.sim.settings import SimulationSettings

        simulation = SimulationSettings(preset=config.preset)
    modulation = args.modulation or simulation.modulation_lambda_over_d or DEFAULT_MODULATION_LAMBDA_OVER_D
    seed = simulation.seed if args.seed is None else args.seed
    out_dir = args.out if args.out is not None else Path(config.data_dir) / "simulate"
    check_outputs(out_dir, args.force)
    shot = snapshot(config, simulation, args.r0, modulation, seed)
    for path in write_figures(shot, out_dir):
        print(path)
    print(
        f"D/r0 {shot.d_over_r0:.2f} at 550 nm (r0 {args.r0 * 100:g} cm, D {config.telescope.diameter_m:g} m); "
        f"phase rms {shot.rms_rad:.4f} rad = {shot.nm(shot.rms_rad):.1f} nm at {shot.wavelength_m * 1e9:.0f} nm "
        f"(tip/tilt removed {shot.rms_tt_removed_rad:.4f} rad = {shot.nm(shot.rms_tt_removed_rad):.1f} nm); "
        f"SR {shot.strehl:.4f}, Maréchal exp(-σ²) {shot.marechal:.4f}"
    )
    return 0
