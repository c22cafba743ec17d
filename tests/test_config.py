"""Bench configs: defaults, the packaged configs, one-line errors that name file, line and key
for each class of mistake, path resolution, the config hash and building the bench."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from benchctl.config import BenchConfig, ConfigError, LoadedConfig, config_hash, load_config, open_bench

CONFIGS = Path(__file__).resolve().parents[1] / "benchctl" / "configs"

MINIMAL = """\
name: test
slm:
  driver: sim-slm
wfs_camera:
  driver: sim-wfs-camera
science_camera:
  driver: sim-science-camera
simulation:
  seed: 3
"""


def with_settings(driver: str, settings: str, text: str = MINIMAL) -> str:
    """MINIMAL with ``settings`` (YAML lines, 4-space indented) under the device using ``driver``."""
    return text.replace(f"  driver: {driver}\n", f"  driver: {driver}\n  settings:\n    {settings}\n")


def write(tmp_path: Path, text: str, name: str = "bench.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def error_of(tmp_path: Path, text: str) -> str:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as caught:
        load_config(path)
    message = str(caught.value)
    assert "\n" not in message, "a config error is one line"
    assert message.startswith(str(path)), "a config error names the file first"
    return message


# -- defaults and the packaged configs ---------------------------------------------------------


def test_default_is_the_packaged_sim_config():
    loaded = load_config(None)
    config = loaded.config
    assert loaded.source == "sim.yaml (packaged)" and loaded.warnings == () and loaded.missing_drivers == {}
    assert loaded.config_dir == CONFIGS
    assert (config.name, config.preset) == ("sim", "compact")
    assert (config.telescope.diameter_m, config.telescope.wavelength_m) == pytest.approx((1.5, 550e-9))
    assert config.simulation.modulation_lambda_over_d == 0.0
    assert config.simulation.preset == "compact"  # filled in from the bench's preset
    assert config.loop.rate_hz == 250.0 and config.loop.wind_speeds_m_s == [5.0, 10.0]


def test_every_field_has_a_default_but_the_bench_itself():
    config = BenchConfig.model_validate(yaml.safe_load(MINIMAL))
    assert config.telescope.diameter_m == 1.5 and config.telescope.wavelength_m == pytest.approx(550e-9)
    assert config.telescope.central_obstruction == 0.0
    c = config.calibration
    assert (c.modes, c.amplitude_rad, c.averages, c.settle_frames, c.method, c.rcond, c.tikhonov_alpha) == (
        209,
        0.1,
        1,
        1,
        "tsvd",
        1e-3,
        1e-2,
    )
    lp = config.loop
    assert (lp.gain, lp.leak, lp.clip_rad, lp.close_at_frame, lp.frames, lp.rate_hz) == (
        0.5,
        0.0,
        None,
        100,
        1000,
        250.0,
    )
    assert (lp.wind_speeds_m_s, lp.wind_directions_deg, lp.L0_m) == ([5.0, 10.0], [0.0, 90.0], 25.0)
    assert (lp.divergence_residual_ratio, lp.divergence_command_rad) == (1.5, 50.0)
    assert config.data_dir == "benchctl-data" and config.preset == "compact"


def test_driver_and_simulation_defaults_are_filled_in(tmp_path):
    config = load_config(write(tmp_path, MINIMAL)).config
    assert config.wfs_camera.settings["roi_shape_px"] == [620, 620]
    assert config.slm.settings["pupil_diameter_px"] == 560
    assert config.simulation.seed == 3 and config.simulation.science.pad_factor == 4


def test_sim_modulated_config():
    loaded = load_config(CONFIGS / "sim-modulated.yaml")
    assert loaded.warnings == ()
    assert loaded.config.simulation.modulation_lambda_over_d == 3.0


def test_pulpos_validates_with_the_real_drivers():
    loaded = load_config(CONFIGS / "pulpos.yaml")
    config = loaded.config
    assert config.preset == "paper" and config.telescope.wavelength_m == pytest.approx(635e-9)
    assert config.simulation is None
    assert loaded.missing_drivers == {} and loaded.warnings == ()
    assert (config.slm.driver, config.wfs_camera.driver, config.science_camera.driver) == (
        "meadowlark-slm",
        "emergent-camera",
        "emergent-camera",
    )
    # Path settings are resolved against the config's folder; a Windows path is absolute as it is.
    assert config.slm.settings["sdk_lut_file"] == str(CONFIGS / "luts" / "slm_at635.lut")
    assert config.slm.settings["sdk_path"].startswith("C:\\Program Files")
    assert config.science_camera.settings["psf_reference_file"] == str(CONFIGS / "psf_reference.npy")


def test_unknown_driver_is_a_warning_to_validate_and_an_error_to_build(tmp_path):
    path = write(tmp_path, MINIMAL.replace("driver: sim-slm", "driver: acme-slm"))
    loaded = load_config(path)
    assert loaded.warnings == (
        f"{path}:3: slm.driver: driver 'acme-slm' is not installed; its settings are not checked",
    )
    with pytest.raises(ConfigError) as caught:
        open_bench(loaded)
    message = str(caught.value)
    assert message.startswith(f"{path}:3: slm.driver: driver 'acme-slm' is not installed (installed: ")
    assert "sim-slm" in message and "install the package that provides it" in message


# -- each class of mistake: one line naming file, line and key -------------------------------


def test_unknown_key(tmp_path):
    message = error_of(tmp_path, MINIMAL + "bogus: 1\n")
    assert ":10: bogus: unknown key 'bogus'; remove it or correct its spelling (keys here: name, preset," in message


def test_unknown_nested_key(tmp_path):
    message = error_of(tmp_path, MINIMAL + "telescope:\n  diametre_m: 1.5\n")
    assert ":11: telescope.diametre_m: unknown key 'diametre_m'" in message
    assert "keys here: diameter_m, wavelength_m, central_obstruction" in message


def test_unknown_driver_setting_names_the_driver_key(tmp_path):
    text = with_settings("sim-wfs-camera", "exposure: 1ms")
    message = error_of(tmp_path, text)
    assert ":7: wfs_camera.settings.exposure: unknown key 'exposure'" in message and "exposure_s" in message


def test_bad_driver_setting_value(tmp_path):
    text = with_settings("sim-wfs-camera", "exposure_s: 1 fortnight")
    message = error_of(tmp_path, text)
    assert ":7: wfs_camera.settings.exposure_s: time: unknown unit 'fortnight'" in message


def test_unknown_simulation_key(tmp_path):
    message = error_of(tmp_path, MINIMAL + "  latancy_frames: 1\n")
    assert ":10: simulation.latancy_frames: unknown key 'latancy_frames'" in message and "latency_frames" in message


def test_wrong_unit(tmp_path):
    message = error_of(tmp_path, MINIMAL + "telescope:\n  diameter_m: 1.5 furlong\n")
    assert ":11: telescope.diameter_m: length: unknown unit 'furlong' in '1.5 furlong'; use one of m, cm" in message


def test_wrong_dimension(tmp_path):
    message = error_of(tmp_path, MINIMAL + "loop:\n  rate_hz: 250 s\n")
    assert ":11: loop.rate_hz: frequency: unknown unit 's'" in message


@pytest.mark.parametrize(
    ("section", "value", "problem"),
    [
        ("loop:\n  gain: 1.5", "1.5", "input should be less than or equal to 1"),
        ("telescope:\n  diameter_m: -1.5m", "'-1.5m'", "input should be greater than 0"),
        ("calibration:\n  modes: 861", "861", "input should be less than or equal to 860"),
        ("loop:\n  gain: .nan", "nan", "input should be less than or equal to 1"),
        ("loop:\n  leak_from_order: 0", "0", "input should be greater than or equal to 1"),
        ("telescope:\n  wavelength_m: 10um", "'10um'", "input should be less than or equal to 0.000003"),
    ],
)
def test_out_of_bounds(tmp_path, section, value, problem):
    message = error_of(tmp_path, MINIMAL + section + "\n")
    key = section.replace(":\n  ", ".").split(":")[0]
    assert f":11: {key}: {problem} (got {value}); expected " in message


def test_choice(tmp_path):
    message = error_of(tmp_path, MINIMAL.replace("name: test", "name: test\npreset: huge"))
    assert ":2: preset: input should be 'compact' or 'paper' (got 'huge')" in message


def test_the_symmetry_average_is_a_subgroup_size(tmp_path):
    message = error_of(tmp_path, MINIMAL + "loop:\n  reconstructor:\n    symmetry_average: 3\n")
    assert "loop.reconstructor.symmetry_average: input should be 1, 2, 4 or 8 (got 3)" in message


def test_the_estimators_device_is_a_torch_device(tmp_path):
    message = error_of(tmp_path, MINIMAL + "loop:\n  reconstructor:\n    device: gpu\n")
    assert "loop.reconstructor.device:" in message and "(got 'gpu')" in message


def test_missing_required_key(tmp_path):
    message = error_of(tmp_path, MINIMAL.replace("name: test\n", ""))
    assert ": name: required key is missing; add it (bench name" in message


def test_device_not_a_mapping(tmp_path):
    message = error_of(tmp_path, MINIMAL.replace("slm:\n  driver: sim-slm", "slm: sim-slm"))
    assert ":2: slm: expected a mapping, got 'sim-slm'; write it as a mapping with the keys driver, settings" in message


def test_driver_of_the_wrong_kind(tmp_path):
    message = error_of(tmp_path, MINIMAL.replace("driver: sim-slm", "driver: sim-wfs-camera"))
    assert (
        ":3: slm.driver: 'sim-wfs-camera' is a driver of kind 'camera' but slm needs kind 'slm'; use one of: "
        "meadowlark-slm, sim-slm"
    ) in message


def test_slm_wavelength_must_be_the_wfs_wavelength(tmp_path):
    text = with_settings("sim-slm", "wavelength_m: 635nm")
    message = error_of(tmp_path, text)
    assert ":5: slm.settings.wavelength_m: 635 nm differs from telescope.wavelength_m 550 nm" in message


def test_one_direction_per_wind_layer(tmp_path):
    message = error_of(tmp_path, MINIMAL + "loop:\n  wind_speeds_m_s: [5, 10, 15]\n")
    assert ": loop: wind_speeds_m_s has 3 layers but wind_directions_deg has 2; give one direction per speed" in message


def test_wind_speeds_take_units_and_lists():
    base = yaml.safe_load(MINIMAL)
    config = BenchConfig.model_validate({**base, "loop": {"wind_speeds_m_s": "18, 36 km/h"}})
    assert config.loop.wind_speeds_m_s == pytest.approx([5.0, 10.0])


def test_yaml_syntax_error_names_the_line(tmp_path):
    message = error_of(tmp_path, MINIMAL + "loop:\n  gain: [0.5\n  leak: 0\n")
    assert message.startswith(f"{tmp_path / 'bench.yaml'}:12: YAML syntax error: ")


def test_tab_indentation_is_a_syntax_error(tmp_path):
    message = error_of(tmp_path, MINIMAL + "loop:\n\tgain: 0.5\n")
    assert ":11: YAML syntax error: found character '\\t' that cannot start any token" in message


def test_duplicate_key(tmp_path):
    message = error_of(tmp_path, MINIMAL + "loop:\n  gain: 0.5\n  gain: 0.4\n")
    assert ":12: loop.gain: duplicate key; keep one of them" in message


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError) as caught:
        load_config(tmp_path / "nope.yaml")
    assert str(caught.value) == (
        f"{tmp_path / 'nope.yaml'}: config file not found; check the path, name a "
        "packaged config (pulpos, sim, sim-modulated), or leave the option out for the "
        "default sim.yaml"
    )


def test_a_bare_name_is_a_packaged_config_and_a_local_file_wins(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_config("sim-modulated").config.name == "sim-modulated"
    assert load_config("sim-modulated.yaml").source == "sim-modulated.yaml (packaged)"
    local = yaml.safe_load((CONFIGS / "sim.yaml").read_text())
    local["name"] = "my-bench"
    (tmp_path / "sim.yaml").write_text(yaml.safe_dump(local))
    assert load_config("sim.yaml").config.name == "my-bench"
    with pytest.raises(ConfigError, match="config file not found"):
        load_config("configs/sim-modulated.yaml")  # a path, not a name: never the packaged file


def test_empty_file_and_wrong_top_level(tmp_path):
    assert "the file is empty" in error_of(tmp_path, "# nothing\n")
    assert ":1: the top level must be a mapping of keys" in error_of(tmp_path, "- a\n- b\n")


def test_several_problems_are_counted_on_the_one_line(tmp_path):
    message = error_of(tmp_path, MINIMAL + "loop:\n  gain: 5\n  leak: 5\n")
    assert message.endswith("[and 1 more problem(s)]")


# -- paths -----------------------------------------------------------------------------------


LUT = "\n".join(f"{level} {6.283185 * level / 256:.6f}" for level in range(256)) + "\n"


def test_relative_paths_resolve_against_the_config_folder(tmp_path, monkeypatch):
    folder = tmp_path / "bench"
    (folder / "luts").mkdir(parents=True)
    (folder / "luts" / "linear.lut").write_text(LUT)
    text = with_settings("sim-slm", "lut_file: luts/linear.lut")
    path = write(folder, text)
    monkeypatch.chdir(tmp_path)  # the working directory must not matter
    loaded = load_config(Path("bench") / "bench.yaml")
    assert loaded.config_dir == folder.resolve()
    assert loaded.config.slm.settings["lut_file"] == str(folder.resolve() / "luts" / "linear.lut")
    assert loaded.config.data_dir == "benchctl-data"  # data_dir stays relative to the working directory
    absolute_text = text.replace("luts/linear.lut", str(path.parent / "luts" / "linear.lut"))
    absolute = load_config(write(folder, absolute_text, "abs.yaml"))
    assert absolute.config.slm.settings["lut_file"] == str(folder / "luts" / "linear.lut")


# -- hash ------------------------------------------------------------------------------------


def test_hash_is_stable_and_tracks_geometry(tmp_path):
    base = load_config(write(tmp_path, MINIMAL))
    assert base.hash == config_hash(load_config(write(tmp_path, MINIMAL, "again.yaml")).config)
    assert len(base.hash) == 64
    # Writing a default out, or changing the loop, changes nothing a calibration depends on.
    same = MINIMAL + "preset: compact\nloop:\n  gain: 0.3\ncalibration:\n  averages: 5\n"
    assert load_config(write(tmp_path, same, "same.yaml")).hash == base.hash
    for changed in (
        MINIMAL + "preset: paper\n",
        MINIMAL + "  modulation_lambda_over_d: 3\n",
        MINIMAL + "telescope:\n  diameter_m: 8m\n",
        with_settings("sim-wfs-camera", "subpupil_diameter_px: 100"),
    ):
        assert load_config(write(tmp_path, changed, "changed.yaml")).hash != base.hash


def test_hash_does_not_depend_on_where_the_config_lives(tmp_path):
    text = with_settings("sim-slm", "lut_file: linear.lut")
    hashes = set()
    for folder in (tmp_path / "a", tmp_path / "b" / "c"):
        folder.mkdir(parents=True)
        (folder / "linear.lut").write_text(LUT)
        hashes.add(load_config(write(folder, text)).hash)
    assert len(hashes) == 1


def test_shown_config_loads_back_to_the_same_config(tmp_path):
    loaded = load_config(None)
    dumped = write(tmp_path, yaml.safe_dump(loaded.config.model_dump(mode="json"), sort_keys=False))
    again = load_config(dumped)
    assert again.config == loaded.config and again.hash == loaded.hash


# -- building --------------------------------------------------------------------------------


def test_open_bench_builds_the_simulated_devices_without_opening_them(tmp_path):
    loaded = load_config(write(tmp_path, MINIMAL))
    assert isinstance(loaded, LoadedConfig)
    bench = open_bench(loaded)
    assert bench.slm.serial == "SIM-HSP1920"
    assert bench.wfs_camera.shape == (620, 620)
    assert bench.science_camera.kind == "camera"


def test_a_sim_variant_changes_only_what_it_names_and_is_checked_as_any_config(tmp_path):
    from benchctl.config import write_sim_variant

    base = load_config(None)
    variant = load_config(write_sim_variant(tmp_path / "mod3.yaml", {"simulation.modulation_lambda_over_d": 3.0}))
    assert variant.config.simulation.modulation_lambda_over_d == 3.0
    assert variant.config.loop == base.config.loop and variant.config.preset == base.config.preset
    with pytest.raises(ConfigError, match="modulaton_lambda_over_d"):
        load_config(write_sim_variant(tmp_path / "typo.yaml", {"simulation.modulaton_lambda_over_d": 3.0}))
