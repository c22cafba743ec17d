"""Static half of the driver conformance suite, checked by mypy (``.ci/checks``), not run by
pytest: every driver class must be assignable to its Protocol, with the types of its
properties and of its methods' parameters and results (not their names, which mypy does not
compare), where ``isinstance`` on a runtime_checkable Protocol (tests/test_driver_conformance.py)
only sees that the members exist. Add each new driver here."""

from __future__ import annotations

from drivers.aravis.camera import AravisCamera
from drivers.emergent.camera import EmergentCamera
from drivers.genicam.camera import GenICamCamera
from drivers.meadowlark.slm import MeadowlarkSLM
from drivers.protocols import SLM, Camera
from drivers.sim.cameras import SimScienceCamera, SimWFSCamera
from drivers.sim.slm import SimSLM


def cameras(
    wfs: SimWFSCamera, science: SimScienceCamera, genicam: GenICamCamera, aravis: AravisCamera, emergent: EmergentCamera
) -> list[Camera]:
    return [wfs, science, genicam, aravis, emergent]


def slms(sim: SimSLM, meadowlark: MeadowlarkSLM) -> list[SLM]:
    return [sim, meadowlark]
