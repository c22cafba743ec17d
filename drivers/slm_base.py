"""What every phase-only SLM driver shares: settings, LUT, wrapping, quantisation, safety.

A real driver and its simulated twin both derive from ``SLMBase`` and implement only the
methods that talk to the device (``_open_device``, ``_close_device``, ``_send``), so the
phase → level path the loop relies on is one piece of code, tested once for all drivers.

Phase is in radians at ``wavelength_m`` (the wavelength the LUT is calibrated for).
"""

from __future__ import annotations

import abc
from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from benchctl.optics.units import Length_m
from drivers.protocols import DeviceError, DriverContext

TWO_PI = 2.0 * np.pi
# Quantisation goes through a table of phase bins, this many per level: a nearest-level
# search per pixel (np.searchsorted) costs ~17 ms on a 560 × 560 pupil, the table ~1 ms,
# and the table's bin width (2π / 2^16 rad at 8 bits) is far below a level step.
_BINS_PER_LEVEL = 256
_QUANTISE_BLOCK_PX = 32768  # 256 KiB per float64 buffer


class SLMSettings(BaseModel):
    """Geometry and calibration common to phase-only SLMs (the YAML ``settings:`` of an SLM)."""

    model_config = ConfigDict(extra="forbid")

    shape_px: tuple[int, int] = Field((1152, 1920), description="(rows, cols) of the panel, px")
    pixel_pitch_m: Length_m = Field(9.2e-6, gt=0, description="pixel pitch, m (accepts '9.2um')")
    bit_depth: int = Field(8, ge=1, le=12, description="bits per pixel of the image sent to the panel")
    pupil_centre_px: tuple[int, int] | None = Field(
        None,
        description="(row, col) of the beam's pupil centre, px: the pupil region starts d//2 px "
        "above and left of it; default the panel centre",
    )
    pupil_diameter_px: int = Field(560, ge=2, description="side d of the square pupil region, px")
    lut_file: Path | None = Field(
        None,
        description="text LUT, phase in rad per level: one column (row = level) or two "
        "(level, phase); relative to the config file; default linear 2π·level/2^bits",
    )
    wavelength_m: Length_m = Field(635e-9, gt=0, description="wavelength the LUT is calibrated for, m")

    @model_validator(mode="after")
    def _pupil_fits(self) -> SLMSettings:
        rows, cols = self.shape_px
        if rows < 1 or cols < 1:
            raise ValueError(f"shape_px must be positive, got {self.shape_px}")
        d = self.pupil_diameter_px
        r, c = self.pupil_centre_px or (rows // 2, cols // 2)
        if not (r - d // 2 >= 0 and r - d // 2 + d <= rows and c - d // 2 >= 0 and c - d // 2 + d <= cols):
            raise ValueError(
                f"a {d} px pupil centred at (row {r}, col {c}) does not fit the "
                f"{rows} × {cols} panel; move pupil_centre_px or shrink pupil_diameter_px"
            )
        return self


class SLMBase(abc.ABC):
    """Phase-only SLM: ``write(phase_rad)`` wraps to [0, 2π), maps each pixel to the level
    whose LUT phase is nearest (circularly), and sends the full (rows, cols) level frame.

    ``write`` takes the full frame or just the pupil region (d, d); a pupil write recomputes
    only that region of a preallocated frame that stays flat elsewhere. Subclasses implement
    ``serial``, ``_open_device()``, ``_close_device()`` and ``_send(levels, wait)``.
    """

    kind: ClassVar[str] = "slm"
    summary: ClassVar[str] = "phase-only SLM"
    Settings: ClassVar[type[SLMSettings]] = SLMSettings

    def __init__(self, settings: SLMSettings, context: DriverContext):
        self.settings = settings
        self.context = context
        rows, cols = settings.shape_px
        d = settings.pupil_diameter_px
        r, c = settings.pupil_centre_px or (rows // 2, cols // 2)
        self._pupil_slices = (slice(r - d // 2, r - d // 2 + d), slice(c - d // 2, c - d // 2 + d))
        self._level_dtype = np.uint8 if settings.bit_depth <= 8 else np.uint16
        self._levels = np.zeros(settings.shape_px, self._level_dtype)
        self._levels_view = self._levels.view()
        self._levels_view.flags.writeable = False
        self._lut: np.ndarray | None = None  # read at open() (or first use), not here: no I/O
        self._is_open = False
        self._outside_dirty = False  # a full-frame write left non-flat levels outside the pupil
        self._block_f = np.empty(_QUANTISE_BLOCK_PX, np.float64)
        self._block_i = np.empty(_QUANTISE_BLOCK_PX, np.int64)

    # -- hardware hooks -------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def serial(self) -> str: ...

    @abc.abstractmethod
    def _open_device(self) -> None:
        """Connect to the device (load the SDK, find the board)."""

    @abc.abstractmethod
    def _close_device(self) -> None:
        """Release the device; called once per successful ``_open_device``."""

    @abc.abstractmethod
    def _send(self, levels: np.ndarray, wait: bool) -> None:
        """Show ``levels`` (rows, cols) of the level dtype; ``wait``: return once displayed.
        The array is reused by the next write: copy what must outlive the call."""

    # -- SLM protocol ---------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int]:
        return self.settings.shape_px

    @property
    def pixel_pitch_m(self) -> float:
        return self.settings.pixel_pitch_m

    @property
    def bit_depth(self) -> int:
        return self.settings.bit_depth

    @property
    def wavelength_m(self) -> float:
        return self.settings.wavelength_m

    @property
    def pupil_slices(self) -> tuple[slice, slice]:
        return self._pupil_slices

    @property
    def lut(self) -> np.ndarray:
        """(2**bit_depth,) phase in rad shown for each level (read-only)."""
        self._load_lut()
        return self._lut

    @property
    def is_open(self) -> bool:
        return self._is_open

    @property
    def flat_level(self) -> int:
        """The level whose LUT phase is nearest 0 (mod 2π): what ``safe_state`` shows."""
        self._load_lut()
        return int(self._level_table[0])

    @property
    def levels(self) -> np.ndarray:
        """Read-only view of the last level frame written (or attempted), (rows, cols)."""
        return self._levels_view

    def phase_written(self) -> np.ndarray:
        """(d, d) phase in rad of the pupil region, as the LUT maps the current levels."""
        return self.lut[self._levels[self._pupil_slices]]

    def open(self) -> None:
        """Connect and show a flat phase; does nothing if already open."""
        if self._is_open:
            return
        self._load_lut()
        self._open_device()
        self._is_open = True
        try:
            self.safe_state()
        except BaseException:
            self._is_open = False
            self._close_device()
            raise

    def close(self) -> None:
        """Show a flat phase, then release the device; does nothing if not open. The device
        is released even if flattening fails, and that failure is then raised."""
        if not self._is_open:
            return
        try:
            self.safe_state()
        finally:
            self._is_open = False
            self._close_device()

    def __enter__(self) -> SLMBase:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def safe_state(self) -> None:
        """Show phase 0 (the flat level) everywhere; nothing to do when not open."""
        if not self._is_open:
            return
        self._levels.fill(self._level_table[0])
        self._outside_dirty = False
        self._send(self._levels, True)

    def write(self, phase_rad: np.ndarray, wait: bool = True) -> None:
        """Show ``phase_rad`` (rad): the pupil region (d, d) or the full frame (rows, cols).

        Any real phase is accepted and wrapped; a wrong shape, a non-real dtype or a NaN/inf
        raises ValueError and leaves the SLM as it was.
        """
        if not self._is_open:
            raise DeviceError(f"{self._name}: not open; call open() (or use 'with') before write()")
        phase = self._checked(phase_rad)
        if phase.shape == self._pupil_shape:
            if self._outside_dirty:
                self._levels.fill(self._level_table[0])
                self._outside_dirty = False
            self._quantise(phase, self._levels[self._pupil_slices])
        else:
            self._quantise(phase, self._levels)
            self._outside_dirty = True
        self._send(self._levels, wait)

    # -- internals ------------------------------------------------------------------------
    @property
    def _name(self) -> str:
        return f"{type(self).__name__} {self.serial}"

    @property
    def _pupil_shape(self) -> tuple[int, int]:
        d = self.settings.pupil_diameter_px
        return (d, d)

    def _checked(self, phase_rad) -> np.ndarray:
        phase = np.asarray(phase_rad)
        if phase.dtype.kind not in "fiu":
            raise ValueError(
                f"{self._name}: phase must be real numbers in rad, got dtype {phase.dtype}; pass a float array"
            )
        if phase.shape not in (self._pupil_shape, self.shape):
            raise ValueError(
                f"{self._name}: phase shape {phase.shape} is neither the pupil {self._pupil_shape} "
                f"nor the full frame {self.shape}; pass one of those"
            )
        if not np.isfinite(phase).all():
            raise ValueError(f"{self._name}: phase contains NaN or inf; fix the phase before writing it")
        return phase

    def _quantise(self, phase: np.ndarray, out: np.ndarray) -> None:
        """Write into ``out`` the level of the nearest LUT phase to each pixel. The bin index
        modulo the power-of-two table size is the wrap to [0, 2π). Rows go in blocks of
        ``_QUANTISE_BLOCK_PX`` through two preallocated buffers, which stay in the core's L2
        cache between the passes (a third faster for a 560 px pupil than whole-array passes)."""
        rows = max(1, _QUANTISE_BLOCK_PX // phase.shape[1])
        wrap = self._level_table.size - 1
        for r in range(0, phase.shape[0], rows):
            block = phase[r : r + rows]
            bins_f = self._block_f[: block.size].reshape(block.shape)
            bins = self._block_i[: block.size].reshape(block.shape)
            np.multiply(block, self._bins_per_rad, out=bins_f, dtype=np.float64)
            bins_f += self._bin_offset  # keeps phases > −2^20·2π rad positive, so truncation is floor
            bins[...] = bins_f
            bins &= wrap
            np.take(self._level_table, bins, out=out[r : r + rows], mode="clip")

    def _load_lut(self) -> None:
        if self._lut is not None:
            return
        lut = self._read_lut() if self.settings.lut_file else self._default_lut()
        lut.flags.writeable = False
        n_bins = _BINS_PER_LEVEL * lut.size
        centres = (np.arange(n_bins) + 0.5) * (TWO_PI / n_bins)
        usable = lut[: self._usable_levels()]
        self._level_table = _nearest_levels(usable, centres).astype(self._level_dtype)
        # Phase 0 must show the truly nearest level, not that of the first bin's centre.
        self._level_table[0] = self._flat_level_of(usable)
        self._bins_per_rad = n_bins / TWO_PI
        self._bin_offset = float(n_bins * 2**20)
        self._levels.fill(self._level_table[0])
        self._lut = lut

    def _default_lut(self) -> np.ndarray:
        """Phase per level without a ``lut_file``: linear, 2π·level/2^bits, rad."""
        return TWO_PI * np.arange(2**self.bit_depth) / 2**self.bit_depth

    def _usable_levels(self) -> int:
        """Levels 0 … n−1 that quantisation may choose (a panel whose 2π is reached below
        its top level shows the levels above it as phases past 2π, never needed)."""
        return 2**self.bit_depth

    def _read_lut(self) -> np.ndarray:
        path = Path(self.settings.lut_file)
        if not path.is_absolute():
            path = Path(self.context.config_dir) / path
        n = 2**self.bit_depth
        where = f"{self._name}: lut_file {str(path)!r}"
        table = _read_table(path, where)
        if table.shape[1] not in (1, 2):
            raise ValueError(f"{where} has {table.shape[1]} columns; expected 1 (phase per level) or 2 (level, phase)")
        if table.shape[0] != n:
            raise ValueError(
                f"{where} has {table.shape[0]} rows; expected {n}, one per level at bit_depth {self.bit_depth}"
            )
        if table.shape[1] == 2:
            order = np.argsort(table[:, 0])
            if not np.array_equal(table[order, 0], np.arange(n)):
                raise ValueError(f"{where}: its levels must be 0 … {n - 1}, each once")
            table = table[order, 1:]
        if not np.isfinite(table).all():
            raise ValueError(f"{where} holds a NaN or inf phase; fix the file")
        return table[:, 0].astype(np.float64)

    @staticmethod
    def _flat_level_of(lut: np.ndarray) -> int:
        return int(np.argmin(np.abs(np.angle(np.exp(1j * lut)))))


_MAX_LUT_BYTES = 1 << 20  # a 12-bit two-column LUT is ~100 kB


def _read_table(path: Path, where: str) -> np.ndarray:
    """The numbers of a text LUT as a (rows, columns) array. Errors name the line, never
    quote it: a wrong ``lut_file`` must not print what another file holds."""
    if path.is_dir() or (path.exists() and not path.is_file()):
        raise ValueError(f"{where} is not a regular file; give the LUT's text file")
    try:
        if path.stat().st_size > _MAX_LUT_BYTES:
            raise ValueError(f"{where} is {path.stat().st_size} bytes, too large for a LUT; check the path")
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"{where} does not exist; fix the path (relative to the config file)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{where} cannot be read ({type(exc).__name__}); fix the path or the file") from None
    rows = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            rows.append([float(v) for v in line.replace(",", " ").split()])
        except ValueError:
            raise ValueError(
                f"{where}: line {number} is not numbers; a LUT holds one phase (rad) per line, or a level and a phase"
            ) from None
        if len(rows[-1]) != len(rows[0]):
            raise ValueError(
                f"{where}: line {number} has {len(rows[-1])} columns, line 1 of the table "
                f"{len(rows[0])}; give every line the same columns"
            )
    if not rows:
        raise ValueError(f"{where} holds no numbers; a LUT holds one phase (rad) per level")
    return np.array(rows, np.float64)


def _nearest_levels(lut: np.ndarray, phase: np.ndarray) -> np.ndarray:
    """Index of the LUT entry circularly nearest each phase in [0, 2π) (exact; for tables)."""
    wrapped = np.mod(lut, TWO_PI)
    order = np.argsort(wrapped, kind="stable")
    u = wrapped[order]
    # Neighbours across the wrap, so that a phase just below 2π can pick a level near 0.
    ext_u = np.concatenate([[u[-1] - TWO_PI], u, [u[0] + TWO_PI]])
    ext_level = np.concatenate([[order[-1]], order, [order[0]]])
    edges = (ext_u[1:] + ext_u[:-1]) / 2
    return ext_level[np.searchsorted(edges, phase, side="right")]
