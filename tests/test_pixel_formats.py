"""Unpacking every wire format against a bit-by-bit packer written from the format definitions."""

from __future__ import annotations

import numpy as np
import pytest
from fakes.pixels import pack, pack_fast

from drivers.pixel_formats import check_device_format, payload_bytes, to_mono

MONO = {
    "Mono8": 8,
    "Mono10": 10,
    "Mono12": 12,
    "Mono16": 16,
    "Mono10p": 10,
    "Mono12p": 12,
    "Mono10Packed": 10,
    "Mono12Packed": 12,
}


@pytest.mark.parametrize("device_format", MONO)
def test_unpacking_inverts_the_wire_format(device_format):
    rng = np.random.default_rng(7)
    bits = MONO[device_format]
    image = rng.integers(0, 2**bits, (6, 8))
    image[0, :4] = [0, 2**bits - 1, 1, 2 ** (bits - 1)]  # the extremes and the top bit alone
    raw = pack(image, device_format)
    assert len(raw) == payload_bytes(device_format, 8, 6)
    out = to_mono(raw, device_format, 6, 8)
    assert out.dtype == (np.uint8 if bits == 8 else np.uint16)
    assert np.array_equal(out, image)
    if device_format not in ("Mono10p",):
        assert pack_fast(image, device_format) == raw


def test_known_bytes_of_the_two_12_bit_packings():
    # Pixels 0xABC and 0x123: GVSP Mono12Packed puts the high bytes whole, PFNC Mono12p streams bits.
    pair = np.array([[0xABC, 0x123]])
    assert pack(pair, "Mono12Packed") == bytes([0xAB, 0x3C, 0x12])
    assert pack(pair, "Mono12p") == bytes([0xBC, 0x3A, 0x12])
    assert np.array_equal(to_mono(bytes([0xAB, 0x3C, 0x12]), "Mono12Packed", 1, 2), pair)
    assert np.array_equal(to_mono(bytes([0xBC, 0x3A, 0x12]), "Mono12p", 1, 2), pair)


def test_colour_becomes_the_mean_of_rgb_and_formats_are_checked():
    rgba = np.array([[[30, 60, 90, 255], [255, 255, 254, 0]]], np.uint8)
    assert np.array_equal(to_mono(rgba.tobytes(), "RGBa8", 1, 2), [[60, 255]])
    with pytest.raises(ValueError, match="set pixel_format: Mono12"):
        check_device_format("Mono12Packed", "Mono8")
    with pytest.raises(ValueError, match="not one this driver decodes"):
        check_device_format("YUV422", "Mono8")
    with pytest.raises(ValueError, match="needs 12 bytes"):
        to_mono(b"\0" * 11, "Mono12Packed", 2, 4)
