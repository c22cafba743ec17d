"""Parse physical quantities as people write them, once, at the edge (CLI and YAML).

Every parser returns SI (metres, seconds, hertz, radians, metres per second) or a
dimensionless count of lambda/D.  A bare number means the unit named by the field
(`r0_m: 0.06`), a string may carry any unit of the same dimension (`r0_m: 6cm`).
The pydantic-ready ``Annotated`` aliases at the bottom are what configs use, and
``argparse_type`` adapts a parser to a command-line option.
"""

from __future__ import annotations

import math
import numbers
import re
from typing import Annotated

from pydantic import BeforeValidator

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_QUANTITY = re.compile(rf"^\s*({_NUMBER})\s*([^\d\s].*?)?\s*$")

# Both micro signs: U+00B5 (keyboards) and U+03BC (Greek mu, what NFKC and macOS produce).
_LENGTH = {
    "m": 1.0,
    "cm": 1e-2,
    "mm": 1e-3,
    "um": 1e-6,
    "µm": 1e-6,
    "μm": 1e-6,
    "micron": 1e-6,
    "microns": 1e-6,
    "nm": 1e-9,
    "km": 1e3,
}
_TIME = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "μs": 1e-6, "ns": 1e-9, "min": 60.0}
_FREQUENCY = {"Hz": 1.0, "kHz": 1e3, "MHz": 1e6}
_ANGLE_DEG = {
    "deg": 1.0,
    "°": 1.0,
    "degree": 1.0,
    "degrees": 1.0,
    "rad": 180.0 / math.pi,
    "arcmin": 1 / 60,
    "arcsec": 1 / 3600,
}
_PHASE_RAD = {"rad": 1.0, "mrad": 1e-3, "wave": 2 * math.pi, "waves": 2 * math.pi, "deg": math.pi / 180}
_SPEED = {"m/s": 1.0, "km/h": 1 / 3.6, "cm/s": 1e-2}
_LAMBDA_OVER_D = {"lambda/D": 1.0, "λ/D": 1.0, "l/D": 1.0}


class UnitError(ValueError):
    """A quantity whose number or unit cannot be read; the message says what is accepted."""


def nm_per_rad(wavelength_m: float) -> float:
    """Wavefront nm per radian of phase at ``wavelength_m``: λ / (2π) in nm."""
    return wavelength_m / (2 * math.pi) * 1e9


def _scale(unit: str, units: dict[str, float]) -> float | None:
    """Factor of ``unit``: its exact spelling, else ignoring case and inner spaces, except the
    case of a leading m/M, which is milli against mega ('mHz' is not 'MHz')."""
    if unit in units:
        return units[unit]
    compact = unit.replace(" ", "")
    for name, scale in units.items():
        if name.lower() == compact.lower() and (name[0] not in "mM" or name[0] == compact[0]):
            return scale
    return None


def _parse(value: object, units: dict[str, float], default_unit: str, what: str) -> float:
    example = f"'1{default_unit}'"
    # numbers.Real takes numpy scalars too; bool is an int to Python but never a quantity.
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return _finite(float(value) * units[default_unit], value, what)
    if not isinstance(value, str):
        raise UnitError(f"{what}: expected a number or a string like {example}, got {value!r}")
    match = _QUANTITY.match(value)
    if not match:
        raise UnitError(f"{what}: cannot read {value!r}; write a number with a unit, e.g. {example}")
    number, unit = float(match.group(1)), (match.group(2) or default_unit).strip()
    scale = _scale(unit, units)
    if scale is None:
        near = [name for name in units if name.lower() == unit.replace(" ", "").lower()]
        hint = f" (m is milli, M is mega: did you mean {near[0]!r}?)" if near else ""
        raise UnitError(f"{what}: unknown unit {unit!r} in {value!r}; use one of {', '.join(units)}{hint}")
    return _finite(number * scale, value, what)


def _finite(result: float, value: object, what: str) -> float:
    # float("1e400") is inf: a quantity too large for a double is no quantity at all.
    if not math.isfinite(result):
        raise UnitError(f"{what}: {value!r} is not a finite number; write an ordinary value, e.g. '6cm'")
    return result


def parse_length_m(value: object) -> float:
    """Length in metres from ``0.06``, ``'6cm'``, ``'60 mm'``, ``'550nm'``."""
    return _parse(value, _LENGTH, "m", "length")


def parse_time_s(value: object) -> float:
    """Time in seconds from ``0.001``, ``'1ms'``, ``'250 us'``."""
    return _parse(value, _TIME, "s", "time")


def parse_frequency_hz(value: object) -> float:
    """Frequency in hertz from ``250``, ``'250Hz'``, ``'1 kHz'``."""
    return _parse(value, _FREQUENCY, "Hz", "frequency")


def parse_angle_deg(value: object) -> float:
    """Angle in degrees from ``0.5``, ``'0.5deg'``, ``'0.01 rad'``."""
    return _parse(value, _ANGLE_DEG, "deg", "angle")


def parse_phase_rad(value: object) -> float:
    """Phase in radians from ``0.1``, ``'0.1rad'``, ``'0.02 waves'``."""
    return _parse(value, _PHASE_RAD, "rad", "phase")


def parse_speed_m_s(value: object) -> float:
    """Speed in metres per second from ``5``, ``'5m/s'``, ``'18 km/h'``."""
    return _parse(value, _SPEED, "m/s", "speed")


def parse_lambda_over_d(value: object) -> float:
    """Modulation radius in lambda/D from ``3``, ``'3 lambda/D'``, ``'3λ/D'``."""
    return _parse(value, _LAMBDA_OVER_D, "lambda/D", "modulation radius")


def parse_list(value: object, item_parser) -> list[float]:
    """A comma-separated string (``'5,10m/s'``) or a list; a unit on the last item applies to all."""
    if isinstance(value, str):
        parts = [p.strip() for p in value.split(",") if p.strip()]
        match = _QUANTITY.match(parts[-1]) if parts else None
        unit = (match.group(2) or "") if match else ""
        return [item_parser(p if _QUANTITY.match(p) and _QUANTITY.match(p).group(2) else f"{p}{unit}") for p in parts]
    if isinstance(value, (list, tuple)):
        return [item_parser(v) for v in value]
    return [item_parser(value)]


def argparse_type(item_parser, positive: bool = False, bare_max: float | None = None):
    """An argparse ``type=`` from a parser above (``--r0 6cm`` → 0.06), its errors reported as
    argparse usage errors with this module's message; ``positive`` also rejects values <= 0;
    ``bare_max`` rejects a number written without a unit above it (``--r0 6`` is 6 m, most
    likely a forgotten ``cm``: a unit says it was meant)."""
    from argparse import ArgumentTypeError

    def parse(text: str) -> float:
        try:
            value = item_parser(text)
        except UnitError as exc:
            raise ArgumentTypeError(str(exc)) from None
        if positive and not value > 0:
            raise ArgumentTypeError(f"must be positive, got {text!r}")
        match = _QUANTITY.match(text)
        if bare_max is not None and match and not match.group(2) and value > bare_max:
            raise ArgumentTypeError(
                f"{text!r} without a unit is {value:g} in SI units, above {bare_max:g}; "
                f"write the unit to mean it (e.g. '{text}cm' or '{text}m')"
            )
        return value

    return parse


Length_m = Annotated[float, BeforeValidator(parse_length_m)]
Time_s = Annotated[float, BeforeValidator(parse_time_s)]
Frequency_hz = Annotated[float, BeforeValidator(parse_frequency_hz)]
Angle_deg = Annotated[float, BeforeValidator(parse_angle_deg)]
Phase_rad = Annotated[float, BeforeValidator(parse_phase_rad)]
Speed_m_s = Annotated[float, BeforeValidator(parse_speed_m_s)]
LambdaOverD = Annotated[float, BeforeValidator(parse_lambda_over_d)]


def whole_number(minimum: int):
    """An argparse ``type=`` for an int of at least ``minimum``."""
    from argparse import ArgumentTypeError

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if value > 2**53:  # beyond any count of frames or modes, and past exact floats
            raise ArgumentTypeError(f"{value} is too large; give at most {2**53}")
        if value < minimum:
            raise ArgumentTypeError(f"must be at least {minimum}, got {value}")
        return value

    return parse


def number_in(lo: float, hi: float):
    """An argparse ``type=`` for a float in [lo, hi]."""
    from argparse import ArgumentTypeError

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not lo <= value <= hi:  # NaN and inf fail this too
            raise ArgumentTypeError(f"must be in [{lo}, {hi}], got {value}")
        return value

    return parse
