"""Physics of the simulated light path, each against an independent computation or an analytic value."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
from _drivers_fixtures import sim_bench, zernike_phase

from benchctl.optics.noise import photons
from benchctl.optics.presets import get_preset
from benchctl.optics.psf import marechal_strehl, strehl_ratio
from benchctl.optics.pupil import circular_pupil
from benchctl.optics.pywfs import PyramidWFS
from benchctl.optics.resample import resize, resize_field
from drivers import registry
from drivers.protocols import DriverContext
from drivers.sim.settings import SimulationSettings

D_SLM = 560  # SLM pupil region, px (HSP1920 twin default)


def quadrant_moments(image, x, y, membership):
    """Flux and (x, y) centroid of each quadrant, in the order (−,−), (+,−), (−,+), (+,+) of (x, y)."""
    flux, centroid = [], []
    for sy in (-1, 1):
        for sx in (-1, 1):
            w = image * membership(sx, sy)
            flux.append(w.sum())
            centroid.append(((w * x).sum() / w.sum(), (w * y).sum() / w.sum()))
    return np.array(flux), np.array(centroid)


@pytest.mark.parametrize("preset_name", ["compact", "paper"])
def test_flat_slm_gives_four_equal_subpupils_where_the_geometry_puts_them(preset_name):
    shift_px, rotation_deg, magnification = (3.3, -2.7), 1.5, 1.02
    bench = sim_bench(
        {
            "preset": preset_name,
            "misregistration": {
                "shift_px": list(shift_px),
                "rotation_deg": rotation_deg,
                "magnification": magnification,
            },
        },
        wfs={"pixel_format": "Mono12", "gain_adu_per_e": 1.0},
    )
    with bench:
        image = bench.wfs_camera.grab().data.astype(np.float64)
    assert image.max() < 4095  # unsaturated, so centroids are unbiased

    # Independent expectation: the model frame's quadrant centroids (the light, not the
    # geometric pupils: light diffracted towards the apex pulls them inwards), mapped by
    # scale 110/N · magnification, rotation about the ROI centre, then the shift.
    preset = get_preset(preset_name)
    n, f = preset.subpupil_px, preset.frame_px
    model = PyramidWFS(n, preset.fft_px, preset.separation_px).forward_field(aperture_on_model_grid(n))
    yy, xx = np.mgrid[0:f, 0:f].astype(float)
    c_model = (f - 1) / 2
    model_flux, model_centroids = quadrant_moments(
        model, xx, yy, lambda sx, sy: (np.sign(xx - c_model) == sx) & (np.sign(yy - c_model) == sy)
    )
    np.testing.assert_allclose(model_flux / model_flux.sum(), 0.25, atol=1e-6)

    t = np.deg2rad(rotation_deg)
    rot = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    h, w = image.shape
    c_camera = np.array([(w - 1) / 2 + shift_px[0], (h - 1) / 2 + shift_px[1]])
    expected = c_camera + (rot @ (model_centroids - c_model).T).T * (110 / n * magnification)

    # Camera quadrants split along the rotated axes through the shifted centre; pixels on a
    # split line are shared by area (5 × 5 sub-samples), or the cut would bias centroids.
    y_cam, x_cam = np.mgrid[0:h, 0:w].astype(float)
    offsets = (np.arange(5) + 0.5) / 5 - 0.5

    def membership(sx, sy):
        share = np.zeros_like(image)
        for dy in offsets:
            for dx in offsets:
                u = np.cos(t) * (x_cam + dx - c_camera[0]) + np.sin(t) * (y_cam + dy - c_camera[1])
                v = -np.sin(t) * (x_cam + dx - c_camera[0]) + np.cos(t) * (y_cam + dy - c_camera[1])
                share += (np.sign(u) == sx) & (np.sign(v) == sy)
        return share / offsets.size**2

    flux, centroids = quadrant_moments(image, x_cam, y_cam, membership)
    np.testing.assert_allclose(flux / flux.sum(), 0.25, atol=1e-3)
    assert np.abs(centroids - expected).max() < 0.1
    # Flux is conserved by the placement: ADU = gain · photons of the model frame.
    expected_photons = model.sum() * photons(1.0, 0.0, bench.wfs_camera.exposure_s, 1e10)
    assert image.sum() == pytest.approx(expected_photons, rel=5e-3)


def aperture_on_model_grid(n: int) -> np.ndarray:
    """Flat field through the aperture stop (the disc inscribed in the SLM pupil region),
    area-averaged onto the n px model grid: rim pixels are partly lit."""
    return resize(circular_pupil(D_SLM).astype(np.float32), (n, n)).astype(np.complex64)


@pytest.mark.parametrize("bit_depth", [8, 12])
def test_phase_written_on_the_slm_is_the_phase_the_model_sees(bit_depth):
    # 8-bit levels (uint8) and 12-bit levels (uint16) take different lookups to the field.
    smooth = zernike_phase(D_SLM, {2: 6.0, 4: 4.0, 7: 3.0, 11: 2.5})  # peaks beyond ±π: wraps
    y, x = np.mgrid[0:D_SLM, 0:D_SLM]
    phase = smooth + 2 * np.pi * ((x > D_SLM / 3).astype(int) - 2 * (y > D_SLM / 2))  # whole-wave steps
    bench = sim_bench(slm={"bit_depth": bit_depth})
    with bench:
        bench.slm.write(phase)
        seen = bench.slm.light_path.model_field()
    n = get_preset("compact").subpupil_px
    expected = resize_field(circular_pupil(D_SLM) * np.exp(1j * phase), (n, n))  # the stop is on the SLM
    pupil = circular_pupil(n)
    error = np.angle(seen * np.conj(expected))[pupil]
    # Rounding to levels 2π/2^bits apart errs by step/√12 rms per SLM pixel (7.1 mrad at 8
    # bits, 0.44 at 12); a model pixel averages ~200 of them, which can only lower it.
    assert np.sqrt(np.mean(error**2)) < 2 * np.pi / 2**bit_depth / np.sqrt(12)


@pytest.mark.parametrize("columns", [1, 2])
def test_lut_file_sets_the_phase_of_each_level(tmp_path, columns):
    levels = np.arange(256)
    lut = 2 * np.pi * (levels / 256) ** 1.2  # a non-linear calibration
    np.savetxt(tmp_path / "slm.lut", np.column_stack([levels, lut]) if columns == 2 else lut)
    context = DriverContext(config_dir=str(tmp_path))
    slm = registry.build("sim-slm", {"lut_file": "slm.lut"}, context)  # relative to the config dir
    with slm:
        np.testing.assert_allclose(slm.lut, lut)
        slm.write(np.full((D_SLM, D_SLM), 2.0))
        nearest = int(np.argmin(np.abs(lut - 2.0)))
        assert (slm.levels[slm.pupil_slices] == nearest).all()
        seen = slm.light_path.model_field()[circular_pupil(get_preset("compact").subpupil_px)]
        np.testing.assert_allclose(np.angle(seen), lut[nearest], atol=1e-5)


def test_bad_lut_file_is_refused_at_open_naming_the_key(tmp_path):
    np.savetxt(tmp_path / "short.lut", np.zeros(255))
    slm = registry.build("sim-slm", {"lut_file": str(tmp_path / "short.lut")}, DriverContext())
    with pytest.raises(ValueError, match="lut_file .* 255 rows"):
        slm.open()
    assert not slm.is_open


def test_photon_noise_is_poisson_times_gain():
    gain, offset, magnitude, exposure_s = 2.0, 100.0, 2.5, 1e-3
    bench = sim_bench(
        {"source": {"magnitude": magnitude}, "seed": 3},
        wfs={"pixel_format": "Mono12", "gain_adu_per_e": gain, "offset_adu": offset, "roi_shape_px": [240, 240]},
    )
    with bench:
        frames = np.stack([bench.wfs_camera.grab().data for _ in range(200)]).astype(np.float64)
    mean, var = frames.mean(axis=0), frames.var(axis=0, ddof=1)
    signal = mean - offset
    lit = signal > 20 * gain
    assert lit.sum() > 1000
    # Poisson × gain: var = gain · (gain · N_e) = gain · signal, plus 1/12 ADU² of rounding.
    slope = np.sum((var[lit] - 1 / 12) * signal[lit]) / np.sum(signal[lit] ** 2)
    assert slope == pytest.approx(gain, rel=0.03)
    # And the mean is the magnitude's photon count: F0 · 10^(−0.4 m) · T_e · (frame flux).
    preset = get_preset("compact")
    n = preset.subpupil_px
    model_flux = PyramidWFS(n, preset.fft_px, preset.separation_px).forward_field(aperture_on_model_grid(n)).sum()
    assert signal.sum() / gain == pytest.approx(model_flux * photons(1.0, magnitude, exposure_s, 1e10), rel=0.01)


@pytest.mark.parametrize("pixel_format, dtype, full_scale", [("Mono8", np.uint8, 255), ("Mono12", np.uint16, 4095)])
def test_bright_source_saturates_at_the_pixel_format(pixel_format, dtype, full_scale):
    bench = sim_bench({"source": {"magnitude": -6.0}}, wfs={"pixel_format": pixel_format})
    with bench:
        image = bench.wfs_camera.grab().data
    assert image.dtype == dtype
    assert image.max() == full_scale
    # Pupil interiors are far above full well: clipped at full scale, never wrapped to small values.
    centre = image[310 - 55 - 20 : 310 - 55 + 20, 310 - 55 - 20 : 310 - 55 + 20]
    assert (centre == full_scale).all()


def test_science_camera_of_a_flat_slm_is_the_reference():
    bench = sim_bench()
    with bench:
        image = bench.science_camera.grab().data
        reference = bench.slm.light_path.psf_reference()
    assert reference.shape == image.shape and reference.dtype == image.dtype
    assert strehl_ratio(image, reference) == pytest.approx(1.0, abs=1e-3)


def test_science_strehl_of_a_small_defocus_is_marechal():
    bench = sim_bench({"source": {"magnitude": None}}, science={"offset_adu": 10.0})
    defocus = zernike_phase(D_SLM, {4: 0.3})
    n = get_preset("compact").subpupil_px
    seen_phase = np.angle(resize_field(np.exp(1j * defocus), (n, n)))[circular_pupil(n)]
    sigma_rad = seen_phase.std()  # rms over the model pupil, the aperture the PSF is made with
    with bench:
        bench.slm.write(defocus)
        image = bench.science_camera.grab().data
        reference = bench.slm.light_path.psf_reference()
    strehl = strehl_ratio(image, reference, background=10.0)
    assert strehl == pytest.approx(marechal_strehl(sigma_rad), rel=0.02)


def test_latency_of_one_frame_shows_the_previous_state_for_one_frame():
    tilt = zernike_phase(D_SLM, {2: 2.0})
    coma = zernike_phase(D_SLM, {7: 1.0})
    delayed, direct = sim_bench({"latency_frames": 1}), sim_bench()
    with delayed, direct:
        flat_image = direct.wfs_camera.grab().data
        delayed.slm.write(tilt)
        assert np.array_equal(delayed.wfs_camera.grab().data, flat_image)  # still the flat from open()
        direct.slm.write(tilt)
        tilt_image = direct.wfs_camera.grab().data
        assert not np.array_equal(tilt_image, flat_image)
        delayed.slm.write(coma)
        assert np.array_equal(delayed.wfs_camera.grab().data, tilt_image)
        # Settling counts WFS frames, not writes: one more frame and the coma shows, as a
        # calibration's settle frame expects.
        direct.slm.write(coma)
        assert np.array_equal(delayed.wfs_camera.grab().data, direct.wfs_camera.grab().data)


def test_device_clock_advances_by_each_exposure():
    bench = sim_bench()
    with bench:
        bench.wfs_camera.set_exposure(2e-3)
        first, second = bench.wfs_camera.grab(), bench.wfs_camera.grab()
        science = bench.science_camera.grab()
    assert second.device_timestamp_ns - first.device_timestamp_ns == 2_000_000
    assert science.device_timestamp_ns - second.device_timestamp_ns == 1_000_000  # science exposes 1 ms


def test_noise_is_seeded():
    def frame(seed):
        with sim_bench({"source": {"magnitude": 4.0}, "seed": seed}) as bench:
            return bench.wfs_camera.grab().data

    assert np.array_equal(frame(7), frame(7))
    assert not np.array_equal(frame(7), frame(8))


def test_simulation_settings_parse_units_and_reject_unknown_keys():
    settings = SimulationSettings.model_validate(
        {"modulation_lambda_over_d": "3 lambda/D", "misregistration": {"rotation_deg": "0.01rad"}}
    )
    assert settings.modulation_lambda_over_d == 3.0
    assert settings.misregistration.rotation_deg == pytest.approx(np.rad2deg(0.01))
    with pytest.raises(pydantic.ValidationError, match="shfit_px"):
        SimulationSettings.model_validate({"misregistration": {"shfit_px": [1, 2]}})
    with pytest.raises(pydantic.ValidationError, match="latency_frames"):
        SimulationSettings.model_validate({"latency_frames": -1})


def test_modulation_setting_reaches_the_pyramid():
    bench = sim_bench({"modulation_lambda_over_d": "3 lambda/D"})
    preset = get_preset("compact")
    n = preset.subpupil_px
    independent = PyramidWFS(n, preset.fft_px, preset.separation_px, 3.0).forward_field(aperture_on_model_grid(n))
    with bench:
        np.testing.assert_allclose(bench.slm.light_path.wfs_model_frame(), independent, rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize("photon_noise", [False, True])
def test_science_camera_sees_photon_noise_only_when_asked(photon_noise):
    """The paper's SNR is the WFS's; its Strehl is that of the PSF. With a faint source the
    WFS twin is noisy either way, the science twin only with ``science.photon_noise``."""
    bench = sim_bench({"source": {"magnitude": 6.0}, "science": {"photon_noise": photon_noise}})
    with bench:
        science = [bench.science_camera.grab().data.astype(float) for _ in range(2)]
        wfs = [bench.wfs_camera.grab().data.astype(float) for _ in range(2)]
    assert np.abs(wfs[0] - wfs[1]).max() > 0
    assert (np.abs(science[0] - science[1]).max() > 0) == photon_noise
