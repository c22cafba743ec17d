"""Meadowlark Optics SLM (HSP1920 and the other Blink SDK panels) through the SDK's C wrapper.

``open()`` loads ``Blink_C_wrapper`` from ``sdk_path`` (nothing is loaded before), tells the
SDK variant from the header beside it (``drivers.meadowlark.blink``), creates the SDK, checks
the board's geometry against ``shape_px``, loads the panel's LUT (``sdk_lut_file``, Meadowlark's
``slm<serial>_at<wavelength>.lut``) and shows a flat phase. Phase goes to 8-bit grey levels
through ``SLMBase``: by default level k shows 2π·k/``two_pi_level`` rad (what a Meadowlark
LUT calibrated for the wavelength gives), or through a measured phase table (``lut_file``).

Every write sends the whole preallocated 8-bit frame, in which only the pupil region changes,
and on PCIe waits for ``ImageWriteComplete`` (the panel's buffer is ready for the next image)
within ``write_timeout_s``. A failed or timed-out write shows the flat frame before the error
is raised; ``close()`` shows flat, powers the panel down where the SDK can, and always calls
``Delete_SDK``, as does an ``open()`` that fails after ``Create_SDK``.
"""

from __future__ import annotations

import ctypes
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from benchctl.optics.units import Time_s
from drivers.meadowlark import blink
from drivers.protocols import DeviceError, DeviceTimeout, DriverContext
from drivers.slm_base import TWO_PI, SLMBase, SLMSettings


class MeadowlarkSLMSettings(SLMSettings):
    """The Blink SDK's location and how to drive the board (the YAML ``settings:`` of the SLM)."""

    sdk_path: Path = Field(
        description="the Blink SDK folder holding Blink_C_wrapper (.dll/.so) and "
        "Blink_C_wrapper.h, or the library file itself"
    )
    header_file: Path | None = Field(
        None, description="Blink_C_wrapper.h that came with the library; default: the one next to it"
    )
    sdk_variant: blink.VariantName | None = Field(
        None,
        description="the C wrapper's interface, needed only where the SDK ships no header; must agree "
        "with the header where there is one",
    )
    sdk_lut_file: Path = Field(description="the panel's LUT loaded into the SDK (Meadowlark's slm<serial>_at<nm>.lut)")
    board: int = Field(1, ge=1, description="Blink board index, 1-based (PCIe)")
    sdk_bit_depth: int = Field(
        12,
        ge=8,
        le=16,
        description="Create_SDK's SLM bit depth on 8-argument SDKs (12 for the HSP1920, 8 for the HSP512)",
    )
    two_pi_level: int = Field(
        256,
        ge=2,
        le=256,
        description="grey level that would show 2π at wavelength_m "
        "with sdk_lut_file loaded: 256 when the 8 bits span one wave",
    )
    write_timeout_s: Time_s = Field(5.0, gt=0, le=60, description="longest wait for a write to complete, s")
    wait_for_trigger: bool = Field(False, description="hold each image until the board's external trigger")
    serial: str = Field("HSP1920", min_length=1, description="name used before open(); the board's serial after")
    bit_depth: Literal[8] = Field(
        8,
        description="bits per pixel of the images sent: the SDK takes 8-bit images "
        "(the LUT maps them to the panel's 12-bit drive)",
    )

    @model_validator(mode="after")
    def _two_pi_fits(self) -> MeadowlarkSLMSettings:
        if self.lut_file is not None and self.two_pi_level != 256:
            raise ValueError("give either lut_file (measured phase per level) or two_pi_level, not both")
        return self


class MeadowlarkSLM(SLMBase):
    summary = "Meadowlark Optics SLM (Blink SDK C wrapper through ctypes)"
    Settings: ClassVar[type[MeadowlarkSLMSettings]] = MeadowlarkSLMSettings

    def __init__(self, settings: MeadowlarkSLMSettings, context: DriverContext):
        super().__init__(settings, context)
        self._sdk: blink.Blink | None = None
        self._serial = settings.serial
        self._pending = False  # a write whose ImageWriteComplete has not been waited for
        self._image = self._levels.ctypes.data_as(ctypes.POINTER(ctypes.c_ubyte))  # the one frame every write sends
        self._flat = np.empty_like(self._levels)
        self._flat_image = self._flat.ctypes.data_as(ctypes.POINTER(ctypes.c_ubyte))

    # -- identity and geometry ---------------------------------------------------------------
    @property
    def serial(self) -> str:
        return self._serial

    @property
    def device_name(self) -> str:
        return f"MeadowlarkSLM {self._serial} (board {self.settings.board})"

    @property
    def _name(self) -> str:
        return self.device_name

    def _default_lut(self) -> np.ndarray:
        return TWO_PI * np.arange(256) / self.settings.two_pi_level

    def _usable_levels(self) -> int:
        return self.settings.two_pi_level if self.settings.lut_file is None else 256

    @property
    def variant(self) -> str | None:
        """The SDK variant in use (known once open)."""
        return self._sdk.variant.name if self._sdk is not None else None

    def temperature_c(self) -> float | None:
        """The panel's temperature, °C, where the SDK reads it; None otherwise."""
        if self._sdk is None or not self._sdk.has(self._sdk.variant.thermometer):
            return None
        read = getattr(self._sdk, self._sdk.variant.thermometer)
        return float(read() if self._sdk.variant.family == "hdmi" else read(self.settings.board))

    # -- hardware hooks ----------------------------------------------------------------------
    def _open_device(self) -> None:
        sdk, create_form = self._bind()
        boards, ok = sdk.create_sdk(create_form, self.settings.sdk_bit_depth)
        try:
            self._start(sdk, boards, ok)
        except BaseException:
            sdk.Delete_SDK()
            raise
        self._sdk, self._pending = sdk, False
        self._flat.fill(self.flat_level)

    def _bind(self) -> tuple[blink.Blink, str]:
        """Find and load the library, tell its variant; raises DeviceError naming the setting."""
        s = self.settings
        try:
            library = blink.find_library(Path(s.sdk_path))
        except blink.BlinkError as exc:
            raise DeviceError(
                f"{self._name}: Blink SDK C wrapper not found: {exc}; set slm.settings.sdk_path to the "
                f"Blink SDK folder (or the library file) of the bench computer"
            ) from None
        header = Path(s.header_file) if s.header_file else library.parent / blink.HEADER_NAME
        try:
            if header.is_file():
                decls = blink.parse_header(header.read_text(encoding="utf-8", errors="replace"))
                variant = blink.variant_from_header(decls, str(header))
                if s.sdk_variant is not None and s.sdk_variant != variant.name:
                    raise blink.BlinkError(
                        f"{header} declares the {variant.name} interface but sdk_variant is "
                        f"{s.sdk_variant!r}; remove sdk_variant or point header_file at the "
                        "header of this library"
                    )
                create_form = {0: "none", 1: "bool", 2: "boards", 8: "overdrive"}[len(decls["Create_SDK"].params)]
                therm = decls.get(variant.thermometer)
                temperature = blink.c_type(therm.returns, str(header)) if therm else None
            elif s.sdk_variant is not None:
                variant = blink.VARIANTS[s.sdk_variant]
                # Without a header the HDMI Create_SDK may take () or (bool): passing the bool is
                # harmless to the no-argument form under the C calling convention.
                create_form = variant.creates[-1]
                temperature = ctypes.c_float if variant.family == "hdmi" else ctypes.c_double
            else:
                raise blink.BlinkError(
                    f"no {blink.HEADER_NAME} next to {library} to tell the SDK variant from; "
                    "set slm.settings.header_file to the SDK's header, or sdk_variant to one of "
                    f"{', '.join(blink.VARIANTS)}"
                )
            sdk = blink.Blink(blink.load_library(library), variant, temperature or ctypes.c_double)
        except blink.BlinkError as exc:
            raise DeviceError(f"{self._name}: {exc}") from None
        return sdk, create_form

    def _start(self, sdk: blink.Blink, boards: int, ok: bool) -> None:
        s = self.settings
        if not ok:
            raise DeviceError(
                f"{self._name}: Create_SDK failed ({sdk.last_error() or 'no message'}); check the "
                "board is powered and its driver installed, and no other program holds it"
            )
        if boards < s.board:
            raise DeviceError(
                f"{self._name}: the SDK found {boards} board(s), board {s.board} was asked for; "
                "set slm.settings.board or check the PCIe cable and power"
            )
        hdmi = sdk.variant.family == "hdmi"
        size = (
            (sdk.Get_Height(), sdk.Get_Width())
            if hdmi
            else (sdk.Get_image_height(s.board), sdk.Get_image_width(s.board))
        )
        if size != tuple(s.shape_px):
            raise DeviceError(
                f"{self._name}: the panel is {size[0]} × {size[1]} px but shape_px is "
                f"{tuple(s.shape_px)}; set slm.settings.shape_px to [{size[0]}, {size[1]}]"
            )
        if not hdmi and sdk.has("Get_image_depth") and sdk.Get_image_depth(s.board) > 12:
            raise DeviceError(
                f"{self._name}: the board takes {sdk.Get_image_depth(s.board)}-bit images; this "
                "driver sends 8-bit images: use an 8-bit image mode of the SDK"
            )
        lut = str(s.sdk_lut_file).encode("utf-8")
        if not Path(s.sdk_lut_file).is_file():
            raise DeviceError(
                f"{self._name}: sdk_lut_file {str(s.sdk_lut_file)!r} does not exist; set "
                "slm.settings.sdk_lut_file to the panel's LUT (slm<serial>_at<nm>.lut)"
            )
        loaded = sdk.Load_lut(lut) if hdmi else sdk.Load_LUT_file(s.board, lut)
        if loaded != 1:
            raise DeviceError(
                f"{self._name}: the SDK refused sdk_lut_file {str(s.sdk_lut_file)!r} "
                f"({sdk.last_error() or f'returned {loaded}'}); check it is the panel's .lut file"
            )
        if sdk.variant.write == "three":
            for setter, value in (
                ("SetWaitForTrigger", s.wait_for_trigger),
                ("SetFlipImmediate", False),
                ("SetOutputPulse", False),
            ):
                if getattr(sdk, setter)(s.board, value) != 1:
                    raise DeviceError(
                        f"{self._name}: {setter} failed ({sdk.last_error() or 'no message'}); "
                        "check the board firmware supports it"
                    )
        if sdk.has("SLM_power"):
            sdk.SLM_power(1)
        if sdk.has("Read_Serial_Number"):
            number = sdk.Read_Serial_Number(s.board)
            if number > 0:
                self._serial = str(number)

    def _close_device(self) -> None:
        sdk, self._sdk = self._sdk, None
        if sdk is None:
            return
        try:
            if self._pending:
                self._pending = False
                sdk.ImageWriteComplete(self.settings.board, self._timeout_ms)
            if sdk.has("SLM_power"):
                sdk.SLM_power(0)
        finally:
            sdk.Delete_SDK()

    def _send(self, levels: np.ndarray, wait: bool) -> None:
        try:
            self._write(self._image, wait)
        except DeviceError as exc:
            raise self._flattened(exc) from None

    # -- internals ---------------------------------------------------------------------------
    @property
    def _timeout_ms(self) -> int:
        return round(self.settings.write_timeout_s * 1000)

    def _write(self, image, wait: bool) -> None:
        sdk, s = self._sdk, self.settings
        if sdk is None:
            raise DeviceError(f"{self._name}: the SDK is not loaded; open() the SLM first")
        if self._pending:
            self._complete()
        n = s.shape_px[0] * s.shape_px[1]
        trig, t = int(s.wait_for_trigger), self._timeout_ms
        form = sdk.variant.write
        if form == "hdmi2":
            ok = sdk.Write_image(image, 1)
        elif form == "hdmi3":
            ok = sdk.Write_image(s.board, image, 1)
        elif form == "size6":
            ok = sdk.Write_image(s.board, image, n, trig, 0, t)
        elif form == "plus6":
            ok = sdk.Write_image(s.board, image, trig, 0, 0, t)
        elif form == "three":
            ok = sdk.Write_image(s.board, image, t)
        else:  # "eight"; flip_immediate stays off: with it on, pixels may show two images at once
            ok = sdk.Write_image(s.board, image, n, trig, 0, 0, 0, t)
        if ok != 1:
            raise DeviceError(
                f"{self._name}: Write_image failed ({sdk.last_error() or f'returned {ok}'}, the DMA "
                "to the board did not complete); check the board with Meadowlark's Blink software"
            )
        if sdk.variant.family == "pcie":
            self._pending = True
            if wait:
                self._complete()

    def _complete(self) -> None:
        self._pending = False
        if self._sdk.ImageWriteComplete(self.settings.board, self._timeout_ms) != 1:
            cause = "no external trigger arrived" if self.settings.wait_for_trigger else "the board did not finish"
            raise DeviceTimeout(
                f"{self._name}: the image write did not complete within write_timeout_s "
                f"{self.settings.write_timeout_s:g} s ({cause}); check the trigger cable and "
                "wait_for_trigger, or raise slm.settings.write_timeout_s"
            )

    def _flattened(self, exc: DeviceError) -> DeviceError:
        """``exc`` with what became of the panel: the flat frame is written (once, no retry of
        the failed image), and the base's levels say so."""
        try:
            self._write(self._flat_image, True)
            self._levels.fill(self.flat_level)
            outcome = "the SLM was set flat"
        except DeviceError as again:
            outcome = f"setting it flat failed too ({again})"
        return type(exc)(f"{exc}; {outcome}")
