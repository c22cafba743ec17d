"""Driver plugin registry: every driver, built-in or third-party, is an entry point.

A distribution registers a driver class under the entry-point group ``benchctl.drivers``::

    [project.entry-points."benchctl.drivers"]
    my-camera = "mypkg.camera:MyCamera"

The class has ``kind`` ("slm" or "camera"), ``summary`` (one line), ``Settings`` (a strict
pydantic model of its YAML ``settings:``) and is built as ``cls(settings, context)``. The
constructor does no I/O; ``open()`` talks to the device. Listing and validating import the
driver module but never open hardware, so driver modules import vendor SDKs lazily.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any

ENTRY_POINT_GROUP = "benchctl.drivers"


class UnknownDriverError(KeyError):
    def __init__(self, name: str, known: list[str]):
        self.name, self.known = name, known
        super().__init__(name)

    def __str__(self) -> str:
        return (
            f"no driver named {self.name!r} is installed (installed: {', '.join(self.known) or 'none'}); "
            f"install the package that provides it or fix the 'driver:' key"
        )


class DriverLoadError(ImportError):
    """An entry point exists but its class cannot be imported or is not a driver."""


@dataclass(frozen=True)
class DriverInfo:
    name: str
    target: str  # "module:attr"
    distribution: str


def _entry_points() -> dict[str, Any]:
    found = {}
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found.setdefault(ep.name, ep)
    return found


def available() -> dict[str, DriverInfo]:
    """Installed drivers by name, without importing them."""
    result = {}
    for name, ep in sorted(_entry_points().items()):
        dist = ep.dist.name if getattr(ep, "dist", None) is not None else "?"
        result[name] = DriverInfo(name=name, target=ep.value, distribution=dist)
    return result


def load(name: str) -> type:
    """The driver class registered as ``name``; checks it declares kind, summary and Settings."""
    eps = _entry_points()
    if name not in eps:
        raise UnknownDriverError(name, sorted(eps))
    try:
        cls = eps[name].load()
    except Exception as exc:  # an import failure in a plugin is the plugin's, say so
        raise DriverLoadError(f"driver {name!r} ({eps[name].value}) failed to import: {exc}") from exc
    for attr in ("kind", "summary", "Settings"):
        if not hasattr(cls, attr):
            raise DriverLoadError(f"driver {name!r} ({eps[name].value}) has no {attr!r}; it is not a benchctl driver")
    if cls.kind not in ("slm", "camera"):
        raise DriverLoadError(f"driver {name!r} has kind {cls.kind!r}; expected 'slm' or 'camera'")
    return cls


def validate_settings(name: str, settings: dict) -> Any:
    """The driver's parsed ``Settings``; raises pydantic.ValidationError naming the bad key."""
    return load(name).Settings.model_validate(settings or {})


def build(name: str, settings: dict, context) -> Any:
    """An unopened driver instance."""
    cls = load(name)
    return cls(cls.Settings.model_validate(settings or {}), context)
