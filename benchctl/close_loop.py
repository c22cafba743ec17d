"""``benchctl close-loop``: the paper's loop on the bench, recorded as an MCAP session.

Turbulence (frozen-flow layers, r0 at 550 nm) and the wrapped correction are written on the
SLM together, as on the PULPOS bench. On the simulated bench a missing calibration is made
first; on a real bench it must exist. The run ends with a summary (the same fields as
``benchctl replay``) and exit status 0 (completed), 3 (diverged: loop opened, SLM flat),
1 (device fault), or 128 + the signal's number when a signal stopped it: 130 (SIGINT,
Ctrl-C), 143 (SIGTERM), 129 (SIGHUP); the SLM is left flat and the recording finalised with
its end state in every case.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from benchctl.loop.stop import exit_status
from benchctl.networks.symmetry import SYMMETRY_SETS
from benchctl.optics.units import (
    argparse_type,
    number_in,
    parse_frequency_hz,
    parse_length_m,
    parse_list,
    parse_speed_m_s,
    whole_number,
)

EXIT = {"completed": 0, "diverged": 3, "interrupted": 130, "fault": 1}  # interrupted: 128 + signal number


def wind_speeds(text: str) -> list[float]:
    """argparse type of layer wind speeds, ``5,10m/s`` (m/s; 0: frozen), one usage line on bad input."""
    try:
        speeds = parse_list(text, parse_speed_m_s)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if not speeds or any(v < 0 for v in speeds):
        raise argparse.ArgumentTypeError(f"wind speeds must be 0 or more, got {text!r}")
    return speeds


def _every(text: str) -> tuple[str, int]:
    from sessions.decimation import parse_every

    try:
        return parse_every(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _address(text: str) -> tuple[str, int]:
    from sessions.live import parse_address

    try:
        return parse_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--r0",
        type=argparse_type(parse_length_m, positive=True, bare_max=1.0),
        required=True,
        metavar="LENGTH",
        help="Fried parameter at 550 nm: 6cm, 0.06, 60mm (a bare number is metres, "
        "at most 1; above that write the unit)",
    )
    parser.add_argument("--config", metavar="FILE", help="bench config (default: the packaged sim.yaml)")
    parser.add_argument(
        "--reconstructor",
        metavar="NAME",
        help="estimator, an installed reconstructor: linear, truth (simulated bench only) or a "
        "plugin's (default: the config's loop.reconstructor.name)",
    )
    parser.add_argument(
        "--checkpoint",
        type=Path,
        metavar="FILE",
        help="the estimator's model file (default: the config's loop.reconstructor.checkpoint)",
    )
    parser.add_argument(
        "--symmetry-average",
        type=int,
        choices=tuple(SYMMETRY_SETS),
        metavar="K",
        help="network estimator: average its estimate over K of the pyramid's symmetries (1, 2, 4 or 8; "
        "default: the config's loop.reconstructor.symmetry_average)",
    )
    parser.add_argument("--gain", type=number_in(1e-6, 1.0), help="integrator gain (default: the config's)")
    parser.add_argument("--leak", type=number_in(0.0, 0.999), help="integrator leak per frame")
    parser.add_argument(
        "--leak-from-order",
        type=whole_number(1),
        metavar="N",
        help="the leak acts on radial orders N and above, the lower ones integrate without it "
        "(1: every mode; default: the config's loop.leak_from_order)",
    )
    parser.add_argument("--frames", type=whole_number(1), help="frames to run")
    parser.add_argument("--close-at", type=whole_number(0), help="frame at which the loop closes")
    noise = parser.add_mutually_exclusive_group()
    noise.add_argument(
        "--snr", type=number_in(1e-3, 1e6), help="WFS signal-to-noise ratio (paper's definition; simulated bench)"
    )
    noise.add_argument("--mag", type=number_in(-30, 40), help="source magnitude (simulated bench)")
    parser.add_argument(
        "--wind", type=wind_speeds, metavar="SPEEDS", help="layer speeds, e.g. 5,10m/s; 0 = frozen turbulence"
    )
    parser.add_argument(
        "--rate",
        type=argparse_type(parse_frequency_hz, positive=True),
        metavar="FREQ",
        help="loop rate of the turbulence sequence, e.g. 250Hz",
    )
    parser.add_argument(
        "--calibration", type=Path, metavar="FILE", help="calibration file (default: newest matching one)"
    )
    parser.add_argument(
        "--out", type=Path, metavar="FILE", help="recording (default: <data_dir>/recordings/<stamp>.mcap)"
    )
    parser.add_argument("--force", action="store_true", help="replace --out if it exists (once the run is recorded)")
    parser.add_argument(
        "--seed", type=whole_number(0), help="turbulence seed (default: the config's simulation seed or 0)"
    )
    parser.add_argument("--no-record", action="store_true", help="run without recording (and so without plots)")
    parser.add_argument(
        "--no-plots", action="store_true", help="draw no plots beside the recording (default: <recording>.plots/*.png)"
    )
    parser.add_argument(
        "--no-images",
        action="store_true",
        help="record no images (WFS, science, SLM, truth): telemetry, estimate and command only",
    )
    parser.add_argument(
        "--record-every",
        type=_every,
        action="append",
        metavar="TOPIC=N",
        help="record TOPIC every N frames, e.g. /wfs/image=10 (repeatable; over the config's recording.every_frames)",
    )
    parser.add_argument(
        "--live",
        nargs="?",
        const="",
        type=_address,
        metavar="HOST:PORT",
        help="serve the recorded topics to Foxglove while recording (default 127.0.0.1:8765; "
        "needs pip install 'benchctl[live]')",
    )
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    from benchctl.closed_loop_session import LoopRequest, run_session
    from benchctl.report import format_summary, strict_json

    request = LoopRequest(
        r0_550_m=args.r0,
        config=args.config,
        reconstructor=args.reconstructor,
        checkpoint=args.checkpoint,
        symmetry_average=args.symmetry_average,
        gain=args.gain,
        leak=args.leak,
        leak_from_order=args.leak_from_order,
        frames=args.frames,
        close_at=args.close_at,
        snr=args.snr,
        magnitude=args.mag,
        wind_m_s=args.wind,
        rate_hz=args.rate,
        calibration=args.calibration,
        out=args.out,
        seed=args.seed,
        record=not args.no_record,
        record_images=False if args.no_images else None,
        record_every=dict(args.record_every) if args.record_every else None,
        live=args.live,
        force=args.force,
    )
    if args.live is not None:
        import importlib.util

        if args.no_record:
            raise ValueError("--live serves what is recorded; drop --no-record")
        if importlib.util.find_spec("foxglove") is None:
            raise ValueError("--live needs the foxglove-sdk package: pip install -c constraints.txt -e '.[live]'")
    # With --json stdout is the summary object alone; every other line goes to stderr.
    log = (lambda *parts: print(*parts, file=sys.stderr)) if args.json else print
    outcome = run_session(request, log=log, progress=True)
    result = outcome.result
    summary = {**outcome.summary, "recording": str(outcome.path) if outcome.path is not None else None}
    plots = _draw_plots(outcome.path) if outcome.path is not None and not args.no_plots else None
    summary["plots"] = str(plots) if plots is not None else None
    try:
        if args.json:
            print(strict_json(summary))
        else:
            print(format_summary(summary))
        if result.state != "completed":
            slm = (
                f"the SLM could not be flattened ({summary['close_error']}): check it"
                if "close_error" in summary
                else "the SLM was left flat"
            )
            print(
                f"benchctl: error: loop {result.state}: {result.reason}; {slm}"
                + (f"; the recording {outcome.path} is complete up to that frame" if outcome.path else ""),
                file=sys.stderr,
            )
    except OSError:
        pass  # the terminal went away (SIGHUP): the recording holds the summary's data and the end state
    if result.state == "interrupted" and result.signal:
        return exit_status(signal.Signals[result.signal])
    return EXIT[result.state]


def _draw_plots(recording: Path) -> Path | None:
    """The session's figures beside its recording, drawn from the file as ``replay --plots``
    draws them; their folder, or None (and a warning: the run's status is unchanged) where
    the recording cannot be plotted."""
    from sessions.plots import plots_dir_for, title_of, write_session_plots
    from sessions.reader import SessionReader, SessionReadError
    from sessions.series import read_series

    try:
        with SessionReader(recording) as reader:
            series = read_series(reader)
        return write_session_plots(series, plots_dir_for(recording), title_of(reader.metadata, recording))[0].parent
    except (SessionReadError, OSError) as exc:
        print(
            f"benchctl: warning: {recording}: no plots drawn ({exc}); try 'benchctl replay {recording} --plots DIR'",
            file=sys.stderr,
        )
        return None
