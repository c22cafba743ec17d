"""A driver from another distribution is found through its ``benchctl.drivers`` entry point
alone: installed into a folder on PYTHONPATH it is listed and its settings are checked;
without that folder it is gone."""

from __future__ import annotations

from pathlib import Path

import pytest
from _plugin_install import benchctl, pip_install_target

FIXTURE = Path(__file__).resolve().parent / "data" / "thirdparty_driver"


@pytest.fixture(scope="module")
def plugin_dir(tmp_path_factory) -> Path:
    return pip_install_target(FIXTURE, tmp_path_factory.mktemp("plugin"))


def test_installed_plugin_is_listed(plugin_dir, tmp_path):
    done = benchctl(["drivers", "list"], tmp_path, plugin_dir)
    assert done.returncode == 0, done.stderr
    rows = {line.split()[0]: line.split(None, 3) for line in done.stdout.splitlines()[1:]}
    assert rows["acme-camera"][:3] == ["acme-camera", "camera", "acme-benchctl-driver"]
    assert rows["acme-camera"][3] == "ACME test camera (third-party plugin fixture)"
    assert {"sim-slm", "sim-wfs-camera", "sim-science-camera"} <= set(rows)


ACME_BENCH = """\
name: acme
slm:
  driver: sim-slm
wfs_camera:
  driver: sim-wfs-camera
science_camera:
  driver: acme-camera
  settings:
    exposure_s: {exposure}
"""


def test_plugin_settings_are_checked_by_config_validate(plugin_dir, tmp_path):
    (tmp_path / "good.yaml").write_text(ACME_BENCH.format(exposure=0.002))
    done = benchctl(["config", "validate", "good.yaml"], tmp_path, plugin_dir)
    assert done.returncode == 0, done.stderr
    (tmp_path / "bad.yaml").write_text(ACME_BENCH.format(exposure=5))
    done = benchctl(["config", "validate", "bad.yaml"], tmp_path, plugin_dir)
    assert done.returncode == 2
    assert done.stderr == (
        "benchctl: error: bad.yaml:9: science_camera.settings.exposure_s: input should be less "
        "than or equal to 1 (got 5); expected exposure, s (0 < t <= 1 s)\n"
    )


def test_plugin_is_gone_without_its_folder(tmp_path):
    done = benchctl(["drivers", "list"], tmp_path)
    assert done.returncode == 0, done.stderr
    assert "acme-camera" not in done.stdout and "sim-slm" in done.stdout
