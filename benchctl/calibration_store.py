"""Where calibrations live (``<data_dir>/calibrations/``), how the right one is found for a
bench, the plan a bench config implies, and making a new one."""

from __future__ import annotations

import math
import time
from pathlib import Path

from benchctl.optics.presets import get_preset
from calib.calibration_file import CalibrationError, check_compatible, load_calibration
from calib.procedure import CalibrationPlan


def data_dir(loaded) -> Path:
    """The config's data folder, relative to the working directory (never inside the package)."""
    return Path.cwd() / loaded.config.data_dir


def calibrations_dir(loaded) -> Path:
    return data_dir(loaded) / "calibrations"


def plan_from_config(loaded, **overrides) -> CalibrationPlan:
    """The calibration plan of a loaded bench config; ``overrides`` (not None) replace config values."""
    cfg = loaded.config
    c = cfg.calibration
    values = dict(
        n_modes=c.modes,
        amplitude_rad=c.amplitude_rad,
        averages=c.averages,
        settle_frames=c.settle_frames,
        method=c.method,
        rcond=c.rcond,
        tikhonov_alpha=c.tikhonov_alpha,
    )
    values.update({k: v for k, v in overrides.items() if v is not None})
    # The registration template needs the sensor's modulation: the twin's is in its
    # simulation section; the real PULPOS pyramid is not modulated.
    simulation = loaded.config.simulation
    modulation = simulation.modulation_lambda_over_d if simulation is not None else 0.0
    return CalibrationPlan(
        preset=get_preset(cfg.preset),
        wavelength_m=cfg.telescope.wavelength_m,
        template_modulation_lambda_over_d=modulation,
        config_hash=loaded.hash,
        **values,
    )


def _same_plan(recorded: dict, plan: CalibrationPlan | None) -> bool:
    """A calibration made with other calibration settings (modes, amplitude, averages,
    inversion) is not the one the config asks for, even on the same bench."""
    if plan is None:
        return True
    keys = (
        "n_modes",
        "amplitude_rad",
        "averages",
        "settle_frames",
        "method",
        "rcond",
        "tikhonov_alpha",
        "mode_grid_px",
    )
    return all(recorded.get(k) == getattr(plan, k) for k in keys)


def find_calibration(loaded, geometry: dict, plan: CalibrationPlan | None = None, warn=None):
    """The newest calibration under the data folder made with this config (same hash) and
    geometry, and, given ``plan``, with the same calibration settings; or None. A damaged file
    is skipped, with one line to ``warn`` naming it and its problem (a valid calibration
    beside it is still found)."""
    folder = calibrations_dir(loaded)
    if not folder.is_dir():
        return None

    def newest_first(path: Path) -> float:
        try:
            return path.stat().st_mtime
        except OSError:  # removed meanwhile: load_calibration will say so
            return 0.0

    for path in sorted(folder.glob("*.npz"), key=newest_first, reverse=True):
        if path.name.startswith("."):
            continue  # a temporary file of a calibration being written (benchctl.files.atomic_output)
        try:
            cal = load_calibration(path)
        except CalibrationError as exc:
            if warn is not None:
                warn(f"benchctl: warning: skipping a damaged calibration: {exc}")
            continue
        if (
            cal.metadata.get("config_hash") == loaded.hash
            and not check_compatible(cal, geometry)
            and _same_plan(cal.metadata.get("plan", {}), plan)
        ):
            return path
    return None


def check_made_for(cal, loaded, plan: CalibrationPlan) -> tuple[list[str], list[str]]:
    """(refusals, warnings) for using ``cal`` on the bench of ``loaded``: a calibration made
    with another sensor modulation is wrong for this one (its interaction matrix and
    registration template are another sensor's); one made on another config (other hash) may
    fit, so it is only a warning."""
    recorded = cal.metadata.get("template_modulation_lambda_over_d")
    refusals, warnings = [], []
    if isinstance(recorded, (int, float)) and not math.isclose(
        recorded, plan.template_modulation_lambda_over_d, abs_tol=1e-9
    ):
        refusals.append(
            f"it was made with a {recorded:g} lambda/D modulated sensor, this bench's is "
            f"{plan.template_modulation_lambda_over_d:g} lambda/D"
        )
    made_on = cal.metadata.get("config_hash")
    if made_on != loaded.hash:
        warnings.append(
            f"it was made on another bench config (hash {str(made_on)[:12]}, this one "
            f"{loaded.hash[:12]}); check it is meant for this bench"
        )
    return refusals, warnings


def progress_bar(total: int, desc: str):
    """The calibration's bar over ``total`` modes (calib.procedure.calibrate's ``progress``)."""
    from benchctl.progress import Progress

    return Progress(total, desc, unit="mode")


def plots_folder(path: Path) -> Path:
    """Where the plots of the calibration file ``path`` go."""
    return path.parent / f"{path.stem}-plots"


def calibrate_bench(
    loaded, out: Path | None = None, plots: bool = True, log=print, force: bool = False, bench=None, **overrides
) -> Path:
    """Calibrate the bench of ``loaded`` (``bench``: that bench already opened; else it is
    opened here) and save the file under the data folder (or ``out``); returns its path.
    ``out`` (and its plots folder) is checked before the calibration starts: an existing file
    is refused unless ``force``. ``overrides`` (not None) replace the config's calibration settings."""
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
    if bench is None:
        from benchctl.config import open_bench

        with open_bench(loaded) as opened:
            cal = calibrate(opened, plan, progress=lambda n: progress_bar(n, "push-pull"), log=log)
    else:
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
