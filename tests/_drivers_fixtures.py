"""Helpers shared by the simulated-bench tests: a bench of twins, and smooth test phases."""

from __future__ import annotations

import numpy as np

from benchctl.optics.pupil import pixel_coordinates
from benchctl.optics.zernike import zernike_analytic
from drivers.bench import Bench, build_bench
from drivers.protocols import DriverContext


def sim_bench(
    simulation: dict | None = None, slm: dict | None = None, wfs: dict | None = None, science: dict | None = None
) -> Bench:
    """An unopened bench of the three twins on a fresh light path."""
    devices = {
        "slm": ("sim-slm", slm or {}),
        "wfs_camera": ("sim-wfs-camera", wfs or {}),
        "science_camera": ("sim-science-camera", science or {}),
    }
    return build_bench(devices, DriverContext(simulation=simulation or {}))


def zernike_phase(n_px: int, coefficients_rad: dict[int, float]) -> np.ndarray:
    """(n_px, n_px) sum of Noll Zernikes (unit rms on the disk inscribed in the square), rad."""
    y, x = pixel_coordinates(n_px)
    r, theta = np.hypot(x, y), np.arctan2(y, x)
    return sum(c * zernike_analytic(j, r, theta) for j, c in coefficients_rad.items())


def circular_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a − b| wrapped to [0, π], rad."""
    return np.abs(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))
