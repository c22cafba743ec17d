"""PyWFS forward-model time per frame: benchctl (numpy and torch, CPU) beside HCIPy and OOPAO
on the same geometry.

    python benchmarks/pywfs.py            # full run (< 5 min on a 2-core machine)
    python benchmarks/pywfs.py --quick    # fewer repeats, shorter loops

Rows: preset (compact N = 40, M = 160; paper N = 68, M = 268) × modulation (0, 3, 5, 12 λ/D)
× batch (1, 64). Columns: milliseconds per frame (median of repeats after a warm-up), and
HCIPy's time over the faster of ours. What each code computes per frame:

* benchctl: ``PyramidWFS.forward`` of a float32 phase batch → float32 detector frames (the
  four-pupil crop), K modulation points as one batch; torch on CPU under inference_mode.
* HCIPy: ``PyramidWavefrontSensorOptics.forward`` of one ``Wavefront`` and its ``.power``
  (float64); modulated: ``ModulatedPyramidWavefrontSensorOptics`` with the same K points,
  the mean power of the K wavefronts. HCIPy has no batch: batch 64 is a loop (timed over a
  few frames, per frame).
* OOPAO (if importable): ``Pyramid.wfs_measure(phase, integrate=False)`` (float64, full
  M × M raw frame); batch 64 is OOPAO's own phase-cube path. OOPAO is not a benchctl
  dependency: install it (``pip install oopao``, e.g. in a venv with
  ``--system-site-packages``) and run this script with that interpreter.

The JSON (benchmarks/results/pywfs.json) holds the machine description, every timing with
its repeat count, and the table.

On a shared machine use ``--threads 1``: with the libraries' default of one thread per core,
any other load makes a multi-threaded BLAS/OpenMP call wait for a descheduled thread (seen
here as ~24 ms stalls on sub-millisecond calls); one thread per code gives steady numbers and
is what a 2-core bench loop should use for this small-matrix work anyway.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import os
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, time_call, write_json

np = None  # numpy, imported in main() after --threads has set the thread variables

MODULATIONS = (0.0, 3.0, 5.0, 12.0)
BATCHES = (1, 64)


@functools.cache
def _ours(preset, modulation: float):
    from benchctl.optics.pywfs import PyramidWFS

    return PyramidWFS(
        preset.subpupil_px, preset.fft_px, separation_px=preset.separation_px, modulation_lambda_over_d=modulation
    )


@functools.cache
def _hcipy_forward(preset, modulation: float, n_points: int):
    """A callable phase (N, N) → frame, or None with the reason if HCIPy is not available."""
    try:
        import hcipy
    except Exception as exc:
        return None, f"hcipy not importable: {exc}"
    n, m = preset.subpupil_px, preset.fft_px
    pupil_grid = hcipy.make_pupil_grid(n, 1.0)
    output_grid = hcipy.make_pupil_grid(preset.frame_px, preset.frame_px / n)
    optics = hcipy.PyramidWavefrontSensorOptics(
        pupil_grid, output_grid, separation=preset.separation_px / n, pupil_diameter=1.0, wavelength_0=1.0, q=m / n
    )
    if modulation:
        optics = hcipy.ModulatedPyramidWavefrontSensorOptics(optics, modulation, num_steps=n_points)
    from benchctl.optics.pupil import circular_pupil

    amplitude = circular_pupil(n).ravel().astype(float)

    def forward(phase):
        wf = hcipy.Wavefront(hcipy.Field(amplitude * np.exp(1j * phase.ravel()), pupil_grid), 1.0)
        out = optics.forward(wf)
        if isinstance(out, list):
            return sum(w.power for w in out) / len(out)
        return out.power

    return forward, None


@functools.cache
def _oopao_sensor(preset, modulation: float, n_points: int):
    """OOPAO Pyramid on the same geometry (pupils touching, M px FFT, 4-pixel-centred mask)."""
    try:
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from OOPAO.Pyramid import Pyramid
            from OOPAO.Source import Source
            from OOPAO.Telescope import Telescope

            n, m = preset.subpupil_px, preset.fft_px
            tel = Telescope(resolution=n, diameter=1.5, samplingTime=1 / 250, centralObstruction=0)
            ngs = Source(optBand="V", magnitude=0)
            ngs * tel
            wfs = Pyramid(
                nSubap=n,
                telescope=tel,
                modulation=modulation,
                lightRatio=0.1,
                n_pix_separation=preset.separation_px - n,
                n_pix_edge=(m - 2 * n) // 2,
                psfCentering=True,
                postProcessing="fullFrame",
                nTheta_user_defined=n_points if modulation else None,
            )
    except Exception as exc:
        return None, f"oopao not usable: {type(exc).__name__}: {exc}"
    if wfs.resolution != preset.fft_px:
        return None, f"oopao geometry mismatch: FFT {wfs.resolution} px"
    return wfs, None


def _settings(args):
    return dict(repeats=3 if args.quick else 7, min_time_s=0.05 if args.quick else 0.2)


def _phases(preset, batch: int):
    rng = np.random.default_rng(0)
    return (rng.standard_normal((batch, preset.subpupil_px, preset.subpupil_px)) * 0.5).astype(np.float32)


def _time_numpy(preset, modulation, batch, args):
    wfs, phase = _ours(preset, modulation), _phases(preset, batch)
    t = time_call(lambda: wfs.forward(phase), **_settings(args))
    return 1e3 * t["median_s"] / batch, t


def _time_torch(preset, modulation, batch, args):
    import torch

    wfs, phase = _ours(preset, modulation), torch.from_numpy(_phases(preset, batch))
    with torch.inference_mode():
        t = time_call(lambda: wfs.forward(phase), **_settings(args))
    return 1e3 * t["median_s"] / batch, t


def _time_hcipy(preset, modulation, batch, args):
    forward, why = _hcipy_forward(preset, modulation, _ours(preset, modulation).modulation_points)
    if forward is None:
        return None, {"note": why}
    frames = _phases(preset, min(batch, 2 if args.quick else 8)).astype(np.float64)  # loop, per frame
    settings = _settings(args)
    t = time_call(
        lambda: [forward(p) for p in frames],
        repeats=max(1, settings["repeats"] - 2),
        min_time_s=settings["min_time_s"],
        max_time_s=5.0 if args.quick else 15.0,
    )
    return 1e3 * t["median_s"] / len(frames), {**t, "frames_timed": len(frames)}


def _time_oopao(preset, modulation, batch, args):
    wfs, why = _oopao_sensor(preset, modulation, _ours(preset, modulation).modulation_points)
    if wfs is None:
        return None, {"note": why}
    frames = _phases(preset, min(batch, 2 if args.quick else 16)).astype(np.float64)
    if batch == 1:
        call = lambda: wfs.wfs_measure(phase_in=frames[0], integrate=False)  # noqa: E731
    else:  # OOPAO's own batched path: a (N, N, n) phase cube
        cube = np.ascontiguousarray(np.moveaxis(frames, 0, -1))
        call = lambda: wfs.wfs_measure(phase_in=cube, integrate=False)  # noqa: E731
    settings = _settings(args)
    with contextlib.redirect_stdout(io.StringIO()):
        t = time_call(
            call,
            repeats=max(1, settings["repeats"] - 2),
            min_time_s=settings["min_time_s"],
            max_time_s=5.0 if args.quick else 15.0,
        )
    return 1e3 * t["median_s"] / len(frames), {**t, "frames_timed": len(frames), "modulation_points": wfs.nTheta}


BACKENDS = {"numpy": _time_numpy, "torch": _time_torch, "hcipy": _time_hcipy, "oopao": _time_oopao}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and shorter HCIPy/OOPAO loops")
    parser.add_argument("--presets", nargs="+", default=["compact", "paper"])
    parser.add_argument("--no-hcipy", action="store_true")
    parser.add_argument("--no-oopao", action="store_true")
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="threads for BLAS/OpenMP/torch (default: the libraries' own, all cores)",
    )
    parser.add_argument("--output", default=str(RESULTS_DIR / "pywfs.json"))
    args = parser.parse_args(argv)
    if args.threads:
        for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
            os.environ[name] = str(args.threads)
    global np
    import numpy as np

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)

    from benchctl.optics.presets import get_preset

    machine = machine_description(("hcipy", "OOPAO"))
    print(
        f"# {machine['cpu_model']}, {machine['usable_cores']} cores usable, {machine['memory_gib']} GiB; "
        f"python {machine['python']}, numpy {machine['packages']['numpy']}, torch {machine['packages']['torch']} "
        f"({machine['threads'].get('torch_num_threads')} threads); load {machine['load_average_1_5_15_min']}"
    )
    cases = [
        (get_preset(name), modulation, batch)
        for name in args.presets
        for modulation in MODULATIONS
        for batch in BATCHES
    ]
    rows = [
        {
            "preset": p.name,
            "N": p.subpupil_px,
            "M": p.fft_px,
            "modulation_lambda_over_d": mod,
            "modulation_points": _ours(p, mod).modulation_points,
            "batch": batch,
        }
        for p, mod, batch in cases
    ]
    skip = {"hcipy": args.no_hcipy, "oopao": args.no_oopao}
    # One code at a time over all cases: switching between OpenBLAS (numpy, HCIPy) and OpenMP
    # (torch) thread pools call by call makes each wait on the other's spinning threads.
    for backend, timer in BACKENDS.items():
        for (preset, modulation, batch), row in zip(cases, rows, strict=True):
            if skip.get(backend):
                ms, info = None, {"note": f"{backend} skipped (--no-{backend})"}
            else:
                ms, info = timer(preset, modulation, batch, args)
            row[f"{backend}_ms"] = ms
            row[f"{backend}_timing"] = info
            if info.get("note"):
                row[f"{backend}_note"] = info["note"]
            print(
                f"  {backend:6s} {preset.name:8s} mod {modulation:4.0f} batch {batch:3d}: "
                f"{'—' if ms is None else f'{ms:.3f} ms'}",
                flush=True,
            )
        time.sleep(0.5)
    for row in rows:
        best = min(row["numpy_ms"], row["torch_ms"])
        row["hcipy_over_ours"] = row["hcipy_ms"] / best if row["hcipy_ms"] else None
        row["oopao_over_ours"] = row["oopao_ms"] / best if row["oopao_ms"] else None

    notes = sorted({row[k] for row in rows for k in ("hcipy_note", "oopao_note") if row.get(k)})
    columns = [
        ("preset", "preset"),
        ("modulation_lambda_over_d", "mod λ/D"),
        ("modulation_points", "K"),
        ("batch", "batch"),
        ("numpy_ms", "numpy ms"),
        ("torch_ms", "torch ms"),
        ("hcipy_ms", "hcipy ms"),
        ("oopao_ms", "oopao ms"),
        ("hcipy_over_ours", "hcipy/ours"),
        ("oopao_over_ours", "oopao/ours"),
    ]
    table = format_table(rows, columns)
    print()
    print("PyWFS forward model, milliseconds per frame (median); ratio = other code / faster of numpy, torch")
    print(table)
    for note in notes:
        print(f"note: {note}")
    settings = {
        "quick": args.quick,
        "presets": args.presets,
        "threads": args.threads,
        "modulations_lambda_over_d": MODULATIONS,
        "batches": BATCHES,
        "load_average_at_end": [round(x, 2) for x in os.getloadavg()],
        "table": table,
        "notes": notes,
    }
    path = write_json(args.output, "pywfs_forward", rows, settings=settings, machine=machine)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
