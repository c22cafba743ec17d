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
    return DriverContext(), {"serial": "EMU-0001", "evt_py_dir": str(FAKES / "evt"), "pixel_format": "Mono12",
                             "device_pixel_format": "Mono12Packed", "roi_shape_px": [48, 64], "roi_offset_px": [8, 16]}


CONFORMANCE = {"meadowlark-slm": meadowlark, "emergent-camera": emergent}


def context_for(name: str, request) -> tuple[DriverContext, dict]:
    if name in CONFORMANCE:
        return CONFORMANCE[name](request)
    return DriverContext(), {}
