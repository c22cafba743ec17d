"""What the conformance suite needs to run each real driver against its fake.

``CONFORMANCE[name](request) -> (DriverContext, settings)``: a driver that is not a twin runs
in CI against the fake of its real interface, which these functions set up (through the
session fixtures of ``conftest.py``). Drivers listed here without a fake on this machine are
skipped with the reason.
"""

from __future__ import annotations

from pathlib import Path

from drivers.protocols import DriverContext

FAKES = Path(__file__).resolve().parent / "fakes"


def meadowlark(request):
    fake = request.getfixturevalue("fake_blink")("pcie-legacy-8-8")
    return DriverContext(), {"sdk_path": str(fake.folder), "sdk_lut_file": str(fake.lut)}


def evt_world():
    """The fake EVT_Py's camera network (imported as EVT_Py, as the driver imports it)."""
    import sys

    if str(FAKES / "evt") not in sys.path:
        sys.path.insert(0, str(FAKES / "evt"))
    from EVT_Py._eSDK_cffi._eSDK_cffi_wrapper import WORLD

    return WORLD


def emergent(request):
    evt_world().reset("EMU-0001")
    return DriverContext(), {
        "serial": "EMU-0001",
        "evt_py_dir": str(FAKES / "evt"),
        "pixel_format": "Mono12",
        "device_pixel_format": "Mono12Packed",
        "roi_shape_px": [48, 64],
        "roi_offset_px": [8, 16],
    }


def viky_cti() -> Path:
    """The GenTL producer the ``genicam`` wheel ships (3 simulated cameras, serials 0, 1, 2)."""
    import pytest

    genicam = pytest.importorskip(
        "genicam",
        reason="the genicam wheel (its viky.cti GenTL producer) is not installed: pip install 'benchctl[genicam]'",
    )
    pytest.importorskip("harvesters", reason="Harvesters is not installed: pip install 'benchctl[genicam]'")
    return Path(genicam.__file__).resolve().parent / "viky.cti"


def genicam(request):
    # viky has no ExposureTime node: the driver runs it at its own exposure.
    return DriverContext(), {
        "cti_file": str(viky_cti()),
        "serial": "0",
        "pixel_format": "Mono8",
        "roi_shape_px": [100, 120],
        "frame_rate_hz": 20,
        "num_buffers": 16,
        "exposure_control": False,
    }


def require_aravis() -> None:
    """Skip, saying why, where Aravis' typelib or PyGObject is missing: the calling test, or
    the whole module where it is called at import (test_aravis.py)."""
    import pytest

    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis  # noqa: F401
    except (ImportError, ValueError) as exc:
        pytest.skip(
            f"Aravis through PyGObject is not available ({exc}): apt install gir1.2-aravis-0.8 and "
            "pip install PyGObject to run the Aravis tests against its fake camera",
            allow_module_level=True,
        )


def aravis(request):
    require_aravis()
    return DriverContext(), {
        "serial": "1",
        "fake_interface": True,
        "pixel_format": "Mono16",
        "roi_shape_px": [48, 64],
        "roi_offset_px": [10, 20],
        "frame_rate_hz": 100,
    }


CONFORMANCE = {
    "meadowlark-slm": meadowlark,
    "emergent-camera": emergent,
    "genicam-camera": genicam,
    "aravis-camera": aravis,
}


def context_for(name: str, request) -> tuple[DriverContext, dict]:
    if name in CONFORMANCE:
        return CONFORMANCE[name](request)
    return DriverContext(), {}


PULPOS = Path(__file__).resolve().parents[1] / "benchctl" / "configs" / "pulpos.yaml"


def pulpos_on_fakes(folder: Path, blink, edit=None, light_preset: str | None = None):
    """``pulpos.yaml`` with only its SDK paths (and the PSF reference it needs) pointed at the
    fakes, written to ``folder``; ``edit(config)`` may change the copy further. The light
    behind the fakes is modelled at the config's preset, or at ``light_preset`` (the camera
    frames keep the bench's geometry; the model grid behind them is coarser at compact).
    Returns the config path, the fake EVT_Py world and the light (close it)."""
    import numpy as np
    import yaml
    from fakes.bench_light import FakeBenchLight

    world = evt_world()
    world.reset()
    config = yaml.safe_load(PULPOS.read_text())
    light = FakeBenchLight(blink, world, config, {"preset": light_preset} if light_preset else None)
    config["slm"]["settings"].update(sdk_path=str(blink.folder), sdk_lut_file=str(blink.lut))
    for role in ("wfs_camera", "science_camera"):
        settings = config[role]["settings"]
        settings.pop("emergent_dir")
        settings["evt_py_dir"] = str(FAKES / "evt")
    sci = config["science_camera"]["settings"]
    np.save(folder / "psf_reference.npy", light.psf_reference(tuple(sci["roi_shape_px"]), 1e-3))
    if edit is not None:
        edit(config)
    (folder / "pulpos.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    return folder / "pulpos.yaml", world, light
