"""Damaged and hostile inputs get one line and change nothing (issue: reliability): damaged
calibrations in the store, YAML attacks, numbers that are not quantities, outputs that must
not be overwritten, inputs that are folders or devices, a LUT that is another file."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_cli import CONFIGS, assert_one_line_error, benchctl

from benchctl.config import ConfigError, load_config
from benchctl.files import OutputExistsError, atomic_output, check_new
from calib.calibration_file import CalibrationError, load_calibration


@pytest.fixture
def calibration(sim_calibration) -> Path:
    """One real calibration of the default twin: the test session's."""
    return sim_calibration


def rewrite_npz(source: Path, target: Path, **changes) -> Path:
    with np.load(source) as data:
        contents = {k: data[k] for k in data.files}
    contents.update(changes)
    np.savez_compressed(target, **contents)
    return target


def flip_inside_a_compressed_array(source: Path, target: Path) -> Path:
    """Damage the deflate stream of the reconstructor member, leaving the zip directory whole."""
    raw = bytearray(source.read_bytes())
    with zipfile.ZipFile(source) as archive:
        info = archive.getinfo("reconstructor.npy")
    start = info.header_offset + 30 + len(info.filename) + len(info.extra)
    for offset in range(start + 200, start + 260):
        raw[offset] ^= 0xFF
    target.write_bytes(bytes(raw))
    return target


# -- damaged calibrations ----------------------------------------------------------------------------


def metadata_of(path: Path) -> dict:
    with np.load(path) as data:
        return json.loads(str(data["metadata"]))


@pytest.mark.parametrize(
    "damage", ["deflate", "registration_empty", "metadata_list", "shape_not_numbers", "object_array"]
)
def test_each_damaged_calibration_is_one_line_naming_file_and_problem(calibration, tmp_path, damage):
    target = tmp_path / "damaged.npz"
    if damage == "deflate":
        flip_inside_a_compressed_array(calibration, target)
        fragment = "not a readable calibration file"
    elif damage == "registration_empty":
        rewrite_npz(
            calibration, target, metadata=np.array(json.dumps({**metadata_of(calibration), "registration": {}}))
        )
        fragment = "registration is malformed"
    elif damage == "metadata_list":
        rewrite_npz(calibration, target, metadata=np.array(json.dumps([1, 2])))
        fragment = "expected a JSON object, got a JSON list"
    elif damage == "shape_not_numbers":
        rewrite_npz(calibration, target, metadata=np.array(json.dumps({**metadata_of(calibration), "frame_px": "80"})))
        fragment = "frame_px must be a whole number"
    else:
        rewrite_npz(calibration, target, dark=np.array(["x"]))
        fragment = "dark holds"
    with pytest.raises(CalibrationError) as err:
        load_calibration(target)
    message = str(err.value)
    assert "\n" not in message and message.startswith(str(target)) and fragment in message
    assert "recalibrate" in message


def test_the_automatic_search_skips_a_damaged_calibration_with_a_warning(calibration, tmp_path, monkeypatch):
    from benchctl.calibration_store import find_calibration, plan_from_config
    from benchctl.config import open_bench
    from calib.procedure import bench_geometry

    monkeypatch.chdir(tmp_path)
    loaded = load_config(None)
    store = tmp_path / "benchctl-data" / "calibrations"
    store.mkdir(parents=True)
    good = store / calibration.name
    good.write_bytes(calibration.read_bytes())
    bad = flip_inside_a_compressed_array(calibration, store / "newer-damaged.npz")
    listed = rewrite_npz(calibration, store / "newest-list.npz", metadata=np.array("[1]"))
    os.utime(good, (1, 1))  # the damaged ones are newer, so they are tried first
    warnings = []
    plan = plan_from_config(loaded)
    found = find_calibration(loaded, bench_geometry(open_bench(loaded), plan), plan, warn=warnings.append)
    assert found == good
    assert len(warnings) == 2 and all(
        w.startswith("benchctl: warning: skipping a damaged calibration: ") for w in warnings
    )
    assert {str(bad), str(listed)} == {w.split(": ")[3] for w in warnings}


def test_calibration_inputs_that_are_not_files(tmp_path):
    with pytest.raises(CalibrationError, match="is a folder"):
        load_calibration(tmp_path)
    with pytest.raises(CalibrationError, match="not a regular file"):
        load_calibration(Path("/dev/null"))


# -- YAML ------------------------------------------------------------------------------------------


ALIAS_BOMB = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
    f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join([f'*{chr(97 + i)}'] * 9)}]\n" for i in range(8)
)


@pytest.mark.parametrize(
    "text, fragment",
    [
        (ALIAS_BOMB, "expands to more than 100000 values"),
        ("name: &x [*x]\n", "recursive alias"),
        ("name: !!python/object/apply:os.system [echo hi]\n", "tag 'tag:yaml.org,2002:python/object/apply:os.system'"),
        ("name: !custom 3\n", "tag '!custom' is not allowed"),
        ("name: !!set {a}\n", "tag 'tag:yaml.org,2002:set' is not allowed"),
        ("? [a, b]\n: 1\n", "a mapping key must be a plain name, not a list"),
        ("? {a: 1}\n: 1\n", "not a mapping"),
        ("name: " + "[" * 3000 + "]" * 3000 + "\n", "nested too deeply"),
    ],
)
def test_hostile_yaml_is_one_config_error_quickly(tmp_path, text, fragment):
    path = tmp_path / "bench.yaml"
    path.write_text(text)
    assert len(ALIAS_BOMB) < 600  # the bomb was 521 bytes
    done = subprocess.run(
        [sys.executable, "-m", "benchctl", "config", "validate", str(path)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert_one_line_error(done, 2, fragment)


def test_config_paths_that_are_not_files(tmp_path):
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config("/dev/null")
    with pytest.raises(ConfigError, match="is a folder"):
        load_config(tmp_path)


def test_config_validate_fails_on_a_missing_lut_and_an_uninstalled_driver(tmp_path):
    config = yaml.safe_load((CONFIGS / "sim.yaml").read_text())
    config["slm"]["settings"]["lut_file"] = "missing.lut"
    (tmp_path / "lut.yaml").write_text(yaml.safe_dump(config))
    assert_one_line_error(
        benchctl("config", "validate", "lut.yaml", cwd=tmp_path),
        2,
        "slm.settings.lut_file",
        "missing.lut does not exist",
    )
    config["slm"]["driver"] = "acme-slm"  # installed nowhere
    (tmp_path / "acme.yaml").write_text(yaml.safe_dump(config))
    assert_one_line_error(
        benchctl("config", "validate", "acme.yaml", cwd=tmp_path),
        2,
        "driver 'acme-slm' is not installed",
        "more problem(s)",  # the LUT is missing too
    )


def test_a_lut_error_names_the_line_and_never_prints_the_file(tmp_path):
    from drivers.protocols import DriverContext
    from drivers.sim.slm import SimSLM

    secret = tmp_path / "secret.txt"
    secret.write_text("root:SECRET-HASH:19000:0:99999:7:::\n")
    slm = SimSLM(
        SimSLM.Settings(lut_file=str(secret)), DriverContext(config_dir=str(tmp_path), simulation={}, shared={})
    )
    with pytest.raises(ValueError) as err:
        _ = slm.lut
    assert "SECRET" not in str(err.value) and "line 1 is not numbers" in str(err.value)


# -- numbers on the command line ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--r0", "1e400m"], "is not a finite number"),
        (["--r0", "6"], "without a unit is 6 in SI units"),
        (["--r0", "10cm", "--gain", "nan"], "must be in"),
        (["--r0", "10cm", "--frames", "9" * 30], "too large"),
    ],
)
def test_numbers_that_are_not_quantities_are_usage_errors(tmp_path, args, fragment):
    done = benchctl("close-loop", *args, cwd=tmp_path)
    assert done.returncode == 2 and fragment in done.stderr and "Traceback" not in done.stderr
    assert not (tmp_path / "benchctl-data").exists()


def test_r0_with_a_unit_above_a_metre_is_meant():
    import argparse

    from benchctl.close_loop import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert parser.parse_args(["--r0", "6m"]).r0 == 6.0


def test_close_at_past_the_last_frame_is_one_line(tmp_path):
    assert_one_line_error(
        benchctl("close-loop", "--r0", "10cm", "--frames", "50", "--close-at", "100", cwd=tmp_path),
        2,
        "would never close",
    )


# -- nothing overwritten --------------------------------------------------------------------------------


def test_calibrate_refuses_an_existing_file_before_calibrating(tmp_path):
    config = tmp_path / "bench.yaml"
    config.write_text("precious: yes\n")
    assert_one_line_error(benchctl("calibrate", "--out", str(config), cwd=tmp_path), 2, "an .npz")
    existing = tmp_path / "cal.npz"
    existing.write_bytes(b"precious")
    assert_one_line_error(benchctl("calibrate", "--out", str(existing), cwd=tmp_path), 2, "exists", "--force")
    assert existing.read_bytes() == b"precious" and config.read_text() == "precious: yes\n"
    folder = tmp_path / "folder.npz"
    folder.mkdir()
    assert_one_line_error(benchctl("calibrate", "--out", str(folder), cwd=tmp_path), 2, "is a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bench.yaml", "cal.npz", "folder.npz"]


def test_a_calibration_saved_with_force_replaces_through_a_temporary_file(calibration, tmp_path):
    cal = load_calibration(calibration)
    existing = tmp_path / "cal.npz"
    existing.write_bytes(b"old")
    with pytest.raises(OutputExistsError):
        cal.save(existing)
    assert existing.read_bytes() == b"old"
    cal.save(existing, force=True)
    assert load_calibration(existing).id == cal.id
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.npz"]  # no temporary file left
    mode = existing.stat().st_mode & 0o777
    assert mode == 0o666 & ~_umask()  # the usual mode, not mkstemp's 0600


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_two_writers_of_one_path_never_share_a_temporary_file(tmp_path):
    target = tmp_path / "cal.npz"
    with pytest.raises(OutputExistsError, match="the result is kept as"):
        with atomic_output(target) as first, atomic_output(target) as second:
            assert first != second and first.parent == second.parent == tmp_path
            first.write_bytes(b"first")
            second.write_bytes(b"second")
    # The second finished first and published; the first found it there and kept its own aside.
    assert target.read_bytes() == b"second"
    (kept,) = [p for p in tmp_path.iterdir() if p != target]
    assert kept.read_bytes() == b"first" and kept.name.startswith(".cal.npz.")


def test_the_second_writer_keeps_its_result_and_says_where(tmp_path):
    target = tmp_path / "out.bin"
    with pytest.raises(OutputExistsError, match="the result is kept as") as err:
        with atomic_output(target) as tmp:
            tmp.write_bytes(b"mine")
            target.write_bytes(b"theirs")  # another process got there first
    assert target.read_bytes() == b"theirs"
    assert Path(str(err.value).rsplit(" ", 1)[1]).read_bytes() == b"mine"


def test_a_failed_write_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with atomic_output(tmp_path / "x.npz"):
            raise RuntimeError("disk full")
    assert list(tmp_path.iterdir()) == []


def test_check_new_names_the_problem(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError, match="is a file, not a folder"):
        check_new(tmp_path / "file" / "x.npz")
    check_new(tmp_path / "new" / "deeper" / "x.npz")  # folders still to be made are fine


def test_simulate_refuses_to_overwrite_its_earlier_pngs(tmp_path):
    first = benchctl("simulate", "--r0", "6cm", "--out", "shots", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "shots").iterdir()}
    assert_one_line_error(
        benchctl("simulate", "--r0", "6cm", "--out", "shots", cwd=tmp_path), 2, "holds phase.png", "--force"
    )
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "shots").iterdir()} == before
    assert benchctl("simulate", "--r0", "6cm", "--out", "shots", "--force", cwd=tmp_path).returncode == 0


def test_replay_of_a_folder_or_a_device_says_so(tmp_path):
    assert_one_line_error(benchctl("replay", str(tmp_path), cwd=tmp_path), 2, "is a folder")
    assert_one_line_error(benchctl("replay", "/dev/null", cwd=tmp_path), 2, "not a regular file")


def test_a_small_file_size_limit_fails_the_recording_in_one_line_and_leaves_no_file(tmp_path):
    script = (
        "import resource, sys\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (1 << 20, 1 << 20))\n"
        "from sessions.writer import SessionWriter, SessionWriteError\n"
        "try:\n"
        "    SessionWriter('s.mcap', {'a': 1}).open()\n"
        "except SessionWriteError as exc:\n"
        "    print(exc)\n"
    )
    done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert "file-size limit (ulimit -f)" in done.stdout, done.stderr
    assert not (tmp_path / "s.mcap").exists()
