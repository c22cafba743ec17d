"""What the conformance suite needs to run each real driver against its fake.

``CONFORMANCE[name](request) -> (DriverContext, settings)``: a driver that is not a twin runs
in CI against the fake of its real interface, which these functions set up (through the
session fixtures of ``conftest.py``). Drivers listed here without a fake on this machine are
skipped with the reason.
"""

from __future__ import annotations

import pytest

from drivers.protocols import DriverContext


def meadowlark(request):
    fake = request.getfixturevalue("fake_blink")("pcie-legacy-8-8")
    return DriverContext(), {"sdk_path": str(fake.folder), "sdk_lut_file": str(fake.lut)}


CONFORMANCE = {"meadowlark-slm": meadowlark}


def context_for(name: str, request) -> tuple[DriverContext, dict]:
    if name in CONFORMANCE:
        return CONFORMANCE[name](request)
    return DriverContext(), {}
