"""``benchctl calibrate``: dark, reference, pupil registration and push-pull interaction matrix
on the bench of a config (the simulated twin by default), written as one calibration file."""

from __future__ import annotations

import argparse
from pathlib import Path

from benchctl.calibration_store import calibrate_bench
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
