"""Multi-layer frozen-flow turbulence of unbounded duration, in bounded memory, sub-pixel exact.

Each layer is an infinite phase screen in its own frame (rows along the wind, columns across
it), grown one row at a time on its upwind edge by the autoregressive extrusion of Assémat,
Wilson & Gendron (Opt. Express 14, 988, 2006): a new row is drawn from the von Kármán
distribution conditioned on a stencil of rows already made (the last two in full, older rows
at exponentially growing distances more and more sparsely, down to ``STENCIL_DEPTH_PX``), so
the large scales along the wind are kept without keeping the screen. Only the stencil's depth
of rows is stored: memory does not grow with the sequence's length.

The screen is made from the covariance itself (no FFT grid), so there is no periodicity, no
anisotropy between along and across the wind, and no need for sub-harmonics: the low orders
(tip/tilt against L0) come with the covariance. The pupil window is cut out of the rows by one
affine warp (rotation by the wind direction, translation by v·t, scale to the output grid) with
bicubic interpolation, so shifts are continuous in time (OpenCV's bicubic warp places samples
to 1/32 px) and there are no integer-pixel stepping artefacts.

Geometry: arrays are indexed [y, x] (row, column), as the pupil and the Zernike basis
(``pupil.pixel_coordinates``). A layer's ``direction_deg`` is where its wind blows *toward*,
counter-clockwise from +x toward +y: 0° moves the pattern toward +x (increasing column), 90°
toward +y (increasing row).
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import linalg
from threadpoolctl import threadpool_limits

from benchctl.optics.phasescreen import von_karman_covariance

# Rows behind the new one that the stencil reaches (≈ 12 m at the default 1.17 cm pixel):
# beyond it the extrusion no longer sees the screen it continues.
STENCIL_DEPTH_PX = 1024
_NEAR_ROWS = (1, 2)
_FAR_ROWS = (3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, STENCIL_DEPTH_PX)
# Rows made per extrusion step, drawn jointly (exact given the stencil). Larger blocks save
# Python calls but cost flops (B is a full (m·W)² matrix): measured, one row per step is the
# fastest at the loop's screen width (134 px: 27 µs of CPU per row, 69 µs with blocks of 4).
BLOCK_ROWS = 1
_GUARD_PX = 3  # bicubic taps (one before, two after) plus rounding


@dataclass(frozen=True)
class Layer:
    """One turbulent layer: fraction of the total Cn² (weights sum to 1), wind speed (m/s) and
    the direction the wind blows toward (deg, counter-clockwise from +x toward +y)."""

    weight: float
    speed_m_s: float
    direction_deg: float = 0.0


_DISTANCES = (*_NEAR_ROWS, *_FAR_ROWS)


def _stencil(width_px: int, n_rows: int) -> tuple[tuple[int, np.ndarray], ...]:
    """(distance behind the new row, columns) of the first ``n_rows`` stencil rows."""
    out = []
    for d in _DISTANCES[:n_rows]:
        step = 1 if d in _NEAR_ROWS else max(1, d // 2)
        n = max(2, int(np.ceil((width_px - 1) / step)) + 1)
        out.append((d, np.unique(np.round(np.linspace(0, width_px - 1, n)).astype(int))))
    return tuple(out)


@lru_cache(maxsize=8)
def _covariance_table(width_px: int, pixel_m: float, L0_m: float) -> np.ndarray:
    """von Kármán covariance for r0 = 1 m at every integer offset (|Δrow|, |Δcolumn|) a block and
    its stencil can have, (STENCIL_DEPTH_PX + BLOCK_ROWS, width_px) rad²."""
    dy, dx = np.meshgrid(np.arange(STENCIL_DEPTH_PX + BLOCK_ROWS), np.arange(width_px), indexing="ij")
    return von_karman_covariance(np.hypot(dx, dy) * pixel_m, 1.0, L0_m)


@lru_cache(maxsize=64)
def _extrusion(width_px: int, pixel_m: float, L0_m: float, n_rows: int):
    """Stencil offsets and the matrices A (m·W, n_z), B (m·W, m·W) of the extrusion x = A z + B ε
    of m = BLOCK_ROWS new rows x (flattened) given the stencil values z, for r0 = 1 m (A does not
    depend on r0, B scales as r0^(−5/6)); ε ~ N(0, I). x is drawn from the exact conditional
    von Kármán distribution given z. ``n_rows``: how many stencil rows exist yet (fewer while
    the first rows are made). Offsets are flat buffer offsets from the block's first element."""
    stencil = _stencil(width_px, n_rows)
    m = BLOCK_ROWS * width_px
    x = np.concatenate([np.tile(np.arange(width_px), BLOCK_ROWS)] + [cols for _, cols in stencil])
    y = np.concatenate([np.repeat(np.arange(BLOCK_ROWS), width_px)] + [np.full(len(cols), -d) for d, cols in stencil])
    cov = _covariance_table(width_px, pixel_m, L0_m)[np.abs(y[:, None] - y[None, :]), np.abs(x[:, None] - x[None, :])]
    cxx = cov[:m, :m]
    # Small dense matrices: one BLAS thread is much faster than several on a loaded machine.
    with threadpool_limits(limits=1, user_api="blas"):
        if stencil:
            czz, cxz = cov[m:, m:], cov[:m, m:]
            a = linalg.cho_solve(linalg.cho_factor(czz), cxz.T).T
            conditional = cxx - a @ cxz.T
        else:
            a, conditional = np.zeros((m, 0)), cxx
        w, v = np.linalg.eigh((conditional + conditional.T) / 2)
    b = v * np.sqrt(np.clip(w, 0.0, None))
    offsets = np.concatenate([-d * width_px + cols for d, cols in stencil]) if stencil else np.zeros(0, int)
    # float32 halves the per-row cost; the screen's ~40 rad of large-scale phase keeps 4 µrad
    # resolution, and the extrusion is contracting, so rounding does not accumulate.
    return offsets.astype(np.intp), a.astype(np.float32), b.astype(np.float32)


class ExtrudedScreen:
    """One layer's infinite screen: ``rows(first, last)`` gives rows first … last (inclusive),
    (n, width_px) rad float32, making new rows as needed. Row n is n pixels upwind of row 0.

    Deterministic from ``seed``; rows older than the stencil depth are dropped, and asking for
    them starts the screen again from its seed (same rows, made again).
    """

    def __init__(self, width_px: int, pixel_m: float, r0_m: float, L0_m: float, seed: np.random.SeedSequence):
        self.width_px, self.pixel_m, self.r0_m, self.L0_m, self._seed = width_px, pixel_m, r0_m, L0_m, seed
        self._keep = STENCIL_DEPTH_PX + BLOCK_ROWS
        self._scale = r0_m ** (-5 / 6)
        self._restart()

    def _restart(self) -> None:
        self._rng = np.random.default_rng(self._seed)
        self._buffer = np.empty((2 * self._keep + 64 * BLOCK_ROWS, self.width_px), np.float32)
        self._base, self._made = 0, 0  # buffer row 0 holds screen row _base; rows < _made exist
        self._matrices, self._n_rows = None, -1

    def rows(self, first: int, last: int) -> np.ndarray:
        if first < 0 or last < first:
            raise ValueError(f"rows {first}..{last}: need 0 <= first <= last")
        if last - first + 1 > STENCIL_DEPTH_PX:
            raise ValueError(f"{last - first + 1} rows asked at once; the screen keeps {STENCIL_DEPTH_PX}")
        if first < self._base:
            self._restart()
        while self._made <= last:
            self._extrude()
        return self._buffer[first - self._base : last - self._base + 1]

    def _extrude(self) -> None:
        pos = self._made - self._base
        if pos + BLOCK_ROWS > len(self._buffer):
            # Keep only the stencil's depth: one block copy every ~STENCIL_DEPTH_PX rows.
            self._buffer[: self._keep] = self._buffer[pos - self._keep : pos]
            self._base += pos - self._keep
            pos = self._keep
        n_rows = bisect_right(_DISTANCES, self._made)
        if n_rows != self._n_rows:
            self._matrices = _extrusion(self.width_px, self.pixel_m, self.L0_m, n_rows)
            self._n_rows = n_rows
        offsets, a, b = self._matrices
        z = self._buffer.reshape(-1)[pos * self.width_px + offsets]
        block = a @ z + self._scale * (b @ self._rng.standard_normal(b.shape[1], np.float32))
        self._buffer[pos : pos + BLOCK_ROWS] = block.reshape(BLOCK_ROWS, self.width_px)
        self._made += BLOCK_ROWS


class FrozenFlow:
    """Turbulence phase over a pupil of diameter ``diameter_m`` at any time t >= 0.

    ``r0_m`` is the Fried parameter at the wavelength the phase is wanted in (see
    ``phasescreen.r0_at_wavelength``); each layer gets r0·weight^(−3/5). Screens are made at
    ``screen_pixel_m = diameter_m / screen_px_across`` and resampled to the requested output
    grid by ``phase(t_s, n_px)``. ``seed`` (int or SeedSequence) fixes every layer's screen.
    Cost per call: one warp per layer plus the rows the wind brought in; memory per layer
    ≈ (2·STENCIL_DEPTH_PX) × width × 4 bytes, whatever the duration.
    """

    def __init__(
        self,
        r0_m: float,
        layers: list[Layer],
        diameter_m: float,
        seed: int | np.random.SeedSequence,
        L0_m: float = 25.0,
        screen_px_across: int = 128,
    ):
        if not layers:
            raise ValueError("frozen flow needs at least one layer")
        total = sum(layer.weight for layer in layers)
        if not np.isclose(total, 1.0, atol=1e-6):
            raise ValueError(f"layer weights must sum to 1, got {total}")
        if any(layer.weight <= 0 or layer.speed_m_s < 0 for layer in layers):
            raise ValueError("layer weights must be > 0 and wind speeds >= 0")
        self.r0_m, self.layers, self.diameter_m = r0_m, layers, diameter_m
        self.screen_pixel_m = diameter_m / screen_px_across
        seeds = (seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)).spawn(len(layers))
        self._screens = []
        for layer, layer_seed in zip(layers, seeds, strict=True):
            c, s = np.cos(np.deg2rad(layer.direction_deg)), np.sin(np.deg2rad(layer.direction_deg))
            # The pupil's extent across and along the wind, in screen pixels.
            extent_px = screen_px_across * (abs(c) + abs(s))
            width_px = int(np.ceil(extent_px)) + 2 * _GUARD_PX
            screen = ExtrudedScreen(width_px, self.screen_pixel_m, r0_m * layer.weight ** (-3 / 5), L0_m, layer_seed)
            self._screens.append((layer, c, s, extent_px, screen))

    def phase(self, t_s: float, n_px: int) -> np.ndarray:
        """Total phase (n_px, n_px) in rad, float32, on a grid spanning the pupil diameter."""
        import cv2

        if t_s < 0:
            raise ValueError(f"t = {t_s} s: the sequence starts at t = 0")
        out = np.zeros((n_px, n_px), np.float32)
        k = (self.diameter_m / n_px) / self.screen_pixel_m  # screen px per output px
        centre = (n_px - 1) / 2
        for layer, c, s, extent_px, screen in self._screens:
            # Output pixel (x, y) relative to the pupil centre sees the layer at p = (x, y) − v t:
            # across the wind q = p·(−sin, cos), upwind u = −p·(cos, sin) = −(x c + y s) + v t.
            # Screen column (W − 1)/2 is q = 0; screen row n is u = n − extent/2 − guard.
            travel_px = layer.speed_m_s * t_s / self.screen_pixel_m
            u_min = travel_px - extent_px / 2
            first = max(0, int(np.floor(u_min + extent_px / 2 + _GUARD_PX)) - _GUARD_PX)
            last = int(np.ceil(u_min + extent_px / 2 + _GUARD_PX + extent_px)) + _GUARD_PX
            rows = screen.rows(first, last)
            row0 = travel_px + extent_px / 2 + _GUARD_PX - first  # row (in ``rows``) of u = v t
            a = k * np.array([[-s, c], [-c, -s]])  # (column, row) of ``rows`` per output (x, y)
            offset = np.array([(screen.width_px - 1) / 2, row0]) - a @ np.array([centre, centre])
            matrix = np.hstack([a, offset[:, None]])
            out += cv2.warpAffine(
                rows, matrix, (n_px, n_px), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT
            )
        return out
