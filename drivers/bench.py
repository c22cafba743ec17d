"""The three devices of the AO bench, opened and closed together, leaving the SLM flat.

``build_bench`` makes them from the ``devices:`` section of a bench config through the
driver registry; ``Bench`` guarantees that however a run ends (normal exit, exception,
Ctrl-C, a device fault) the SLM was asked to go flat and every device was closed.
"""

from __future__ import annotations

import warnings

from drivers import registry
from drivers.protocols import SLM, Camera, DeviceError, DriverContext

ROLES: dict[str, str] = {"slm": "slm", "wfs_camera": "camera", "science_camera": "camera"}  # role → kind


class Bench:
    """An SLM, a PyWFS camera and a science camera; a context manager."""

    def __init__(self, slm: SLM, wfs_camera: Camera, science_camera: Camera):
        self.slm = slm
        self.wfs_camera = wfs_camera
        self.science_camera = science_camera

    @property
    def devices(self) -> dict[str, SLM | Camera]:
        """Role → device, in opening order."""
        return {"slm": self.slm, "wfs_camera": self.wfs_camera, "science_camera": self.science_camera}

    def open(self) -> None:
        """Open every device (SLM first, so the cameras see a flat SLM); if one fails, close
        the others and raise its error."""
        try:
            for device in self.devices.values():
                device.open()
        except BaseException:
            try:
                self.close()
            except DeviceError as err:
                warnings.warn(f"while closing the bench after a failed open: {err}", RuntimeWarning, stacklevel=2)
            raise

    def close(self) -> None:
        """Flatten the SLM, then close every device, each even if another failed; raises one
        DeviceError listing what failed."""
        failures: list[tuple[str, Exception]] = []
        try:
            self.slm.safe_state()
        except Exception as exc:  # whatever a driver raises, the devices must still be closed
            failures.append(("slm.safe_state()", exc))
        for role, device in self.devices.items():
            try:
                device.close()
            except Exception as exc:
                failures.append((f"{role}.close()", exc))
        if failures:
            detail = "; ".join(f"{what} failed: {exc}" for what, exc in failures)
            raise DeviceError(f"bench close: {detail}; check the devices before the next run") from failures[0][1]

    def __enter__(self) -> Bench:
        self.open()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.close()
        except DeviceError as err:
            if exc is None:
                raise
            # The exception that ended the run is the one to handle; the failed cleanup is reported beside it.
            warnings.warn(f"while closing the bench after {exc_type.__name__}: {err}", RuntimeWarning, stacklevel=2)


def build_bench(devices: dict[str, tuple[str, dict]], context: DriverContext) -> Bench:
    """Unopened bench from ``{"slm": (driver, settings), "wfs_camera": …, "science_camera": …}``;
    raises ValueError for a missing or unknown role or a driver of the wrong kind."""
    missing, unknown = set(ROLES) - set(devices), set(devices) - set(ROLES)
    if missing or unknown:
        raise ValueError(
            f"bench devices: missing {sorted(missing)}, unknown {sorted(unknown)}; give exactly {', '.join(ROLES)}"
        )
    built = {}
    for role, kind in ROLES.items():
        name, settings = devices[role]
        cls = registry.load(name)
        if cls.kind != kind:
            raise ValueError(
                f"bench device {role!r} uses driver {name!r}, which is a {cls.kind!r} driver; choose a {kind!r} driver"
            )
        built[role] = registry.build(name, settings, context)
    return Bench(**built)
