"""One contract for every registered driver, twin and real alike (parity is tested, not hoped for).

Every entry point in ``benchctl.drivers`` is collected. A driver that needs more than its
default settings and a fresh ``DriverContext`` to run in CI (a real driver against the fake
of its real interface) has an entry in ``tests/_driver_fakes.py``.
"""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
from _driver_fakes import context_for
from _drivers_fixtures import circular_distance

from drivers import registry
from drivers.camera_base import BITS
from drivers.protocols import SLM, Camera, DeviceError

DRIVERS = sorted(registry.available())
CAMERAS = [name for name in DRIVERS if registry.load(name).kind == "camera"]
SLMS = [name for name in DRIVERS if registry.load(name).kind == "slm"]


def make(name: str, request):
    context, settings = context_for(name, request)
    return registry.build(name, settings, context)


def max_half_gap_rad(lut: np.ndarray) -> float:
    """Largest distance from any phase to its nearest LUT level, rad."""
    u = np.sort(np.mod(lut, 2 * np.pi))
    return float(np.max(np.diff(np.concatenate([u, [u[0] + 2 * np.pi]]))) / 2)


def flat_level(lut: np.ndarray) -> int:
    return int(np.argmin(circular_distance(lut, 0.0)))


# -- every driver ---------------------------------------------------------------------------
@pytest.mark.parametrize("name", DRIVERS)
def test_declares_the_driver_contract(name, request):
    cls = registry.load(name)
    assert isinstance(cls.summary, str) and cls.summary
    assert cls.kind in ("camera", "slm")
    with pytest.raises(pydantic.ValidationError, match="no_such_key"):
        cls.Settings.model_validate({"no_such_key": 1})


@pytest.mark.parametrize("name", DRIVERS)
def test_implements_its_protocol(name, request):
    # The contract is the Protocol, not a base class: a driver may share drivers.camera_base
    # or drivers.slm_base, or implement the protocol on its own.
    device = make(name, request)
    protocol, other = (Camera, SLM) if device.kind == "camera" else (SLM, Camera)
    assert isinstance(device, protocol)
    assert not isinstance(device, other)
    assert isinstance(device.serial, str) and device.serial


@pytest.mark.parametrize("name", DRIVERS)
def test_open_and_close_are_idempotent(name, request):
    device = make(name, request)
    device.close()  # closing an unopened device is harmless
    device.open()
    device.open()
    assert device.is_open
    device.close()
    device.close()
    assert not device.is_open
    device.open()  # and it can be opened again
    device.close()


@pytest.mark.parametrize("name", DRIVERS)
def test_context_manager_opens_and_closes(name, request):
    device = make(name, request)
    with device as entered:
        assert entered is device and device.is_open
    assert not device.is_open


@pytest.mark.parametrize("name", DRIVERS)
def test_use_when_closed_raises_device_error(name, request):
    device = make(name, request)

    def use():
        if device.kind == "camera":
            device.grab(timeout_s=1.0)
        else:
            device.write(np.zeros(device.shape))

    with pytest.raises(DeviceError, match="not open"):
        use()
    with device:
        use()
    with pytest.raises(DeviceError, match="not open"):
        use()


# -- cameras ----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", CAMERAS)
def test_grab_delivers_device_frames(name, request):
    camera = make(name, request)
    with camera:
        frames = [camera.grab(timeout_s=1.0) for _ in range(3)]
        stats = camera.stats
    expected_dtype = np.uint8 if camera.pixel_format == "Mono8" else np.uint16
    for frame in frames:
        assert frame.data.dtype == expected_dtype and frame.data.shape == camera.shape
        assert int(frame.data.max()) <= 2 ** BITS[camera.pixel_format] - 1  # LSB-aligned
        assert frame.pixel_format == camera.pixel_format
        assert frame.exposure_s == camera.exposure_s
    ids = [f.frame_id for f in frames]
    assert ids == sorted(set(ids))
    stamps = [f.device_timestamp_ns for f in frames]
    assert stamps == sorted(stamps)
    assert (stats.frames, stats.drops, stats.timeouts) == (3, 0, 0)


@pytest.mark.parametrize("name", CAMERAS)
def test_stats_restart_at_open(name, request):
    camera = make(name, request)
    with camera:
        camera.grab(timeout_s=1.0)
    with camera:
        assert camera.stats.frames == 0
        camera.grab(timeout_s=1.0)
        assert camera.stats.frames == 1


@pytest.mark.parametrize("name", CAMERAS)
def test_exposure_is_bounds_checked(name, request):
    camera = make(name, request)
    lo, hi = camera.exposure_range_s
    with camera:
        before = camera.exposure_s
        for bad in (lo / 2, hi * 2, -1.0, float("nan")):
            with pytest.raises(ValueError, match="exposure"):
                camera.set_exposure(bad)
            assert camera.exposure_s == before
        target = min(hi, max(lo, before / 2))
        camera.set_exposure(target)
        assert camera.exposure_s == target
        assert camera.grab(timeout_s=1.0).exposure_s == target


# -- SLMs -----------------------------------------------------------------------------------
@pytest.mark.parametrize("name", SLMS)
def test_slm_geometry_and_lut(name, request):
    slm = make(name, request)
    rows, cols = slm.pupil_slices
    assert 0 <= rows.start < rows.stop <= slm.shape[0] and 0 <= cols.start < cols.stop <= slm.shape[1]
    assert slm.lut.shape == (2**slm.bit_depth,) and np.isfinite(slm.lut).all()
    assert not slm.lut.flags.writeable
    assert slm.pixel_pitch_m > 0


@pytest.mark.parametrize("name", SLMS)
def test_slm_opens_flat_and_levels_are_read_only(name, request):
    slm = make(name, request)
    with slm:
        assert (slm.levels == flat_level(slm.lut)).all()
        with pytest.raises(ValueError):
            slm.levels[0, 0] = 1


@pytest.mark.parametrize("name", SLMS)
def test_write_wraps_and_quantises_to_the_nearest_level(name, request):
    slm = make(name, request)
    rows, cols = slm.pupil_slices
    phase = np.random.default_rng(1).uniform(-20, 20, (rows.stop - rows.start, cols.stop - cols.start))
    with slm:
        slm.write(phase)
        levels = slm.levels[rows, cols].copy()
        written = slm.phase_written()
        # Nearest: no level is closer than the chosen one (checked on a sample of pixels).
        sample = phase.ravel()[:: max(1, phase.size // 2000)]
        chosen = circular_distance(slm.lut[levels.ravel()[:: max(1, phase.size // 2000)]], sample)
        best = circular_distance(slm.lut[None, :], sample[:, None]).min(axis=1)
        step = max_half_gap_rad(slm.lut)
        assert np.all(chosen <= best + step / 64)
        assert circular_distance(written, phase).max() <= step * (1 + 1 / 64)
        for k in (1, -3):  # whole waves change nothing
            slm.write(phase + 2 * np.pi * k)
            assert np.mean(slm.levels[rows, cols] != levels) < 1e-4


@pytest.mark.parametrize("name", SLMS)
def test_full_frame_write_and_pupil_write_keeps_outside_flat(name, request):
    slm = make(name, request)
    flat = flat_level(slm.lut)
    with slm:
        slm.write(np.full(slm.shape, np.pi / 2))
        assert (slm.levels != flat).all()
        rows, cols = slm.pupil_slices
        slm.write(np.zeros((rows.stop - rows.start, cols.stop - cols.start)))
        assert (slm.levels == flat).all()


@pytest.mark.parametrize("name", SLMS)
@pytest.mark.parametrize("bad", ["wrong_shape", "1d", "3d", "complex", "nan", "inf", "text"])
def test_bad_phase_raises_value_error_and_changes_nothing(name, bad, request):
    slm = make(name, request)
    rows, cols = slm.pupil_slices
    d = (rows.stop - rows.start, cols.stop - cols.start)
    phase = {
        "wrong_shape": np.zeros((d[0] + 1, d[1])),
        "1d": np.zeros(d[0]),
        "3d": np.zeros((2, *d)),
        "complex": np.zeros(d, complex),
        "nan": np.full(d, np.nan),
        "inf": np.full(d, np.inf),
        "text": np.full(d, "x"),
    }[bad]
    with slm:
        slm.write(np.full(d, 1.0))
        before = slm.levels.copy()
        with pytest.raises(ValueError, match=type(slm).__name__):
            slm.write(phase)
        assert np.array_equal(slm.levels, before)


@pytest.mark.parametrize("name", SLMS)
def test_safe_state_and_exit_leave_the_slm_flat(name, request):
    slm = make(name, request)
    rows, cols = slm.pupil_slices
    random = np.random.default_rng(2).uniform(0, 6, (rows.stop - rows.start, cols.stop - cols.start))
    flat = flat_level(slm.lut)
    with slm:
        slm.write(random)
        slm.safe_state()
        assert (slm.levels == flat).all()
        assert circular_distance(slm.phase_written(), 0.0).max() <= max_half_gap_rad(slm.lut)
        slm.write(random)
    assert (slm.levels == flat).all()


# -- the protocol is what is checked --------------------------------------------------------
class _ProtocolOnlyCamera:
    """A camera that shares no base class with the registered ones: every member of the
    Camera protocol and nothing else."""

    kind = "camera"
    shape = (4, 4)
    pixel_format = "Mono8"
    exposure_s = 1e-3
    serial = "protocol-only"
    is_open = False

    def open(self) -> None: ...
    def close(self) -> None: ...
    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None: ...
    def grab(self, timeout_s=1.0): ...
    def set_exposure(self, exposure_s) -> None: ...

    @property
    def stats(self):
        return None


def test_the_protocol_not_a_base_class_decides():
    assert isinstance(_ProtocolOnlyCamera(), Camera)

    class NoGrab(_ProtocolOnlyCamera):
        grab = None  # a member set to None is absent to runtime_checkable protocols

    class NoContext(_ProtocolOnlyCamera):
        __exit__ = None

    assert not isinstance(NoGrab(), Camera)
    assert not isinstance(NoContext(), Camera)
