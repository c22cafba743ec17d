"""What a camera puts on the wire for a mono image, written bit by bit from the format
definitions (independent of ``drivers.pixel_formats``, which unpacks with array arithmetic)."""

from __future__ import annotations

import numpy as np

_BITS = {"Mono10p": 10, "Mono12p": 12}


def pack(image: np.ndarray, device_format: str) -> bytes:
    """Raw bytes of a mono ``image`` in ``device_format`` (Mono8/10/12/16, Mono10p/12p, Mono10Packed/12Packed)."""
    values = [int(v) for v in np.asarray(image).ravel()]
    if device_format == "Mono8":
        return bytes(values)
    if device_format in ("Mono10", "Mono12", "Mono16"):
        return b"".join(v.to_bytes(2, "little") for v in values)
    if device_format in _BITS:  # PFNC: one little-endian bit stream, pixel 0 in the lowest bits
        bits = _BITS[device_format]
        stream = sum(v << (bits * i) for i, v in enumerate(values))
        return stream.to_bytes(len(values) * bits // 8, "little")
    low_bits = {"Mono12Packed": 4, "Mono10Packed": 2}[device_format]  # GVSP: high bits whole, low bits shared
    out = bytearray()
    for a, b in zip(values[0::2], values[1::2], strict=True):
        out += bytes([a >> low_bits, (a & ((1 << low_bits) - 1)) | ((b & ((1 << low_bits) - 1)) << 4), b >> low_bits])
    return bytes(out)


def pack_fast(image: np.ndarray, device_format: str) -> bytes:
    """``pack`` for whole camera frames (vectorised; checked against ``pack`` in the tests)."""
    v = np.ascontiguousarray(image).ravel().astype(np.uint16)
    if device_format == "Mono8":
        return v.astype(np.uint8).tobytes()
    if device_format in ("Mono10", "Mono12", "Mono16"):
        return v.astype("<u2").tobytes()
    p = v.reshape(-1, 2)
    out = np.empty((p.shape[0], 3), np.uint8)
    if device_format == "Mono12p":
        out[:, 0], out[:, 1], out[:, 2] = p[:, 0] & 0xFF, (p[:, 0] >> 8) | ((p[:, 1] & 0xF) << 4), p[:, 1] >> 4
    else:
        low = {"Mono12Packed": 4, "Mono10Packed": 2}[device_format]
        mask = (1 << low) - 1
        out[:, 0], out[:, 1], out[:, 2] = p[:, 0] >> low, (p[:, 0] & mask) | ((p[:, 1] & mask) << 4), p[:, 1] >> low
    return out.tobytes()
