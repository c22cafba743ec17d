"""``benchctl drivers check [--config FILE] [--json]``: open every device of a bench config
and exercise it, before trusting the bench with a calibration.

SLM: opens (flat), writes a test pattern (one wave of tilt across the pupil) and a flat,
timing each write; reads its temperature where the driver can. Cameras: grab ``--frames``
frames each, reporting the host frame rate, the rate the device timestamps give, dropped
frames (gaps in the frame ids), timeouts, the pixel range and saturated pixels. With the SLM
and the WFS camera both working, the WFS image is compared with the SLM flat and with the
pattern: the pattern must change it far more than two flat frames differ. A device that
fails is reported with its one-line error and the others are still checked; the SLM is left
flat and every device closed whatever happened. Exit status 0 when everything passed, 1
otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from benchctl.optics.units import argparse_type, parse_time_s, whole_number

SUMMARY = "open each device of a bench config, grab frames, write the SLM; report as a table"
DESCRIPTION = (
    "Open every device of a bench config and exercise it: grab frames from each camera, write a tilt and a "
    "flat on the SLM, check that the tilt moves the WFS image. Prints frame rates, dropped frames, timestamps, "
    "temperature and errors as a table (or JSON); leaves the SLM flat. Exit status 1 if any check failed."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="bench config (default: the packaged sim.yaml)")
    parser.add_argument("--frames", type=whole_number(2), default=20, help="frames grabbed per camera (default 20)")
    parser.add_argument(
        "--timeout",
        type=argparse_type(parse_time_s, positive=True),
        default=1.0,
        metavar="TIME",
        help="wait per frame, e.g. 1s, 200ms (default 1 s)",
    )
    parser.add_argument("--json", action="store_true", help="print the report as one JSON object")


def run(args: argparse.Namespace) -> int:
    from benchctl.config import load_config, open_bench

    loaded = load_config(args.config)
    for warning in loaded.warnings:
        print(f"benchctl: warning: {warning}", file=sys.stderr)
    bench = open_bench(loaded)
    drivers = {role: device.driver for role, device in loaded.config.devices().items()}
    report = check_bench(bench, drivers, args.frames, args.timeout)
    report["config"] = loaded.source
    if args.json:
        print(json.dumps(report))
    else:
        print(format_report(report))
    for row in report["devices"]:
        if row["error"]:
            print(f"benchctl: error: {row['role']} ({row['driver']}): {row['error']}", file=sys.stderr)
    return 0 if report["ok"] else 1


def check_bench(bench, drivers: dict[str, str], frames: int, timeout_s: float) -> dict:
    """Open, exercise and close each device of an unopened ``Bench``; the report as plain data."""
    from drivers.protocols import DeviceError

    rows = {
        role: {"role": role, "driver": drivers[role], "serial": None, "ok": False, "error": None}
        for role in bench.devices
    }
    opened = {}
    slm_left = "not opened"
    try:
        for role, device in bench.devices.items():
            try:
                device.open()
                opened[role] = device
                rows[role]["serial"] = device.serial
            except (DeviceError, OSError, ValueError) as exc:
                rows[role]["error"] = _one_line(exc)
        if "slm" in opened:
            _check_slm(opened["slm"], rows["slm"])
        for role in ("wfs_camera", "science_camera"):
            if role in opened:
                _check_camera(opened[role], rows[role], frames, timeout_s)
        response = None
        if rows["slm"]["ok"] and rows["wfs_camera"]["ok"]:
            response = _slm_response(opened["slm"], opened["wfs_camera"], timeout_s)
    finally:
        for role, device in opened.items():
            try:
                if role == "slm":
                    slm_left = "flattening failed"
                    device.safe_state()
                    slm_left = "flat"
                device.close()
            except (DeviceError, OSError) as exc:
                rows[role]["ok"] = False
                rows[role]["error"] = rows[role]["error"] or f"while closing: {_one_line(exc)}"
    ok = all(row["ok"] for row in rows.values()) and (response is None or response["ok"])
    return {"ok": ok, "devices": list(rows.values()), "slm_response": response, "slm_left": slm_left}


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _check_slm(slm, row: dict) -> None:
    from drivers.protocols import DeviceError

    rows, _ = slm.pupil_slices
    d = rows.stop - rows.start
    row.update(shape=list(slm.shape), pupil_px=d, bit_depth=slm.bit_depth, variant=getattr(slm, "variant", None))
    try:
        times = []
        for phase in (tilt(d), np.zeros((d, d))):
            started = time.perf_counter()
            slm.write(phase)
            times.append((time.perf_counter() - started) * 1e3)
        row["write_ms"] = [round(t, 3) for t in times]
        reader = getattr(slm, "temperature_c", None)
        row["temperature_c"] = reader() if reader is not None else None
        row["ok"] = True
    except (DeviceError, OSError) as exc:
        row["error"] = _one_line(exc)


def tilt(d: int, waves: float = 1.0) -> np.ndarray:
    """(d, d) phase in rad: ``waves`` waves of tilt along the columns of the pupil."""
    return np.broadcast_to(2 * np.pi * waves * (np.arange(d) - (d - 1) / 2) / d, (d, d)).copy()


def _check_camera(camera, row: dict, frames: int, timeout_s: float) -> None:
    from drivers.protocols import DeviceError

    row.update(shape=list(camera.shape), pixel_format=camera.pixel_format, exposure_s=camera.exposure_s)
    grabbed = []
    try:
        for _ in range(frames):
            grabbed.append(camera.grab(timeout_s=timeout_s))
    except (DeviceError, OSError) as exc:
        row["error"] = _one_line(exc)
    stats = camera.stats
    row.update(
        frames=stats.frames,
        drops=stats.drops,
        timeouts=stats.timeouts,
        timestamp_source=getattr(camera, "timestamp_source", "device"),
    )
    if len(grabbed) >= 2:
        host = np.array([f.host_timestamp_ns for f in grabbed], np.float64) * 1e-9
        device = np.array([f.device_timestamp_ns for f in grabbed], np.float64) * 1e-9
        ids = [f.frame_id for f in grabbed]
        row["frame_rate_hz"] = (len(grabbed) - 1) / (host[-1] - host[0]) if host[-1] > host[0] else None
        # The device clock's rate per frame id, so that dropped frames do not lower it.
        span = device[-1] - device[0]
        row["device_frame_rate_hz"] = (ids[-1] - ids[0]) / span if span > 0 else None
        row["device_timestamps_increase"] = bool(np.all(np.diff(device) > 0))
    if grabbed:
        last = grabbed[-1].data
        row.update(
            min_adu=int(last.min()),
            max_adu=int(last.max()),
            saturated_px=int(np.count_nonzero(last >= 2 ** _bits(camera.pixel_format) - 1)),
        )
    row["ok"] = row["error"] is None


def _bits(pixel_format: str) -> int:
    from drivers.camera_base import BITS

    return BITS[pixel_format]


def _slm_response(slm, wfs, timeout_s: float) -> dict:
    """How much a one-wave tilt on the SLM changes the WFS image, against two flat frames."""
    from drivers.protocols import DeviceError

    rows, _ = slm.pupil_slices
    d = rows.stop - rows.start
    try:
        slm.write(np.zeros((d, d)))
        flat = [wfs.grab(timeout_s).data.astype(np.float64) for _ in range(2)]
        slm.write(tilt(d))
        wfs.grab(timeout_s)  # the frame exposed while the panel settled
        pattern = wfs.grab(timeout_s).data.astype(np.float64)
    except (DeviceError, OSError) as exc:
        return {"ok": False, "error": _one_line(exc)}
    finally:
        try:
            slm.safe_state()
        except (DeviceError, OSError):
            pass
    mean = max(float(flat[0].mean()), 1e-12)
    change = float(np.sqrt(np.mean((pattern - flat[1]) ** 2)) / mean)
    noise = float(np.sqrt(np.mean((flat[1] - flat[0]) ** 2)) / mean)
    ok = change > 5 * noise and change > 1e-3
    return {
        "ok": ok,
        "error": None
        if ok
        else "the WFS image does not follow the SLM (tilt change "
        f"{change:.3g} of the mean, flat-to-flat {noise:.3g}): check the "
        "light path and that the camera sees the SLM's pupil",
        "tilt_change_rel": change,
        "flat_noise_rel": noise,
    }


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return (
            "×".join(_fmt(v) for v in value)
            if all(isinstance(v, int) for v in value)
            else "/".join(_fmt(v) for v in value)
        )
    return str(value)


_COLUMNS = [
    ("ROLE", "role"),
    ("DRIVER", "driver"),
    ("SERIAL", "serial"),
    ("STATUS", "ok"),
    ("SHAPE", "shape"),
    ("FORMAT", "pixel_format"),
    ("FPS", "frame_rate_hz"),
    ("DEVICE FPS", "device_frame_rate_hz"),
    ("FRAMES", "frames"),
    ("DROPS", "drops"),
    ("TIMEOUTS", "timeouts"),
    ("TIMESTAMPS", "timestamp_source"),
    ("MAX ADU", "max_adu"),
    ("SATURATED", "saturated_px"),
    ("WRITE MS", "write_ms"),
    ("TEMP C", "temperature_c"),
]


def format_report(report: dict) -> str:
    """The report as a table, one row per device, then errors and the SLM → WFS check."""
    table = [[title for title, _ in _COLUMNS]]
    for row in report["devices"]:
        table.append([("ok" if row["ok"] else "FAIL") if key == "ok" else _fmt(row.get(key)) for _, key in _COLUMNS])
    widths = [max(len(r[i]) for r in table) for i in range(len(_COLUMNS))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in table]
    for row in report["devices"]:
        if row["error"]:
            lines.append(f"{row['role']}: {row['error']}")
    response = report["slm_response"]
    if response is not None:
        if response["error"] and "tilt_change_rel" not in response:
            lines.append(f"SLM → WFS: {response['error']}")
        else:
            lines.append(
                f"SLM → WFS: a one-wave tilt changes the WFS image by {response['tilt_change_rel']:.3g} of "
                f"its mean; two flat frames differ by {response['flat_noise_rel']:.3g} "
                f"({'ok' if response['ok'] else 'FAIL'})"
            )
    left = {
        "flat": "the SLM is flat",
        "not opened": "the SLM was not opened",
        "flattening failed": "setting the SLM flat FAILED: check it before use",
    }[report["slm_left"]]
    lines.append(f"{'all devices ok' if report['ok'] else 'some checks FAILED'}; {left}")
    return "\n".join(lines)
