"""Camera pixel formats: what a device sends and the mono image a driver delivers.

GenICam (PFNC) and GigE Vision (GVSP) name the same bit depths in two packings:

- ``Mono10p`` / ``Mono12p`` (PFNC): pixels are a little-endian bit stream, pixel 0 in the
  lowest bits (Mono12p: 2 pixels in 3 bytes, Mono10p: 4 pixels in 5 bytes);
- ``Mono10Packed`` / ``Mono12Packed`` (GVSP 1.x): 2 pixels in 3 bytes, byte 0 and byte 2
  the high bits of pixel 0 and pixel 1, byte 1 their low bits (pixel 0 in its low nibble).

Unpacked 10/12/16-bit formats are little-endian uint16, LSB-aligned. Colour formats of 8 bits
(``RGB8``, ``BGR8``, ``RGBa8``, ``BGRa8``) become Mono8 as the rounded mean of R, G and B: the
only use here is a simulator that has no mono format.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DeviceFormat:
    delivered: str  # the mono format of the frames the driver returns (Mono8/10/12/16)
    bits_per_pixel: float  # on the wire
    channels: int = 1


DEVICE_FORMATS: dict[str, DeviceFormat] = {
    "Mono8": DeviceFormat("Mono8", 8),
    "Mono10": DeviceFormat("Mono10", 16),
    "Mono12": DeviceFormat("Mono12", 16),
    "Mono16": DeviceFormat("Mono16", 16),
    "Mono10p": DeviceFormat("Mono10", 10),
    "Mono12p": DeviceFormat("Mono12", 12),
    "Mono10Packed": DeviceFormat("Mono10", 12),
    "Mono12Packed": DeviceFormat("Mono12", 12),
    "RGB8": DeviceFormat("Mono8", 24, 3),
    "BGR8": DeviceFormat("Mono8", 24, 3),
    "RGBa8": DeviceFormat("Mono8", 32, 4),
    "BGRa8": DeviceFormat("Mono8", 32, 4),
}


def check_device_format(device_format: str, pixel_format: str) -> None:
    """ValueError unless ``device_format`` is known and delivers ``pixel_format``."""
    if device_format not in DEVICE_FORMATS:
        raise ValueError(
            f"device_pixel_format {device_format!r} is not one this driver decodes ({', '.join(DEVICE_FORMATS)})"
        )
    delivered = DEVICE_FORMATS[device_format].delivered
    if delivered != pixel_format:
        raise ValueError(
            f"device_pixel_format {device_format} delivers {delivered} frames but pixel_format is "
            f"{pixel_format}; set pixel_format: {delivered}"
        )


def payload_bytes(device_format: str, width: int, height: int) -> int:
    return int(np.ceil(width * height * DEVICE_FORMATS[device_format].bits_per_pixel / 8))


def to_mono(raw, device_format: str, height: int, width: int) -> np.ndarray:
    """The (height, width) mono image (uint8 or LSB-aligned uint16) of a raw buffer."""
    buf = np.frombuffer(raw, np.uint8)
    n = height * width
    need = payload_bytes(device_format, width, height)
    if buf.size < need:
        raise ValueError(f"{device_format} {width} × {height} needs {need} bytes, the buffer has {buf.size}")
    buf = buf[:need]
    fmt = DEVICE_FORMATS[device_format]
    if device_format == "Mono8":
        return buf.reshape(height, width).copy()
    if fmt.channels > 1:
        rgb = buf.reshape(n, fmt.channels)[:, :3].astype(np.uint16)
        return ((rgb.sum(axis=1) + 1) // 3).astype(np.uint8).reshape(height, width)
    if fmt.bits_per_pixel == 16:
        return buf.view("<u2").astype(np.uint16).reshape(height, width)
    if device_format in ("Mono12p", "Mono12Packed", "Mono10Packed"):
        if n % 2:
            raise ValueError(f"{device_format} packs pixel pairs; {width} × {height} is odd")
        b = buf.reshape(-1, 3).astype(np.uint16)
        out = np.empty((b.shape[0], 2), np.uint16)
        if device_format == "Mono12p":
            out[:, 0] = b[:, 0] | ((b[:, 1] & 0x0F) << 8)
            out[:, 1] = (b[:, 1] >> 4) | (b[:, 2] << 4)
        elif device_format == "Mono12Packed":
            out[:, 0] = (b[:, 0] << 4) | (b[:, 1] & 0x0F)
            out[:, 1] = (b[:, 2] << 4) | (b[:, 1] >> 4)
        else:
            out[:, 0] = (b[:, 0] << 2) | (b[:, 1] & 0x03)
            out[:, 1] = (b[:, 2] << 2) | ((b[:, 1] >> 4) & 0x03)
        return out.reshape(height, width)
    # Mono10p: 4 pixels in 5 bytes, a little-endian 40-bit word
    if n % 4:
        raise ValueError(f"Mono10p packs groups of 4 pixels; {width} × {height} is not a multiple of 4")
    b = buf.reshape(-1, 5).astype(np.uint64)
    word = b[:, 0] | (b[:, 1] << 8) | (b[:, 2] << 16) | (b[:, 3] << 24) | (b[:, 4] << 32)
    out = np.stack([(word >> (10 * k)) & 0x3FF for k in range(4)], axis=1).astype(np.uint16)
    return out.reshape(height, width)
