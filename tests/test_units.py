"""Units: every accepted spelling of each quantity, the rejections and their messages, lists,
the pydantic types and the argparse adapter."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from benchctl.optics.units import (
    Angle_deg,
    Frequency_hz,
    LambdaOverD,
    Length_m,
    Phase_rad,
    Speed_m_s,
    Time_s,
    UnitError,
    argparse_type,
    parse_angle_deg,
    parse_frequency_hz,
    parse_lambda_over_d,
    parse_length_m,
    parse_list,
    parse_phase_rad,
    parse_speed_m_s,
    parse_time_s,
)

ACCEPTED = [
    # lengths: bare numbers are metres
    (parse_length_m, 0.06, 0.06),
    (parse_length_m, 6, 6.0),
    (parse_length_m, "0.06", 0.06),
    (parse_length_m, "6cm", 0.06),
    (parse_length_m, "6 cm", 0.06),
    (parse_length_m, "  6cm  ", 0.06),
    (parse_length_m, "0.06 m", 0.06),
    (parse_length_m, "0.06m", 0.06),
    (parse_length_m, "60 mm", 0.06),
    (parse_length_m, "60mm", 0.06),
    (parse_length_m, "6CM", 0.06),
    (parse_length_m, "6 Cm", 0.06),
    (parse_length_m, "550nm", 550e-9),
    (parse_length_m, "0.55um", 550e-9),
    (parse_length_m, "0.55 µm", 550e-9),
    (parse_length_m, "0.55 μm", 550e-9),
    (parse_length_m, "0.55 micron", 550e-9),
    (parse_length_m, "0.55 microns", 550e-9),
    (parse_length_m, "1.5e-3 m", 1.5e-3),
    (parse_length_m, ".5m", 0.5),
    (parse_length_m, "5.", 5.0),
    (parse_length_m, "+2 km", 2000.0),
    (parse_length_m, "1e3nm", 1e-6),
    # times: bare numbers are seconds
    (parse_time_s, 0.001, 0.001),
    (parse_time_s, "1ms", 1e-3),
    (parse_time_s, "250 us", 250e-6),
    (parse_time_s, "250µs", 250e-6),
    (parse_time_s, "250 μs", 250e-6),
    (parse_time_s, "10 ns", 10e-9),
    (parse_time_s, "2 s", 2.0),
    (parse_time_s, "1 min", 60.0),
    (parse_time_s, "2", 2.0),
    # frequencies: bare numbers are hertz; case is free except m/M
    (parse_frequency_hz, 250, 250.0),
    (parse_frequency_hz, "250Hz", 250.0),
    (parse_frequency_hz, "250 hz", 250.0),
    (parse_frequency_hz, "250 HZ", 250.0),
    (parse_frequency_hz, "1 kHz", 1e3),
    (parse_frequency_hz, "1khz", 1e3),
    (parse_frequency_hz, "2 MHz", 2e6),
    (parse_frequency_hz, "2 MHZ", 2e6),
    # angles: bare numbers are degrees
    (parse_angle_deg, 90, 90.0),
    (parse_angle_deg, "0.5deg", 0.5),
    (parse_angle_deg, "0.5°", 0.5),
    (parse_angle_deg, "0.5 °", 0.5),
    (parse_angle_deg, "90 degrees", 90.0),
    (parse_angle_deg, "1 degree", 1.0),
    (parse_angle_deg, "1 rad", 180 / math.pi),
    (parse_angle_deg, "60 arcmin", 1.0),
    (parse_angle_deg, "3600 arcsec", 1.0),
    # phases: bare numbers are radians
    (parse_phase_rad, 0.1, 0.1),
    (parse_phase_rad, "0.1rad", 0.1),
    (parse_phase_rad, "100 mrad", 0.1),
    (parse_phase_rad, "0.5 waves", math.pi),
    (parse_phase_rad, "1 wave", 2 * math.pi),
    (parse_phase_rad, "180 deg", math.pi),
    # speeds: bare numbers are m/s
    (parse_speed_m_s, 5, 5.0),
    (parse_speed_m_s, "5m/s", 5.0),
    (parse_speed_m_s, "5 m / s", 5.0),
    (parse_speed_m_s, "18 km/h", 5.0),
    (parse_speed_m_s, "500 cm/s", 5.0),
    # modulation radii: bare numbers are lambda/D
    (parse_lambda_over_d, 3, 3.0),
    (parse_lambda_over_d, "3", 3.0),
    (parse_lambda_over_d, "3 lambda/D", 3.0),
    (parse_lambda_over_d, "3lambda/D", 3.0),
    (parse_lambda_over_d, "3 lambda/d", 3.0),
    (parse_lambda_over_d, "3 lambda / D", 3.0),
    (parse_lambda_over_d, "3λ/D", 3.0),
    (parse_lambda_over_d, "3 λ/d", 3.0),
    (parse_lambda_over_d, "3 l/D", 3.0),
    (parse_lambda_over_d, "3 L/D", 3.0),
]


@pytest.mark.parametrize(("parse", "text", "expected"), ACCEPTED, ids=lambda v: repr(v) if isinstance(v, str) else None)
def test_accepted_spellings(parse, text, expected):
    assert parse(text) == pytest.approx(expected, rel=1e-12)


def test_numpy_scalars_are_numbers():
    assert parse_length_m(np.float32(0.5)) == pytest.approx(0.5)
    assert parse_length_m(np.int64(3)) == 3.0
    assert parse_time_s(np.float64(1e-3)) == 1e-3


@pytest.mark.parametrize(
    ("parse", "value", "message"),
    [
        (parse_length_m, "6 furlongs", "length: unknown unit 'furlongs' in '6 furlongs'; use one of m, cm, mm"),
        (parse_length_m, "abc", "length: cannot read 'abc'; write a number with a unit, e.g. '1m'"),
        (parse_length_m, "", "length: cannot read ''"),
        (parse_length_m, "cm6", "length: cannot read 'cm6'"),
        (parse_length_m, "6cm cm", "unknown unit 'cm cm'"),
        (parse_length_m, True, "length: expected a number or a string like '1m', got True"),
        (parse_length_m, None, "got None"),
        (parse_length_m, [1], "got [1]"),
        (parse_time_s, "1 h", "time: unknown unit 'h' in '1 h'; use one of s, ms, us"),
        (parse_frequency_hz, "250 s", "frequency: unknown unit 's' in '250 s'; use one of Hz, kHz, MHz"),
        (parse_frequency_hz, "x", "e.g. '1Hz'"),
        (parse_speed_m_s, "5 mps", "speed: unknown unit 'mps'"),
        (parse_lambda_over_d, "3 rad", "modulation radius: unknown unit 'rad' in '3 rad'; use one of lambda/D"),
        (parse_angle_deg, "1 turn", "angle: unknown unit 'turn'"),
        (parse_phase_rad, "1 nm", "phase: unknown unit 'nm'"),
    ],
)
def test_rejections_say_what_is_accepted(parse, value, message):
    with pytest.raises(UnitError) as caught:
        parse(value)
    assert message in str(caught.value)
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize(
    ("parse", "text", "meant"),
    [
        (parse_frequency_hz, "1 mHz", "MHz"),  # millihertz would be read as megahertz if case were folded
        (parse_length_m, "60 MM", "mm"),
        (parse_length_m, "6 M", "m"),
        (parse_time_s, "2 MS", "ms"),
    ],
)
def test_milli_and_mega_are_not_confused(parse, text, meant):
    with pytest.raises(UnitError, match=rf"did you mean '{meant}'\?"):
        parse(text)


def test_unit_error_is_a_value_error():
    assert issubclass(UnitError, ValueError)  # so pydantic and the CLI treat it as bad input


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        ("5,10m/s", [5.0, 10.0]),  # a unit on the last item applies to all
        ("5, 10", [5.0, 10.0]),
        ("5m/s, 36km/h", [5.0, 10.0]),  # items with their own unit keep it
        ([5, "36 km/h"], [5.0, 10.0]),
        ((5, 10), [5.0, 10.0]),
        (7, [7.0]),
        ("", []),
    ],
)
def test_parse_list(value, expected):
    assert parse_list(value, parse_speed_m_s) == pytest.approx(expected)


def test_parse_list_rejects_bad_items():
    with pytest.raises(UnitError, match="unknown unit 'furlong'"):
        parse_list("5m, 3 furlong", parse_length_m)


class _Quantities(BaseModel):
    model_config = ConfigDict(extra="forbid")

    r0_m: Length_m = Field(0.1, gt=0)
    exposure_s: Time_s = 1e-3
    rate_hz: Frequency_hz = 250.0
    angle_deg: Angle_deg = 0.0
    phase_rad: Phase_rad = 0.0
    speed_m_s: Speed_m_s = 0.0
    modulation: LambdaOverD = 0.0


def test_pydantic_types_parse_units():
    q = _Quantities(
        r0_m="6cm",
        exposure_s="1ms",
        rate_hz="1kHz",
        angle_deg="1 rad",
        phase_rad="0.5 waves",
        speed_m_s="36 km/h",
        modulation="3 lambda/D",
    )
    assert (q.r0_m, q.exposure_s, q.rate_hz, q.speed_m_s, q.modulation) == pytest.approx((0.06, 1e-3, 1e3, 10.0, 3.0))
    assert q.angle_deg == pytest.approx(180 / math.pi) and q.phase_rad == pytest.approx(math.pi)


def test_pydantic_types_report_the_unit_problem_and_keep_bounds():
    with pytest.raises(ValidationError) as caught:
        _Quantities(r0_m="6 parsecs")
    (error,) = caught.value.errors()
    assert error["loc"] == ("r0_m",) and "unknown unit 'parsecs'" in error["msg"]
    with pytest.raises(ValidationError, match="greater than 0"):
        _Quantities(r0_m="-6cm")  # the bound applies to the parsed value


def test_argparse_type():
    parser = argparse.ArgumentParser()
    parser.add_argument("--r0", type=argparse_type(parse_length_m, positive=True))
    for text in ("6cm", "0.06", "60mm", "60 mm"):
        assert parser.parse_args(["--r0", text]).r0 == pytest.approx(0.06)
    assert argparse_type(parse_length_m)("-1") == -1.0  # only ``positive`` rejects signs
    with pytest.raises(argparse.ArgumentTypeError, match="unknown unit 'furlong'"):
        argparse_type(parse_length_m)("1 furlong")
    with pytest.raises(argparse.ArgumentTypeError, match="must be positive, got '0cm'"):
        argparse_type(parse_length_m, positive=True)("0cm")
