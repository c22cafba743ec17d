"""The Blink SDK's C wrapper (``Blink_C_wrapper``): which variant it is, and its ctypes bindings.

Meadowlark ships several incompatible ``Blink_C_wrapper.h`` headers under the same function
names: ``Create_SDK`` takes 0, 1, 2 or 8 arguments and ``Write_image`` 2, 3, 6 or 8, and the
HDMI SDKs name the LUT loader and the thermometer differently. A C library's exports carry no
argument counts, so the variant comes from the header that ships beside the library (or from
the ``sdk_variant`` setting where there is none), and the library must export every function
that variant calls. Calling a function with the wrong number of arguments would corrupt the
stack without an error, so nothing here is guessed: a header that fits no known variant, a
setting that disagrees with the header, or a library that lacks a function is refused.
"""

from __future__ import annotations

import ctypes
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

VariantName = Literal[
    "hdmi", "hdmi-board", "pcie-overdrive-8-6", "pcie-plus-2-6", "pcie-2-3", "pcie-2-8", "pcie-legacy-8-8"
]
LIBRARY_NAMES = ("Blink_C_wrapper.dll", "libBlink_C_wrapper.so", "Blink_C_wrapper.so")
HEADER_NAME = "Blink_C_wrapper.h"


@dataclass(frozen=True)
class Variant:
    """One C-wrapper interface: how ``Create_SDK`` and ``Write_image`` are called.

    ``create``: "none" ``()``, "bool" ``(bool cpp_or_python)``, "boards" ``(unsigned* n_boards,
    int* ok)``, "overdrive" (8 arguments, bit depth first). ``write``: "hdmi2" ``(image,
    is_8_bit)``, "hdmi3" ``(board, image, is_8_bit)``, "size6" ``(board, image, size, wait,
    pulse, timeout_ms)``, "plus6" ``(board, image, wait, flip, pulse, timeout_ms)``, "three"
    ``(board, image, timeout_ms)`` with the trigger set by SetWaitForTrigger & co., "eight"
    ``(board, image, size, wait, flip, pulse_flip, pulse_refresh, timeout_ms)``.
    """

    name: str
    family: Literal["hdmi", "pcie"]
    creates: tuple[str, ...]
    write: str
    source: str  # where this interface was seen

    @property
    def thermometer(self) -> str:
        return "Get_SLMTemp" if self.family == "hdmi" else "Read_SLM_temperature"


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in (
        Variant("hdmi", "hdmi", ("none", "bool"), "hdmi2", "HDMI SDK 1.1.4.120 (1920x1152/1200 HDMI)"),
        Variant("hdmi-board", "hdmi", ("none", "bool"), "hdmi3", "HDMI SDK 1.1.4.124"),
        Variant("pcie-overdrive-8-6", "pcie", ("overdrive",), "size6", "OverDrive Plus SDK header (2020)"),
        Variant("pcie-plus-2-6", "pcie", ("boards",), "plus6", "Blink Plus PCIe SDK header"),
        Variant("pcie-2-3", "pcie", ("boards",), "three", "PCIe SDK with SetWaitForTrigger/SetFlipImmediate"),
        Variant("pcie-2-8", "pcie", ("boards",), "eight", "PCIe SDK 1.1.4.870 (HSPDM1K)"),
        Variant("pcie-legacy-8-8", "pcie", ("overdrive",), "eight", "PCIe SDK <= 1.1.4.867 (HSP512, HSP1920)"),
    )
}


class BlinkError(RuntimeError):
    """The SDK cannot be used as found; the message says what was found and what to do."""


# -- the header ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Declaration:
    returns: str  # normalised C type, e.g. "double", "int", "const char*"
    params: tuple[tuple[str, str], ...]  # (type, name)


_DECLARATION = re.compile(r"([A-Za-z_][\w\s\*]*?)\b([A-Za-z_]\w*)\s*\(([^()]*)\)\s*;")


def parse_header(text: str) -> dict[str, Declaration]:
    """Function declarations of a C header, by name (comments, ``extern "C"`` and export
    macros such as ``EXPORT_API``/``__declspec(dllexport)`` removed)."""
    text = re.sub(r"/\*.*?\*/", " ", text, flags=re.S)
    text = re.sub(r"//[^\n]*", " ", text)
    text = re.sub(r"^\s*#[^\n]*", " ", text, flags=re.M)
    text = re.sub(
        r"__declspec\s*\([^)]*\)|extern\s+\"C\"|\b[A-Z_]*(?:API|EXPORT)[A-Z_]*\b|__cdecl|__stdcall", " ", text
    )
    found = {}
    for ret, name, params in _DECLARATION.findall(text):
        ret = " ".join(ret.replace("*", " * ").split()).replace(" *", "*")
        ret = ret.split("{")[-1].split("}")[-1].split(";")[-1].strip()
        if not ret or ret in ("return", "else"):
            continue
        found[name] = Declaration(ret, _params(params))
    return found


def _params(text: str) -> tuple[tuple[str, str], ...]:
    text = text.strip()
    if text in ("", "void"):
        return ()
    out = []
    for part in text.split(","):
        words = part.replace("*", " * ").split()
        name = words[-1] if len(words) > 1 and words[-1] != "*" else ""
        ctype = " ".join(words[:-1] if name else words).replace(" *", "*")
        out.append((ctype, name))
    return tuple(out)


def variant_from_header(decls: dict[str, Declaration], where: str) -> Variant:
    """The variant a header declares; BlinkError if it fits none (names what it found)."""
    missing = [f for f in ("Create_SDK", "Write_image") if f not in decls]
    if missing:
        raise BlinkError(f"{where} declares no {' or '.join(missing)}; it is not a Blink_C_wrapper.h header")
    create, write = decls["Create_SDK"].params, decls["Write_image"].params
    hdmi = ("Load_lut" in decls or "Get_SLMTemp" in decls) and "Load_LUT_file" not in decls
    create_form = {0: "none", 1: "bool", 2: "boards", 8: "overdrive"}.get(len(create))
    write_form = None
    if hdmi:
        write_form = {2: "hdmi2", 3: "hdmi3"}.get(len(write))
    elif len(write) == 6:
        third = " ".join(write[2]).lower()
        write_form = "size6" if "size" in third else "plus6" if "wait" in third else None
    else:
        write_form = {3: "three", 8: "eight"}.get(len(write))
    for variant in VARIANTS.values():
        if (
            variant.write == write_form
            and create_form in variant.creates
            and variant.family == ("hdmi" if hdmi else "pcie")
        ):
            return variant
    raise BlinkError(
        f"{where}: Create_SDK with {len(create)} and Write_image with {len(write)} arguments "
        f"({'HDMI' if hdmi else 'PCIe'} SDK) is no Blink SDK variant this driver knows "
        f"({', '.join(VARIANTS)}); report the header to benchctl rather than forcing sdk_variant"
    )


# -- the library -----------------------------------------------------------------------------


def find_library(sdk_path: Path) -> Path:
    """The C-wrapper library: ``sdk_path`` itself or the newest one found under it."""
    if sdk_path.is_file():
        return sdk_path
    if not sdk_path.is_dir():
        raise BlinkError(f"sdk_path {str(sdk_path)!r} does not exist (looked for {' / '.join(LIBRARY_NAMES)})")
    found = [p for name in LIBRARY_NAMES for p in sdk_path.rglob(name) if "Cal Kit" not in str(p)]
    if not found:
        raise BlinkError(f"no {' / '.join(LIBRARY_NAMES)} under sdk_path {str(sdk_path)!r}")
    return max(found, key=lambda p: p.stat().st_mtime)


_LOADED: dict[str, ctypes.CDLL] = {}


def load_library(path: Path) -> ctypes.CDLL:
    """The library at ``path``, loaded once per process (a Blink SDK cannot be unloaded and
    reloaded safely: its driver handles live in the library)."""
    key = str(path.resolve())
    if key not in _LOADED:
        try:
            if sys.platform == "win32":
                _LOADED[key] = ctypes.CDLL(key, winmode=0)  # the SDK's own DLLs sit beside it
            else:
                _LOADED[key] = ctypes.CDLL(key, mode=ctypes.RTLD_LOCAL)
        except OSError as exc:
            raise BlinkError(f"{key} cannot be loaded ({exc})") from None
    return _LOADED[key]


_C_TYPES = {
    "double": ctypes.c_double,
    "float": ctypes.c_float,
    "int": ctypes.c_int,
    "unsigned int": ctypes.c_uint,
    "unsigned long": ctypes.c_ulong,
    "bool": ctypes.c_bool,
}


def c_type(name: str, where: str):
    try:
        return _C_TYPES[name]
    except KeyError:
        raise BlinkError(f"{where}: return type {name!r} is not one this driver reads") from None


class Blink:
    """The bound functions of one loaded C wrapper, for one variant. ``temperature_type`` is
    the ctypes type the thermometer returns (the header's, or the variant's documented one:
    ``double Read_SLM_temperature(int)`` on PCIe, ``float Get_SLMTemp()`` on HDMI)."""

    def __init__(self, lib: ctypes.CDLL, variant: Variant, temperature_type):
        self.lib, self.variant = lib, variant
        u8p = ctypes.POINTER(ctypes.c_ubyte)
        i, u = ctypes.c_int, ctypes.c_uint
        create = {
            "none": [],
            "bool": [ctypes.c_bool],
            "boards": [ctypes.POINTER(u), ctypes.POINTER(i)],
            "overdrive": [u, ctypes.POINTER(u), ctypes.POINTER(i), i, i, i, i, ctypes.c_char_p],
        }
        write = {
            "hdmi2": [u8p, i],
            "hdmi3": [i, u8p, i],
            "size6": [i, u8p, u, i, i, u],
            "plus6": [i, u8p, i, i, i, u],
            "three": [i, u8p, u],
            "eight": [i, u8p, u, i, i, i, i, u],
        }[variant.write]
        self._bind("Write_image", write, i)
        self._bind("Delete_SDK", [], None)
        board = [] if variant.family == "hdmi" else [i]
        self._bind(variant.thermometer, board, temperature_type, optional=True)
        if variant.family == "hdmi":
            self._bind("Load_lut", [ctypes.c_char_p], i)
            for name in ("Get_Width", "Get_Height"):
                self._bind(name, [], i)
        else:
            self._bind("ImageWriteComplete", [i, u], i)
            self._bind("Load_LUT_file", [i, ctypes.c_char_p], i)
            for name in ("Get_image_width", "Get_image_height"):
                self._bind(name, [i], i)
            for name in ("Get_image_depth", "Read_Serial_Number"):
                self._bind(name, [i], i, optional=True)
            self._bind("Get_last_error_message", [], ctypes.c_char_p, optional=True)
            self._bind("SLM_power", [i], None, optional=True)
            for name in ("SetWaitForTrigger", "SetFlipImmediate", "SetOutputPulse"):
                self._bind(name, [i, ctypes.c_bool], i, optional=variant.write != "three")
        self._create_form = None
        self._create_args = create

    def _bind(self, name: str, argtypes: list, restype, optional: bool = False) -> None:
        func = getattr(self.lib, name, None)
        if func is None:
            if optional:
                return
            raise BlinkError(
                f"the library exports no {name}, which the {self.variant.name} SDK variant calls; "
                "the header (or sdk_variant) and the library come from different SDKs"
            )
        func.argtypes, func.restype = argtypes, restype
        setattr(self, name, func)

    def has(self, name: str) -> bool:
        return name in self.__dict__

    def create_sdk(self, create_form: str, sdk_bit_depth: int) -> tuple[int, bool]:
        """Call Create_SDK; (boards found, constructed ok). HDMI reports neither: (1, True)."""
        self.lib.Create_SDK.argtypes = self._create_args[create_form]
        self.lib.Create_SDK.restype = None
        if create_form == "none":
            self.lib.Create_SDK()
            return 1, True
        if create_form == "bool":
            self.lib.Create_SDK(True)  # true: called from C++/Python (not MATLAB/LabVIEW)
            return 1, True
        boards, ok = ctypes.c_uint(0), ctypes.c_int(0)
        if create_form == "boards":
            self.lib.Create_SDK(ctypes.byref(boards), ctypes.byref(ok))
        else:
            # Nematic panel, RAM writes on, GPU if present, 20 transient frames, no OverDrive LUT:
            # the arguments Meadowlark's own examples pass for a non-OverDrive use.
            self.lib.Create_SDK(sdk_bit_depth, ctypes.byref(boards), ctypes.byref(ok), 1, 1, 1, 20, None)
        return boards.value, ok.value != 0

    def last_error(self) -> str:
        """The SDK's last error message, or '' where it has none."""
        if not self.has("Get_last_error_message"):
            return ""
        message = self.Get_last_error_message()
        return message.decode("utf-8", "replace").strip() if message else ""
