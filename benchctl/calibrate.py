"""``benchctl calibrate``: dark, reference, pupil registration and push-pull interaction matrix
on the bench of a config (the simulated twin by default), written as one calibration file."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from benchctl.optics.units import argparse_type, parse_phase_rad, whole_number


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="bench config (default: the packaged sim.yaml)")
    parser.add_argument(
        "--modes", type=whole_number(1), help="Noll modes j = 2 .. modes+1 (default: the config's, 209)"
    )
    parser.add_argument(
        "--amplitude",
        type=argparse_type(parse_phase_rad, positive=True),
        metavar="PHASE",
        help="push-pull amplitude per mode: 0.1rad, 0.1 (default: the config's)",
    )
    parser.add_argument("--averages", type=whole_number(1), help="frames averaged per push and per pull")
    parser.add_argument(
        "--out", type=Path, metavar="FILE", help="calibration file (default: <data_dir>/calibrations/<id>.npz)"
    )
    parser.add_argument("--force", action="store_true", help="replace --out (and its plots) if it exists")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")


def progress_bar(total: int, desc: str):
    from benchctl.progress import Progress

    return Progress(total, desc, unit="mode")


def plots_folder(path: Path) -> Path:
    """Where the plots of the calibration file ``path`` go."""
    return path.parent / f"{path.stem}-plots"


def calibrate_bench(
    loaded, out: Path | None = None, plots: bool = True, log=print, force: bool = False, **overrides
) -> Path:
    """Calibrate the bench of ``loaded`` and save the file; returns its path. ``out`` (and its
    plots folder) is checked before the calibration starts: an existing file is refused
    unless ``force``."""
    from benchctl.calibration_store import calibrations_dir, plan_from_config
    from benchctl.config import open_bench
    from benchctl.files import OutputExistsError, check_new
    from calib.procedure import calibrate

    plan = plan_from_config(loaded, **overrides)
    if plan.n_modes > plan.preset.n_modes * 4:
        raise ValueError(f"--modes {plan.n_modes} is more than the {plan.preset.name} preset's pupil can carry")
    if out is not None:
        if out.suffix != ".npz":
            raise ValueError(f"--out {out}: a calibration file is an .npz; give a name ending in .npz")
        check_new(out, force, "calibration file")
        if plots and plots_folder(out).exists() and not force:
            raise OutputExistsError(
                f"{plots_folder(out)}: exists (the plots of {out}); choose another --out, "
                "pass --no-plots, or --force to replace them"
            )
    started = time.perf_counter()
    with open_bench(loaded) as bench:
        cal = calibrate(bench, plan, progress=lambda n: progress_bar(n, "push-pull"), log=log)
    path = out or calibrations_dir(loaded) / f"{cal.id}.npz"
    cal.save(path, force=force)
    m = cal.metadata
    log(f"calibration written to {path}")
    log(
        f"  valid pixels {m['n_valid']}, modes {m['n_modes']} ({m['modes_kept']} kept, {m['method']}), "
        f"condition number {m['condition_number']:.1f}, {time.perf_counter() - started:.1f} s"
    )
    if plots:
        from benchctl.calibration_plots import write_calibration_plots

        for p in write_calibration_plots(cal, plots_folder(path)):
            log(f"  plot {p}")
    return path


def run(args: argparse.Namespace) -> int:
    from benchctl.config import load_config

    loaded = load_config(args.config)
    for warning in loaded.warnings:
        print(f"benchctl: warning: {warning}")
    calibrate_bench(
        loaded,
        args.out,
        plots=not args.no_plots,
        n_modes=args.modes,
        amplitude_rad=args.amplitude,
        averages=args.averages,
        force=args.force,
    )
    return 0
