"""The command line, run as users run it (``python -m benchctl`` in a subprocess, a temporary
folder as working directory): help without heavy imports, exit codes, one-line errors, the
drivers and config commands, ``simulate``'s figures and numbers, and the command table."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml

from benchctl import __version__, cli
from benchctl.config import load_config

CONFIGS = Path(__file__).resolve().parents[1] / "benchctl" / "configs"
HEAVY = ("torch", "cv2", "matplotlib", "scipy")


def benchctl(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "benchctl", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


def assert_one_line_error(done: subprocess.CompletedProcess, status: int, *fragments: str) -> None:
    assert done.returncode == status, done.stderr
    assert done.stderr.startswith("benchctl: error: ") and done.stderr.count("\n") == 1, done.stderr
    assert "Traceback" not in done.stderr
    for fragment in fragments:
        assert fragment in done.stderr


# -- help, version, the command table ---------------------------------------------------------


def test_help_imports_no_heavy_module(tmp_path):
    probe = textwrap.dedent(f"""
        import io, json, sys, contextlib
        from benchctl.cli import main
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            try:
                main(["--help"])
            except SystemExit as exc:
                status = exc.code
        print(json.dumps({{"status": status, "help": out.getvalue(),
                          "heavy": [m for m in {HEAVY!r} if m in sys.modules]}}))
    """)
    done = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    result = json.loads(done.stdout)
    assert result["status"] == 0 and result["heavy"] == []
    for command in ("drivers", "config", "simulate"):
        assert re.search(rf"^\s+{command}\s+\S", result["help"], re.M)


def test_every_listed_command_is_real(tmp_path):
    # No placeholders: each entry of the table imports and provides both functions, and
    # `benchctl --help` lists exactly the table.
    done = benchctl("--help", cwd=tmp_path)
    listed = re.findall(r"^    (\S+)\s{2,}\S", done.stdout, re.M)
    assert listed == [command.name for command in cli.COMMANDS]
    for command in cli.COMMANDS:
        target = command.load()
        assert callable(target.add_arguments) and callable(target.run), command.name


def test_version(tmp_path):
    done = benchctl("--version", cwd=tmp_path)
    assert (done.returncode, done.stdout) == (0, f"benchctl {__version__}\n")


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        ((), "no command given; choose one of drivers, config, simulate"),
        (("calbrate",), "invalid choice: 'calbrate'"),
        (("drivers",), "the following arguments are required: ACTION; see 'benchctl drivers --help'"),
        (("config", "validate"), "the following arguments are required: FILE"),
        (("simulate", "--r0", "abc"), "argument --r0: length: cannot read 'abc'"),
        (("simulate", "--r0", "6 furlongs"), "unknown unit 'furlongs'"),
        (("simulate", "--r0", "0cm"), "argument --r0: must be positive, got '0cm'"),
        (("simulate", "--modulation", "3 rad"), "argument --modulation: modulation radius: unknown unit 'rad'"),
        (("simulate", "--seed", "-1"), "argument --seed: must be at least 0"),
        (("simulate", "--bogus"), "unrecognized arguments: --bogus"),
    ],
)
def test_usage_errors_are_one_line_with_status_2(tmp_path, args, fragment):
    assert_one_line_error(benchctl(*args, cwd=tmp_path), 2, fragment)


@pytest.mark.parametrize("text", ["6cm", "0.06", "60mm", "60 mm", "0.06 m"])
def test_r0_takes_any_length_spelling(text):
    parser, command = cli.build_parser(["simulate", "--r0", text])
    assert command.name == "simulate"
    assert parser.parse_args(["simulate", "--r0", text]).r0 == pytest.approx(0.06)


# -- drivers and config ------------------------------------------------------------------------


def test_drivers_list_shows_the_simulated_drivers(tmp_path):
    done = benchctl("drivers", "list", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    header, *lines = done.stdout.splitlines()
    assert header.split() == ["NAME", "KIND", "DISTRIBUTION", "SUMMARY"]
    rows = {line.split()[0]: line.split(None, 3) for line in lines}
    for name, kind in (("sim-slm", "slm"), ("sim-wfs-camera", "camera"), ("sim-science-camera", "camera")):
        assert rows[name][1:3] == [kind, "benchctl"] and rows[name][3].startswith("simulated")


@pytest.mark.parametrize("name", ["sim.yaml", "sim-modulated.yaml"])
def test_config_validate_accepts_the_packaged_sim_configs(tmp_path, name):
    done = benchctl("config", "validate", str(CONFIGS / name), cwd=tmp_path)
    assert done.returncode == 0 and done.stderr == ""
    assert done.stdout.startswith(f"{CONFIGS / name}: ok: bench ") and "hash " in done.stdout


def test_config_show_warns_about_drivers_not_installed(tmp_path):
    # `config validate` fails on them (tests/test_bad_inputs.py); `show` prints what it can.
    (tmp_path / "acme.yaml").write_text(load_text("pulpos.yaml").replace("driver: meadowlark-slm", "driver: acme-slm"))
    done = benchctl("config", "show", "acme.yaml", cwd=tmp_path)
    assert done.returncode == 0
    warnings = done.stderr.splitlines()
    assert len(warnings) == 1 and warnings[0].startswith("benchctl: warning: ")
    assert "slm.driver: driver 'acme-slm' is not installed; its settings are not checked" in warnings[0]
    assert_one_line_error(
        benchctl("config", "validate", "--away", "acme.yaml", cwd=tmp_path), 2, "driver 'acme-slm' is not installed"
    )


def test_config_validate_accepts_the_real_bench_config(tmp_path):
    # Away from the bench's computer: its SDK, LUT and PSF files are not here.
    done = benchctl("config", "validate", "--away", str(CONFIGS / "pulpos.yaml"), cwd=tmp_path)
    assert done.returncode == 0 and done.stderr == ""
    assert done.stdout.startswith(f"{CONFIGS / 'pulpos.yaml'}: ok: bench 'pulpos', preset paper")
    assert_one_line_error(
        benchctl("config", "validate", str(CONFIGS / "pulpos.yaml"), cwd=tmp_path), 2, "does not exist; fix the path"
    )


def test_config_validate_errors(tmp_path):
    assert_one_line_error(
        benchctl("config", "validate", "nope.yaml", cwd=tmp_path), 2, "nope.yaml: config file not found"
    )
    (tmp_path / "bad.yaml").write_text(load_text("sim.yaml").replace("  gain: 0.5 ", "  gain: 2   "))
    assert_one_line_error(
        benchctl("config", "validate", "bad.yaml", cwd=tmp_path),
        2,
        "bad.yaml:",
        ": loop.gain: input should be less than or equal to 1 (got 2)",
    )
    (tmp_path / "broken.yaml").write_text("name: [x\n")
    assert_one_line_error(
        benchctl("config", "validate", "broken.yaml", cwd=tmp_path), 2, "broken.yaml:2: YAML syntax error"
    )


def test_config_show_prints_the_full_config_and_round_trips(tmp_path):
    done = benchctl("config", "show", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    shown = yaml.safe_load(done.stdout)
    assert shown["loop"]["rate_hz"] == 250.0 and shown["calibration"]["method"] == "tsvd"
    assert shown["wfs_camera"]["settings"]["roi_shape_px"] == [620, 620]  # the driver's defaults too
    (tmp_path / "shown.yaml").write_text(done.stdout)
    assert load_config(tmp_path / "shown.yaml").hash == load_config(None).hash
    assert done.stdout.splitlines()[0].endswith(load_config(None).hash)


def load_text(name: str) -> str:
    return (CONFIGS / name).read_text()


# -- simulate ----------------------------------------------------------------------------------

SUMMARY = re.compile(
    r"^D/r0 (?P<d_r0>[\d.]+) at 550 nm .*; phase rms (?P<rms>[\d.]+) rad = (?P<nm>[\d.]+) nm "
    r"at (?P<wl>\d+) nm \(tip/tilt removed (?P<rms_tt>[\d.]+) rad = [\d.]+ nm\); "
    r"SR (?P<sr>[\d.]+), Maréchal exp\(-σ²\) (?P<marechal>[\d.]+)$"
)


def summary_of(done: subprocess.CompletedProcess) -> dict[str, float]:
    assert done.returncode == 0, done.stderr
    match = SUMMARY.match(done.stdout.splitlines()[-1])
    assert match, done.stdout
    return {k: float(v) for k, v in match.groupdict().items()}


def test_simulate_writes_four_figures_under_the_data_dir(tmp_path):
    from matplotlib.image import imread

    done = benchctl("simulate", "--r0", "6cm", cwd=tmp_path)
    numbers = summary_of(done)
    paths = done.stdout.splitlines()[:-1]
    names = ["phase.png", "pywfs-unmodulated.png", "pywfs-modulated.png", "psf.png"]
    assert paths == [str(Path("benchctl-data") / "simulate" / name) for name in names]
    for path in paths:
        image = imread(tmp_path / path)
        assert image.shape[0] > 300 and image.shape[1] > 300
        assert image[..., :3].std() > 0.05, f"{path} is blank"
    assert numbers["d_r0"] == pytest.approx(25.0) and numbers["wl"] == 550
    # rms in nm is rms in rad times λ/2π
    assert numbers["nm"] == pytest.approx(numbers["rms"] * 550 / (2 * math.pi), rel=1e-3)
    assert numbers["sr"] < 0.1  # D/r0 = 25 without correction: a seeing-limited speckle pattern


def test_simulate_strehl_follows_marechal_for_small_phase(tmp_path):
    # r0 = 10 m (D/r0 = 0.15): σ ≈ 0.15 rad, and tip/tilt moves the image by well under one
    # science pixel (λ/D / pad_factor), so the PSF peak is the on-axis intensity, which is
    # what exp(−σ²) estimates. (At r0 = 1.5 m tilt already moves the peak off axis, where the
    # peak Strehl lies between exp(−σ²) and the tip/tilt-removed exp(−σ_TT²).)
    numbers = summary_of(benchctl("simulate", "--r0", "10m", "--out", "small", cwd=tmp_path))
    expected = math.exp(-(numbers["rms"] ** 2))
    assert 0.05 < numbers["rms"] < 0.3
    assert numbers["sr"] == pytest.approx(expected, rel=0.02)  # the brief's 2 %
    assert abs(numbers["sr"] - expected) < 0.1 * (1 - expected)  # and the Strehl loss itself to 10 %
    assert numbers["marechal"] == pytest.approx(expected, abs=1e-4)


def test_simulate_options(tmp_path):
    done = benchctl(
        "simulate",
        "--config",
        str(CONFIGS / "pulpos.yaml"),
        "--r0",
        "0.2",
        "--modulation",
        "5 lambda/D",
        "--seed",
        "4",
        "--out",
        "run",
        cwd=tmp_path,
    )
    numbers = summary_of(done)
    assert done.stderr == ""  # simulate uses no driver, so pulpos's missing drivers are not its concern
    assert numbers["d_r0"] == pytest.approx(7.5) and numbers["wl"] == 635
    assert sorted(p.name for p in (tmp_path / "run").iterdir()) == [
        "phase.png",
        "psf.png",
        "pywfs-modulated.png",
        "pywfs-unmodulated.png",
    ]
    again = summary_of(
        benchctl(
            "simulate",
            "--config",
            str(CONFIGS / "pulpos.yaml"),
            "--r0",
            "20cm",
            "--modulation",
            "5",
            "--seed",
            "4",
            "--out",
            "run2",
            cwd=tmp_path,
        )
    )
    assert again == numbers  # seeded: the same numbers for the same inputs


def test_simulate_config_error_is_one_line(tmp_path):
    assert_one_line_error(
        benchctl("simulate", "--config", "missing.yaml", cwd=tmp_path), 2, "missing.yaml: config file not found"
    )


def test_snapshot_images_look_like_a_pyramid_sensor():
    from scipy.ndimage import binary_erosion

    from benchctl.optics.presets import get_preset
    from benchctl.optics.pywfs import PyramidWFS
    from benchctl.simulate import snapshot

    loaded = load_config(None)
    preset = get_preset(loaded.config.simulation.preset)
    sensor = PyramidWFS(preset.subpupil_px, preset.fft_px)
    weak = snapshot(loaded.config, loaded.config.simulation, 1.5, 3.0, seed=1)
    strong = snapshot(loaded.config, loaded.config.simulation, 0.06, 3.0, seed=1)
    for shot in (weak, strong):
        assert shot.frames[0.0].shape == shot.frames[3.0].shape == (preset.frame_px, preset.frame_px)
        assert np.isnan(shot.phase_rad[~shot.pupil]).all() and np.isfinite(shot.phase_rad[shot.pupil]).all()
        assert shot.psf.sum() == pytest.approx(1.0, rel=1e-3)  # the whole focal plane, unit flux
    # Weak turbulence, modulated: four pupils of about equal flux, dark outside them.
    frame = weak.frames[3.0]
    flux = [frame[rows, cols].sum() for rows, cols in sensor.subpupil_slices()]
    assert min(flux) > 0.2 * sum(flux) and frame[sensor.subpupil_mask()].sum() > 0.9 * frame.sum()
    # Strong turbulence, non-modulated: speckled pupils. Speckle shows as pixel-to-pixel
    # roughness inside the pupils (edges left out: the flat frame has its rings there),
    # several times that of the flat-wavefront frame (measured: 0.12 flat, ~0.7 at D/r0 = 25).
    inside = binary_erosion(sensor.subpupil_mask(), iterations=3)
    pairs = inside[:, 1:] & inside[:, :-1]

    def roughness(image):
        return np.abs(np.diff(image, axis=1))[pairs].mean() / image[inside].mean()

    flat = sensor.forward(np.zeros((preset.subpupil_px, preset.subpupil_px)))
    assert roughness(strong.frames[0.0]) > 4 * roughness(flat)
    assert roughness(strong.frames[0.0]) > roughness(strong.frames[3.0])  # modulation smooths the speckle
    assert strong.strehl < 0.1 < weak.strehl


# -- exit statuses and the extension point -----------------------------------------------------


FAKE_COMMAND = '''
"""A command module as a later issue adds one."""
from drivers.protocols import DeviceTimeout


def add_arguments(parser):
    parser.add_argument("--fail", choices=["device", "value", "bug"])


def run(args):
    if args.fail == "device":
        raise DeviceTimeout("sim-wfs-camera SIM-WFS: no frame within 1 s; check the camera is acquiring")
    if args.fail == "value":
        raise ValueError("--thing must be positive")
    if args.fail == "bug":
        raise ZeroDivisionError("division by zero")
    print("fake ran")
    return 0
'''


def test_a_command_module_plugs_in_with_one_table_line(tmp_path, monkeypatch, capsys):
    (tmp_path / "fake_command.py").write_text(FAKE_COMMAND)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(cli, "COMMANDS", [*cli.COMMANDS, cli.Command("fake", "fake_command", "a fake command")])

    assert cli.main(["fake"]) == 0 and capsys.readouterr().out == "fake ran\n"
    assert cli.main(["fake", "--fail", "device"]) == 1
    assert capsys.readouterr().err == (
        "benchctl: error: sim-wfs-camera SIM-WFS: no frame within 1 s; check the camera is acquiring\n"
    )
    assert cli.main(["fake", "--fail", "value"]) == 2
    assert capsys.readouterr().err == "benchctl: error: --thing must be positive\n"
    with pytest.raises(ZeroDivisionError):  # a bug keeps its traceback
        cli.main(["fake", "--fail", "bug"])
    with pytest.raises(ValueError):  # --traceback shows it for expected errors too
        cli.main(["--traceback", "fake", "--fail", "value"])


def test_commands_are_imported_only_when_chosen(monkeypatch):
    ghost = cli.Command("ghost", "no_such_module_anywhere", "never imported")
    monkeypatch.setattr(cli, "COMMANDS", [*cli.COMMANDS, ghost])
    _parser, command = cli.build_parser(["config", "show"])
    assert command.name == "config"  # building the table did not import the ghost's module


def test_drivers_list_marks_a_broken_plugin_and_fails(monkeypatch, capsys):
    from drivers import registry

    real_load = registry.load
    available = {**registry.available(), "acme-broken": registry.DriverInfo("acme-broken", "acme:Gone", "acme")}

    def load(name):
        if name == "acme-broken":
            raise registry.DriverLoadError("driver 'acme-broken' (acme:Gone) failed to import: No module named 'acme'")
        return real_load(name)

    monkeypatch.setattr(registry, "available", lambda: available)
    monkeypatch.setattr(registry, "load", load)
    assert cli.main(["drivers", "list"]) == 1
    rows = {line.split()[0]: line.split(None, 3) for line in capsys.readouterr().out.splitlines()[1:]}
    assert rows["acme-broken"][1:] == [
        "?",
        "acme",
        "BROKEN: driver 'acme-broken' (acme:Gone) failed to import: No module named 'acme'",
    ]
    assert rows["sim-slm"][1] == "slm"


def _readme_commands() -> list[tuple[list[str], set[str]]]:
    """(subcommand words, options) of each command the README's Commands table names."""
    import re

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = text.split("## Commands", 1)[1].split("\n## ", 1)[0]
    found = []
    for row in section.splitlines():
        if not row.startswith("| `benchctl"):
            continue
        for usage in re.findall(r"`(benchctl [^`]*)`", row.split("|")[1]) + re.findall(
            r"/ `(config [^`]*)`", row.split("|")[1]
        ):
            words = [w for w in usage.split() if w != "benchctl"]
            command = [w for w in words if re.fullmatch(r"[a-z][a-z-]*", w)][:2]
            found.append((command, set(re.findall(r"--[a-z][a-z0-9-]*", usage))))
    text_options = re.findall(r"The commands that run a bench \(([^)]*)\) take `(--[a-z-]+)", section)
    for names, option in text_options:
        for name in re.findall(r"`([a-z-]+)`", names):
            found.append(([name], {option}))
    return found


def test_every_readme_command_accepts_the_options_the_readme_gives_it(tmp_path):
    commands = _readme_commands()
    assert len(commands) >= 8 and any(words == ["close-loop"] and "--checkpoint" in opts for words, opts in commands)
    for words, options in commands:
        # A subcommand with actions ("drivers list", "config show") keeps both words.
        args = words if words[0] in ("drivers", "config") else words[:1]
        done = benchctl(*args, "--help", cwd=tmp_path)
        assert done.returncode == 0, (args, done.stderr)
        for option in options:
            assert option in done.stdout, f"README says 'benchctl {' '.join(args)} {option}'; --help lacks it"
