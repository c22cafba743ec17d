"""The light behind the fakes of a real bench: what the fake Blink library was last sent goes
through the simulated light path, and the fake Emergent cameras see its images.

The fakes speak the vendors' interfaces but have no optics; a calibration or a closed loop
on them needs WFS frames that respond to the SLM. ``FakeBenchLight`` closes that gap without
touching the real drivers: it is the fake EVT_Py world's ``frame_source``. Before each frame
it passes the fake panel's current 8-bit image (``fake_image()``, the exact bytes the
Meadowlark driver sent) to a ``drivers.sim`` light path, then renders that camera's image
with the simulated WFS or science camera (same geometry as the real ones, noiseless by
default), embedded in the fake camera's ROI. So ``benchctl calibrate`` and ``close-loop``
run their real code paths, the Meadowlark and Emergent drivers included, on physics.
"""

from __future__ import annotations

import numpy as np

from drivers.bench import build_bench
from drivers.protocols import DriverContext


class FakeBenchLight:
    def __init__(self, blink, world, config: dict, simulation: dict | None = None):
        """``blink``: the FakeBlink the SLM driver loads; ``world``: the fake EVT_Py world;
        ``config``: the bench config (dict) whose devices are faked."""
        slm = config["slm"]["settings"]
        wfs, sci = config["wfs_camera"]["settings"], config["science_camera"]["settings"]
        self.blink, self.world = blink, world
        self.serials = {wfs["serial"]: "wfs", sci["serial"]: "science"}
        self.bench = build_bench(
            {
                "slm": (
                    "sim-slm",
                    {k: slm[k] for k in ("shape_px", "pixel_pitch_m", "pupil_diameter_px", "wavelength_m")},
                ),
                "wfs_camera": (
                    "sim-wfs-camera",
                    {
                        "pixel_format": "Mono12",
                        "roi_shape_px": wfs["roi_shape_px"],
                        "sensor_shape_px": wfs["sensor_shape_px"],
                    },
                ),
                "science_camera": ("sim-science-camera", {"pixel_format": "Mono12"}),
            },
            DriverContext(simulation={"preset": config.get("preset", "compact"), **(simulation or {})}),
        )
        self.bench.open()
        self.light_path = self.bench.slm.light_path
        self._writes_seen = -1
        for serial in self.serials:
            world.add(serial, sensor=tuple(wfs["sensor_shape_px"]))
        world.frame_source = self

    def close(self) -> None:
        self.bench.close()

    def __call__(self, camera, rows: int, cols: int, bits: int) -> np.ndarray:
        if self.blink.writes != self._writes_seen:
            self._writes_seen = self.blink.writes
            self.light_path.slm_written(self.blink.image(self.bench.slm.shape))
        sim = self.bench.wfs_camera if self.serials[camera.serial] == "wfs" else self.bench.science_camera
        sim.set_exposure(camera.params["Exposure"] * 1e-6)
        return embed(sim.grab(timeout_s=1.0).data, (rows, cols))

    def psf_reference(self, shape: tuple[int, int], exposure_s: float) -> np.ndarray:
        """The diffraction-limited science image at ``exposure_s``, on a ``shape`` ROI."""
        self.bench.science_camera.set_exposure(exposure_s)
        return embed(self.bench.science_camera.psf_reference(), shape)


def embed(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """``image`` centred in zeros of ``shape`` (or itself when the shapes agree)."""
    if image.shape == tuple(shape):
        return image
    out = np.zeros(shape, image.dtype)
    r, c = (shape[0] - image.shape[0]) // 2, (shape[1] - image.shape[1]) // 2
    out[r : r + image.shape[0], c : c + image.shape[1]] = image
    return out
