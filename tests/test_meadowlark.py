"""The Meadowlark driver against a compiled fake of each Blink SDK variant's C wrapper.

The fake (tests/fakes/blink/fake_blink.c) exports the variant's symbols with its signatures,
logs every call with its arguments, keeps the last image and fails on demand, so these tests
see what the panel would be sent.
"""

from __future__ import annotations

import ctypes

import numpy as np
import pytest

from drivers.meadowlark.slm import MeadowlarkSLM
from drivers.protocols import DeviceError, DeviceTimeout, DriverContext

PCIE = ["pcie-overdrive-8-6", "pcie-plus-2-6", "pcie-2-3", "pcie-2-8", "pcie-legacy-8-8"]
HDMI = ["hdmi", "hdmi-board"]
N_PX = 1152 * 1920


def slm_on(fake, **settings) -> MeadowlarkSLM:
    base = {"sdk_path": str(fake.folder), "sdk_lut_file": str(fake.lut)}
    return MeadowlarkSLM(MeadowlarkSLM.Settings.model_validate({**base, **settings}), DriverContext())


def pupil(slm, value=0.0) -> np.ndarray:
    d = slm.settings.pupil_diameter_px
    return np.full((d, d), value)


# -- each variant is called with its own signature -------------------------------------------
EXPECTED_WRITE = {
    "hdmi": "Write_image(image, 1)",
    "hdmi-board": "Write_image(1, image, 1)",
    "pcie-overdrive-8-6": f"Write_image(1, image, {N_PX}, 0, 0, 5000)",
    "pcie-plus-2-6": "Write_image(1, image, 0, 0, 0, 5000)",
    "pcie-2-3": "Write_image(1, image, 5000)",
    "pcie-2-8": f"Write_image(1, image, {N_PX}, 0, 0, 0, 0, 5000)",
    "pcie-legacy-8-8": f"Write_image(1, image, {N_PX}, 0, 0, 0, 0, 5000)",
}
EXPECTED_CREATE = {
    "hdmi": "Create_SDK(1)",
    "hdmi-board": "Create_SDK()",
    "pcie-overdrive-8-6": "Create_SDK(12, n_boards*, ok*, 1, 1, 1, 20, NULL)",
    "pcie-legacy-8-8": "Create_SDK(12, n_boards*, ok*, 1, 1, 1, 20, NULL)",
}


@pytest.mark.parametrize("variant", PCIE + HDMI)
def test_each_variant_is_told_from_its_header_and_called_with_its_signature(variant, fake_blink):
    fake = fake_blink(variant)
    slm = slm_on(fake)
    with slm:
        assert slm.variant == variant
        slm.write(pupil(slm, np.pi))
        slm.write(pupil(slm, np.pi / 2))
    log = fake.log()
    assert log[0] == EXPECTED_CREATE.get(variant, "Create_SDK(n_boards*, ok*)")
    assert log[-1] == "Delete_SDK()" and not fake.created
    writes = [line for line in log if line.startswith("Write_image(")]
    assert writes == [EXPECTED_WRITE[variant]] * 4  # open's flat, two writes, close's flat
    assert (f"Load_lut({fake.lut})" if variant in HDMI else f"Load_LUT_file(1, {fake.lut})") in log
    if variant in PCIE:
        # Every write is followed by its ImageWriteComplete (the fake refuses a write while busy).
        after = [log[i + 1] for i, line in enumerate(log) if line.startswith("Write_image(")]
        assert after == ["ImageWriteComplete(1, 5000)"] * 4
        assert log.index("SLM_power(1)") < log.index("SLM_power(0)") < log.index("Delete_SDK()")
    if variant == "pcie-2-3":
        assert log.index("SetWaitForTrigger(1, 0)") < log.index(EXPECTED_WRITE[variant])
    assert (fake.image() == 0).all()  # closed flat: level 0 shows phase 0


@pytest.mark.parametrize("variant", ["pcie-legacy-8-8", "hdmi"])
def test_temperature_is_read_with_the_declared_return_type(variant, fake_blink):
    fake = fake_blink(variant)
    fake.set("temperature", 36.6)  # not a float32 number: a double read of a float return would be garbage
    with slm_on(fake) as slm:
        reading = slm.temperature_c()
    if variant == "hdmi":
        assert reading == pytest.approx(float(np.float32(36.6)), abs=0) and reading != 36.6
        # The check can fail: reading the float return as a double gives another number.
        wrong = ctypes.CDLL(str(fake.library.resolve())).Get_SLMTemp
        wrong.restype = ctypes.c_double
        assert wrong() != pytest.approx(36.6, abs=1)
    else:
        assert reading == 36.6


def test_only_the_pupil_region_changes_between_writes(fake_blink):
    fake = fake_blink()
    slm = slm_on(fake)
    rows, cols = slm.pupil_slices
    rng = np.random.default_rng(3)
    with slm:
        slm.write(rng.uniform(0, 2 * np.pi, pupil(slm).shape))
        first = fake.image()
        slm.write(rng.uniform(0, 2 * np.pi, pupil(slm).shape))
        second = fake.image()
    outside = np.ones(first.shape, bool)
    outside[rows, cols] = False
    assert (first[outside] == 0).all() and (second[outside] == 0).all()
    assert np.mean(first[rows, cols] != second[rows, cols]) > 0.9
    assert (rows.start, cols.start) == ((1152 - 560) // 2, (1920 - 560) // 2)


@pytest.mark.parametrize("two_pi_level", [256, 200])
def test_phase_goes_to_grey_levels_through_the_two_pi_level(two_pi_level, fake_blink):
    fake = fake_blink()
    slm = slm_on(fake, two_pi_level=two_pi_level)
    rng = np.random.default_rng(4)
    # Phases a quarter level away from a level, over several waves and negative ones.
    target = rng.integers(0, two_pi_level, pupil(slm).shape)
    phase = 2 * np.pi * (target + rng.choice([-0.25, 0.25], target.shape)) / two_pi_level
    phase += 2 * np.pi * rng.integers(-3, 4, target.shape)
    with slm:
        slm.write(phase)
        rows, cols = slm.pupil_slices
        sent = fake.image()[rows, cols]
    assert np.array_equal(sent, target.astype(np.uint8))
    assert sent.max() < two_pi_level  # levels past 2π are never needed


def test_nothing_is_loaded_before_open(fake_blink, tmp_path):
    slm = MeadowlarkSLM(
        MeadowlarkSLM.Settings.model_validate({"sdk_path": str(tmp_path / "nowhere"), "sdk_lut_file": "x.lut"}),
        DriverContext(),
    )
    assert slm.variant is None and slm.lut.shape == (256,)
    with pytest.raises(DeviceError) as err:
        slm.open()
    message = str(err.value)
    assert "\n" not in message and "MeadowlarkSLM" in message
    assert "sdk_path" in message and "libBlink_C_wrapper.so" in message and "set slm.settings.sdk_path" in message


def test_the_variant_is_never_guessed(fake_blink, tmp_path):
    fake = fake_blink("pcie-2-8")
    header = fake.folder / "Blink_C_wrapper.h"
    # The header and the setting disagree.
    with pytest.raises(DeviceError, match=r"declares the pcie-2-8 interface but sdk_variant is 'pcie-plus-2-6'"):
        slm_on(fake, sdk_variant="pcie-plus-2-6").open()
    # No header: the setting is required, and then trusted.
    lone = tmp_path / "lib"
    lone.mkdir()
    (lone / "libBlink_C_wrapper.so").symlink_to(fake.library)
    with pytest.raises(
        DeviceError, match="no Blink_C_wrapper.h next to .*set slm.settings.header_file .* or sdk_variant"
    ):
        slm_on(fake, sdk_path=str(lone)).open()
    with slm_on(fake, sdk_path=str(lone), sdk_variant="pcie-2-8") as slm:
        slm.write(pupil(slm, 1.0))
    assert not fake.created
    # A header of another SDK than the library: the library lacks what the header's variant calls.
    wrong = tmp_path / "wrong.h"
    wrong.write_text(
        header.read_text()
        .replace("Load_LUT_file(int board, char* LUT_file)", "Load_lut(char* path)")
        .replace("Read_SLM_temperature(int board)", "Get_SLMTemp()")
        .replace(
            "int Write_image(int board, unsigned char* image, unsigned int image_size, int wait_for_trigger,\n"
            + " " * 38
            + "int flip_immediate, int output_pulse_image_flip, int output_pulse_image_refresh, "
            "unsigned int trigger_timeout_ms);",
            "int Write_image(unsigned char* image, int is_8_bit);",
        )
        .replace("void Create_SDK(unsigned int* n_boards_found, int *constructed_ok);", "void Create_SDK();")
    )
    fake.reset()
    with pytest.raises(DeviceError, match="exports no Load_lut, which the hdmi SDK variant calls"):
        slm_on(fake, header_file=str(wrong)).open()
    # An unknown interface is refused, not forced.
    odd = tmp_path / "odd.h"
    odd.write_text(
        "void Create_SDK(int a, int b, int c); int Write_image(int board, unsigned char* i); "
        "int Load_LUT_file(int board, char* f);"
    )
    with pytest.raises(DeviceError, match="no Blink SDK variant this driver knows"):
        slm_on(fake, header_file=str(odd)).open()
    assert fake.calls("Create_SDK") == []  # nothing was called on a library it could not tell


@pytest.mark.parametrize(
    "failure, setup, expected",
    [
        ("create", lambda f: f.fail("Create_SDK"), "Create_SDK failed"),
        ("no board", lambda f: f.set("boards", 0), "found 0 board"),
        ("geometry", lambda f: f.set("width", 1024), "set slm.settings.shape_px to \\[1152, 1024\\]"),
        ("lut", lambda f: f.fail("Load_LUT"), "refused sdk_lut_file"),
    ],
)
def test_a_failed_open_always_deletes_the_sdk(failure, setup, expected, fake_blink):
    fake = fake_blink()
    setup(fake)
    with pytest.raises(DeviceError, match=expected) as err:
        slm_on(fake).open()
    assert "\n" not in str(err.value) and "MeadowlarkSLM" in str(err.value)
    assert fake.log()[-1] == "Delete_SDK()" and not fake.created
    assert fake.writes == 0  # nothing shown on a panel it could not set up


def test_missing_lut_file_names_the_setting(fake_blink, tmp_path):
    fake = fake_blink()
    with pytest.raises(DeviceError, match="sdk_lut_file .* does not exist; set slm.settings.sdk_lut_file"):
        slm_on(fake, sdk_lut_file=str(tmp_path / "gone.lut")).open()
    assert fake.log()[-1] == "Delete_SDK()"


@pytest.mark.parametrize(
    "fails, error, words",
    [
        ("ImageWriteComplete", DeviceTimeout, "did not complete within write_timeout_s 0.25 s"),
        ("Write_image", DeviceError, "Write_image failed (fake failure of Write_image"),
    ],
)
def test_a_failed_write_leaves_the_panel_flat(fails, error, words, fake_blink):
    fake = fake_blink()
    slm = slm_on(fake, write_timeout_s="250ms")
    with slm:
        slm.write(pupil(slm, 2.0))
        assert (fake.image() != 0).any()
        fake.fail(fails, 1)
        with pytest.raises(error) as err:
            slm.write(pupil(slm, 1.0))
        message = str(err.value)
        assert "\n" not in message and words in message and "MeadowlarkSLM 5758 (board 1)" in message
        assert message.endswith("the SLM was set flat")
        assert (fake.image() == 0).all() and (slm.levels == 0).all()
        slm.write(pupil(slm, 1.0))  # and it goes on working
    assert fake.log()[-1] == "Delete_SDK()"
    assert "ImageWriteComplete(1, 250)" in fake.log()


def test_write_without_wait_completes_before_the_next_write(fake_blink):
    fake = fake_blink()
    with slm_on(fake) as slm:
        slm.write(pupil(slm, 1.0), wait=False)
        assert fake.log()[-1].startswith("Write_image(")  # returned after the DMA
        slm.write(pupil(slm, 2.0), wait=False)  # the fake refuses a write while the last one is pending
        assert fake.log()[-2:] == ["ImageWriteComplete(1, 5000)", fake.log()[-1]]
    assert "BUSY" not in "".join(fake.log())


def test_close_deletes_the_sdk_even_when_the_flat_write_fails(fake_blink):
    fake = fake_blink()
    slm = slm_on(fake)
    slm.open()
    fake.fail("Write_image")
    with pytest.raises(DeviceError, match="setting it flat failed too"):
        slm.close()
    assert not slm.is_open and fake.log()[-1] == "Delete_SDK()"
