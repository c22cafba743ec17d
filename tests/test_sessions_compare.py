"""``benchctl sessions list`` / ``compare`` on synthetic sessions whose summaries are known:
science images at a set fraction of the reference peak (SR = that fraction), residual frames
of ±a rad on two halves of the pupil (rms a), telemetry 4 ms apart (250 Hz)."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest

from benchctl.cli import main
from benchctl.optics.pupil import circular_pupil
from sessions import schemas
from sessions.writer import SessionWriter

N_PUPIL, CLOSE, FRAMES = 16, 10, 40
WAVELENGTH_M = 550e-9
NM_PER_RAD = WAVELENGTH_M / (2 * math.pi) * 1e9
REFERENCE = np.zeros((8, 8), np.uint16)
REFERENCE[4, 4] = 4000


def _npy(array):
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()


def _write(path, r0_m, gain, strehl_open, strehl_closed, residual_rad, modulation):
    pupil = circular_pupil(N_PUPIL)
    inside = np.flatnonzero(pupil)
    metadata = {
        "close_frame": CLOSE,
        "wavelength_m": WAVELENGTH_M,
        "r0_m": r0_m,
        "reconstructor": "linear",
        "gain": gain,
        "snr": 9.04,
        "simulated": True,
        "config": {"simulation": {"modulation_lambda_over_d": modulation}},
    }
    with SessionWriter(path, metadata, queue_size=8 * FRAMES) as writer:
        writer.attach(schemas.PSF_REFERENCE, _npy(REFERENCE), "application/x-npy", 0)
        for k in range(FRAMES):
            t_ns = 10**18 + k * 4_000_000
            science = REFERENCE.copy()
            science[4, 4] = round(4000 * (strehl_closed if k >= CLOSE else strehl_open))
            residual = np.full(pupil.shape, np.nan, np.float32)
            a = residual_rad if k >= CLOSE else 10 * residual_rad
            residual.flat[inside[: inside.size // 2]], residual.flat[inside[inside.size // 2 :]] = a, -a
            writer.write_image(schemas.SCIENCE_IMAGE, science, t_ns, k)
            writer.write_image(schemas.TRUTH_RESIDUAL, residual, t_ns, k)
            writer.write_image(schemas.TRUTH_WEIGHT, pupil.astype(np.float32), t_ns, k)
            writer.write_json(
                schemas.LOOP_TELEMETRY,
                {
                    "frame": k,
                    "t_s": 0.0,
                    "loop_closed": k >= CLOSE,
                    "state": "closed",
                    "latency_ms": 1.0,
                    "dropped_frames": 0,
                },
                t_ns,
            )


@pytest.fixture
def sessions(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    folder = tmp_path / "recordings"
    folder.mkdir()
    _write(folder / "a.mcap", 0.06, 0.5, 0.02, 0.25, 0.2, 3)
    _write(folder / "b.mcap", 0.10, 0.3, 0.05, 0.5, 0.1, 5)
    return folder


def test_list_prints_one_row_per_session_with_its_summary(sessions, capsys):
    assert main(["sessions", "list", str(sessions), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["session"] for r in rows] == ["a", "b"]
    a, b = rows
    assert a["r0_cm"] == pytest.approx(6) and b["r0_cm"] == pytest.approx(10)
    assert (a["gain"], b["gain"], a["modulation_lambda_over_d"], b["modulation_lambda_over_d"]) == (0.5, 0.3, 3, 5)
    assert a["snr"] == 9.04 and a["reconstructor"] == "linear"
    assert a["strehl_open"] == pytest.approx(0.02) and a["strehl_closed"] == pytest.approx(0.25)
    assert b["strehl_integrated"] == pytest.approx(0.5)
    assert a["residual_nm"] == pytest.approx(0.2 * NM_PER_RAD, rel=1e-5)
    assert b["residual_inner_nm"] == pytest.approx(0.1 * NM_PER_RAD, rel=1e-5)
    assert a["loop_rate_hz"] == pytest.approx(250.0)

    assert main(["sessions", "list", str(sessions)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| session | r0 (cm) | reconstructor | modulation (λ/D) | gain | SNR | SR open |")
    assert table[2].startswith("| a | 6 | linear | 3 | 0.5 | 9.04 | 0.020 | 0.250 | 0.250 |")
    assert len(table) == 4


def test_compare_draws_the_strehl_overlay_and_lists_a_damaged_file_as_unreadable(sessions, capsys):
    damaged = sessions / "c.mcap"
    damaged.write_bytes(b"not an mcap file")
    png = sessions.parent / "overlay.png"
    assert (
        main(
            [
                "sessions",
                "compare",
                str(sessions / "a.mcap"),
                str(sessions / "b.mcap"),
                str(damaged),
                "--plot",
                str(png),
                "--json",
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    rows = json.loads(captured.out)
    assert [r["session"] for r in rows] == ["a", "b", "c"] and rows[2]["state"] == "unreadable"
    assert "c.mcap: not an MCAP file" in captured.err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_compare_of_a_missing_file_is_one_line(sessions, capsys):
    assert main(["sessions", "compare", str(sessions / "nope.mcap")]) == 2
    assert "nope.mcap" in capsys.readouterr().err
