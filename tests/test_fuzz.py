"""Fuzzing with hypothesis (bounded example counts, seeded by hypothesis's database-free
derandomised mode so CI runs the same cases): quantities, command-line values, bench
configs, calibration files and recordings, truncated, bit-flipped or random. Each case ends
in a value or in the one error type that becomes a one-line message, and changes no file."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from benchctl.config import ConfigError, load_config
from benchctl.optics.units import UnitError, parse_length_m, parse_list, parse_phase_rad, parse_speed_m_s
from calib.calibration_file import CalibrationError, load_calibration
from sessions import schemas
from sessions.reader import SessionReader, SessionReadError
from sessions.writer import SessionWriter

CONFIGS = Path(__file__).resolve().parents[1] / "benchctl" / "configs"
FUZZ = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
FEW = settings(FUZZ, max_examples=25)

QUANTITY_TEXT = st.one_of(
    st.text(max_size=20),
    st.builds(
        lambda n, u: f"{n}{u}",
        st.one_of(
            st.floats(allow_nan=True, allow_infinity=True),
            st.integers(),
            st.sampled_from(["1e400", "-1e400", "1e-400", "nan", "inf", ".5", "5.", "1e", "--1"]),
        ),
        st.sampled_from(["", "m", "cm", " mm", "µm", "nm", "km", "Mm", "rad", "m/s", "km/h", "x", " "]),
    ),
)


@FUZZ
@given(QUANTITY_TEXT)
def test_a_quantity_is_a_finite_number_or_a_unit_error(text):
    for parser in (parse_length_m, parse_phase_rad, parse_speed_m_s):
        try:
            value = parser(text)
        except UnitError as exc:
            assert "\n" not in str(exc)
        else:
            assert isinstance(value, float) and math.isfinite(value)
    try:
        values = parse_list(text, parse_speed_m_s)
    except UnitError:
        pass
    else:
        assert all(math.isfinite(v) for v in values)


CLOSE_LOOP_OPTIONS = (
    "--r0",
    "--gain",
    "--leak",
    "--leak-from-order",
    "--symmetry-average",
    "--frames",
    "--close-at",
    "--snr",
    "--mag",
    "--wind",
    "--rate",
    "--seed",
)


@FUZZ
@given(st.sampled_from(CLOSE_LOOP_OPTIONS), QUANTITY_TEXT)
def test_a_close_loop_option_value_parses_finite_or_is_a_one_line_usage_error(option, text):
    from benchctl import cli

    argv = ["close-loop", "--r0", "10cm", option, text] if option != "--r0" else ["close-loop", "--r0", text]
    parser, _ = cli.build_parser(argv)
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            args = parser.parse_args(argv)
    except SystemExit as exc:
        assert exc.code == 2
        message = stderr.getvalue()
        assert message.startswith("benchctl: error: ") and message.count("\n") == 1 and "Traceback" not in message
        return
    for value in vars(args).values():
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, float):
                assert math.isfinite(v)
    assert args.r0 > 0


# -- configs ---------------------------------------------------------------------------------------

SIM_YAML = (CONFIGS / "sim.yaml").read_text()
SIM_LINES = SIM_YAML.splitlines(keepends=True)
YAML_NOISE = st.sampled_from(
    [
        "",
        "-",
        ":",
        "&a",
        "*a",
        "!x",
        "!!python/object:os.system",
        "[",
        "]",
        "{",
        "}",
        "? ",
        "<<: *a",
        "'",
        '"',
        "1e400",
        "-1",
        "null",
        "~",
        "\t",
        "  ",
        "é",
        "\x00",
        "%YAML",
        "---",
        "...",
        "yes",
        "0x10",
        ".inf",
        ".nan",
        "2001-01-01",
        "|",
        ">",
    ]
)


@st.composite
def mutated_config(draw) -> str:
    lines = list(SIM_LINES)
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        action = draw(st.sampled_from(["delete", "insert", "replace_value", "duplicate"]))
        if action == "delete":
            del lines[i]
        elif action == "insert":
            lines.insert(i, draw(YAML_NOISE) + draw(st.text(max_size=8)) + "\n")
        elif action == "duplicate":
            lines.insert(i, lines[i])
        elif ":" in lines[i]:
            key = lines[i].split(":", 1)[0]
            lines[i] = f"{key}: {draw(YAML_NOISE)}{draw(st.text(max_size=6))}\n"
        if not lines:
            break
    return "".join(lines)


@FUZZ
@given(mutated_config())
def test_a_mutated_config_loads_or_is_one_config_error(tmp_path_factory, text):
    folder = tmp_path_factory.mktemp("cfg")
    path = folder / "bench.yaml"
    try:
        data = text.encode("utf-8")
    except UnicodeEncodeError:  # a lone surrogate: no file can hold it
        return
    path.write_bytes(data)
    before = sorted(p.name for p in folder.iterdir())
    try:
        load_config(path)
    except ConfigError as exc:
        assert "\n" not in str(exc) and str(exc)
    assert sorted(p.name for p in folder.iterdir()) == before and path.read_bytes() == data


@FEW
@given(st.binary(max_size=2000))
def test_random_bytes_as_a_config_are_one_config_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("cfg") / "bench.yaml"
    path.write_bytes(data)
    with pytest.raises(ConfigError):
        load_config(path)


# -- calibration files -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def calibration_bytes(tmp_path_factory) -> bytes:
    from benchctl.calibrate import calibrate_bench

    folder = tmp_path_factory.mktemp("cal")
    old = Path.cwd()
    os.chdir(folder)
    try:
        return calibrate_bench(load_config(None), plots=False, log=lambda *a: None).read_bytes()
    finally:
        os.chdir(old)


def damage(data: bytes, draw_positions: list[int], flips: list[int], cut: int | None) -> bytes:
    damaged = bytearray(data)
    for position, flip in zip(draw_positions, flips, strict=False):
        damaged[position % len(damaged)] ^= flip
    return bytes(damaged[:cut] if cut is not None else damaged)


DAMAGE = st.tuples(
    st.lists(st.integers(0, 2**31), max_size=12),
    st.lists(st.integers(1, 255), max_size=12),
    st.one_of(st.none(), st.integers(0, 2**31)),
)


@FEW
@given(DAMAGE)
def test_a_damaged_calibration_loads_or_is_one_calibration_error(calibration_bytes, tmp_path_factory, how):
    positions, flips, cut = how
    path = tmp_path_factory.mktemp("cal") / "cal.npz"
    data = damage(calibration_bytes, positions, flips, None if cut is None else cut % (len(calibration_bytes) + 1))
    path.write_bytes(data)
    try:
        load_calibration(path)
    except CalibrationError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
    assert path.read_bytes() == data


# -- recordings ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording_bytes(tmp_path_factory) -> bytes:
    """A small session with every kind of record: metadata, attachments, images, telemetry, end state."""
    path = tmp_path_factory.mktemp("rec") / "s.mcap"
    metadata = {"close_frame": 2, "r0_m": 0.1, "reconstructor": "linear", "gain": 0.5, "wavelength_m": 550e-9}
    reference = np.zeros((16, 16))
    reference[8, 8] = 100.0
    buffer = io.BytesIO()
    np.save(buffer, reference)
    with SessionWriter(path, metadata, chunk_size_bytes=4096) as writer:
        writer.attach(schemas.PSF_REFERENCE, buffer.getvalue(), "application/x-npy", 0)
        for frame in range(30):
            image = np.full((16, 16), frame, np.uint16)
            writer.write_messages(
                frame,
                [(schemas.SCIENCE_IMAGE, image, frame), (schemas.WFS_IMAGE, image, frame)],
                [
                    (
                        schemas.LOOP_TELEMETRY,
                        {
                            "frame": frame,
                            "t_s": frame / 250,
                            "state": "open",
                            "loop_closed": frame >= 2,
                            "latency_ms": 1.0,
                            "dropped_frames": 0,
                        },
                    )
                ],
            )
        writer.write_metadata(schemas.END_STATE, {"state": "completed", "closed_at": 2, "frames_run": 30})
    return path.read_bytes()


@FUZZ
@given(DAMAGE)
def test_a_damaged_recording_replays_what_is_intact_or_is_one_read_error(recording_bytes, tmp_path_factory, how):
    from sessions.summary import summarize

    positions, flips, cut = how
    path = tmp_path_factory.mktemp("rec") / "s.mcap"
    data = damage(recording_bytes, positions, flips, None if cut is None else cut % (len(recording_bytes) + 1))
    path.write_bytes(data)
    try:
        with SessionReader(path) as reader:
            summary = summarize(reader)
            frames = [int(m.frame_id) for m in reader.messages([schemas.WFS_IMAGE])]
    except SessionReadError as exc:
        assert "\n" not in str(exc) and str(path) in str(exc)
    else:
        assert summary["frames"] <= 30 and len(frames) <= 30 and frames == sorted(frames)
        if reader.damage_report() is None and not reader.truncated:
            assert frames == list(range(30))  # nothing reported lost: nothing lost
    assert path.read_bytes() == data


@FEW
@given(st.binary(max_size=3000))
def test_random_bytes_as_a_recording_are_one_read_error(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("rec") / "s.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + data)
    with pytest.raises(SessionReadError):
        with SessionReader(path) as reader:
            list(reader.messages())


def test_replay_of_a_damaged_recording_warns_with_the_frames_recovered(recording_bytes, tmp_path, capsys):
    from mcap.reader import make_reader

    from benchctl import cli

    path = tmp_path / "s.mcap"
    path.write_bytes(recording_bytes)
    with open(path, "rb") as file:
        chunks = sorted(make_reader(file).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(recording_bytes)
    middle = chunks[1].chunk_start_offset + chunks[1].chunk_length // 2
    data[middle : middle + 16] = bytes(16)
    path.write_bytes(bytes(data))
    assert cli.main(["replay", str(path), "--json"]) == 0
    captured = capsys.readouterr()
    (warning,) = captured.err.splitlines()
    recovered = json.loads(captured.out)["frames"]
    assert 0 < recovered < 30
    assert warning.startswith(f"benchctl: warning: {path}: 1 damaged part(s) skipped")
    assert warning.endswith(f"; {recovered} frames recovered of the 30 the loop ran")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.mcap"]
