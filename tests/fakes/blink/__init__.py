"""A compiled stand-in for Meadowlark's Blink_C_wrapper, one library per SDK variant.

``build(variant, folder)`` compiles ``fake_blink.c`` with the system C compiler into
``folder/libBlink_C_wrapper.so`` beside the variant's ``Blink_C_wrapper.h`` and a LUT file;
``FakeBlink`` drives the library's test-only functions (``fake_*``): the call log, failures
on demand, the last image written.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
# variant → (Create_SDK form, Write_image form) as fake_blink.c's macros spell them
FORMS = {
    "hdmi": (1, "HDMI2"),
    "hdmi-board": (0, "HDMI3"),
    "pcie-overdrive-8-6": (8, "SIZE6"),
    "pcie-plus-2-6": (2, "PLUS6"),
    "pcie-2-3": (2, "THREE"),
    "pcie-2-8": (2, "EIGHT"),
    "pcie-legacy-8-8": (8, "EIGHT"),
}
LUT_NAME = "slm5758_at635.lut"


def compiler() -> str | None:
    return shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")


def build(variant: str, folder: Path) -> Path:
    """Compile the fake of ``variant`` into ``folder`` (made), with its header and a LUT file."""
    create, write = FORMS[variant]
    folder.mkdir(parents=True, exist_ok=True)
    library = folder / "libBlink_C_wrapper.so"
    subprocess.run(
        [
            compiler(),
            "-shared",
            "-fPIC",
            "-O1",
            "-fvisibility=hidden",
            f"-DCREATE_FORM={create}",
            f"-DWRITE_FORM={write}",
            "-o",
            str(library),
            str(HERE / "fake_blink.c"),
        ],
        check=True,
        capture_output=True,
        text=True,
        timeout=60,
    )
    shutil.copy(HERE / "headers" / f"{variant}.h", folder / "Blink_C_wrapper.h")
    # Meadowlark's LUT format: 256 lines "<grey> <12-bit drive>".
    (folder / LUT_NAME).write_text("".join(f"{k} {k * 16}\n" for k in range(256)))
    return library


class FakeBlink:
    """Controls of one compiled fake (the library stays loaded; its state is per process)."""

    def __init__(self, library: Path):
        self.library = library
        self.folder = library.parent
        self.lut = self.folder / LUT_NAME
        self.lib = ctypes.CDLL(str(library.resolve()), mode=ctypes.RTLD_LOCAL)
        self.lib.fake_log.restype = ctypes.c_char_p
        self.lib.fake_image.restype = ctypes.POINTER(ctypes.c_ubyte)
        self.lib.fake_fail.argtypes = [ctypes.c_char_p, ctypes.c_int]
        self.lib.fake_set.argtypes = [ctypes.c_char_p, ctypes.c_double]

    def reset(self) -> FakeBlink:
        self.lib.fake_reset()
        return self

    def log(self) -> list[str]:
        return [line for line in self.lib.fake_log().decode().splitlines() if line]

    def calls(self, name: str) -> list[str]:
        return [line for line in self.log() if line.startswith(name + "(")]

    def fail(self, name: str, nth: int = 0) -> None:
        """Make the ``nth`` call of ``name`` from now fail (0: every call)."""
        self.lib.fake_fail(name.encode(), nth)

    def set(self, key: str, value: float) -> None:
        self.lib.fake_set(key.encode(), value)

    @property
    def writes(self) -> int:
        return self.lib.fake_writes()

    @property
    def created(self) -> bool:
        return bool(self.lib.fake_created())

    def image(self, shape=(1152, 1920)) -> np.ndarray:
        """A copy of the last image written, (rows, cols) uint8."""
        return np.ctypeslib.as_array(self.lib.fake_image(), shape=shape).copy()
