"""Batches of independent von Kármán phase screens in torch (training data, on CPU or GPU).

The FFT screen and its subharmonics follow ``phasescreen.phase_screen`` (same PSD function,
same Lane/Johansson-Gavel subharmonic levels); here the subharmonic plane waves, identical
for every screen of a grid, are computed once, so a batch costs one batched FFT and one
matrix product. Screens are drawn for r0 = 1 m and scaled per screen by r0^(−5/6), exact for
a von Kármán PSD at fixed L0.
"""

from __future__ import annotations

import numpy as np

from benchctl.optics.phasescreen import von_karman_psd


class ScreenBatch:
    """``draw(r0_m, generator)``: screens (B, crop_px, crop_px) rad, float32, at the wavelength
    r0 is given at, cut from the corner of periodic (fft_px, fft_px) FFT screens of
    ``pixel_m`` sampling (fft_px ≥ 2·crop_px keeps the FFT's periodicity out of the crop).

    The real and imaginary parts of one complex FFT of circular Gaussian noise are two
    independent screens of the same statistics; both are used, halving the cost per screen."""

    def __init__(
        self, crop_px: int, pixel_m: float, L0_m: float, fft_px: int | None = None, subharmonics: int = 3, device="cpu"
    ):
        import torch

        n = fft_px or 2 * crop_px
        if n < crop_px:
            raise ValueError(f"fft_px {n} is smaller than the crop {crop_px}")
        self.crop_px, self.n, self.device = crop_px, n, torch.device(device)
        df = 1.0 / (n * pixel_m)
        f = np.fft.fftfreq(n, pixel_m)
        amplitude = np.sqrt(von_karman_psd(np.hypot(f[None, :], f[:, None]), 1.0, L0_m)) * df
        amplitude[0, 0] = 0.0
        self._amplitude = torch.as_tensor(amplitude * n * n, dtype=torch.float32, device=self.device)
        x = np.arange(crop_px) * pixel_m
        waves, weights, wave_frequencies = [], [], []
        for p in range(1, subharmonics + 1):
            s = df / 3**p
            for a in (-1, 0, 1):
                for b in (-1, 0, 1):
                    if a or b:
                        waves.append(np.exp(2j * np.pi * (a * s * x[None, :] + b * s * x[:, None])).ravel())
                        weights.append(np.sqrt(von_karman_psd(np.hypot(a * s, b * s), 1.0, L0_m)) * s)
                        wave_frequencies.append((a * s, b * s))
        self._waves = torch.as_tensor(np.stack(waves), dtype=torch.complex64, device=self.device)
        self._wave_amplitude = torch.as_tensor(np.array(weights), dtype=torch.float32, device=self.device)
        # Frequencies in cycles per pixel, (x: along a row, y: down a column), to move the screens.
        self._wave_frequency_px = torch.as_tensor(
            np.array(wave_frequencies) * pixel_m, dtype=torch.float32, device=self.device
        )
        f_px = torch.fft.fftfreq(n, device=self.device)
        self._fft_frequency_px = (f_px[None, :], f_px[:, None])

    def draw(self, r0_m, generator):
        """Screens (B, crop_px, crop_px) rad for Fried parameters ``r0_m`` (B,) m (torch or numpy)."""
        import torch

        r0 = torch.as_tensor(r0_m, dtype=torch.float32, device=self.device).reshape(-1)
        b = r0.shape[0]
        complex_screens = self.moved(*self.spectra((b + 1) // 2, generator))
        screen = torch.cat([complex_screens.real, complex_screens.imag])[:b]
        return without_piston(screen) * r0[:, None, None] ** (-5 / 6)

    def spectra(self, b: int, generator):
        """What ``b`` complex screens at r0 = 1 m are made of: the periodic screen's spectrum
        (b, fft_px, fft_px) and the subharmonics' coefficients (b, k), complex64. Their real and
        imaginary parts are two independent screens (``moved`` cuts them)."""
        import torch

        n, k = self.n, self._waves.shape[0]
        noise = torch.randn((b, 2, n, n), generator=generator, device=self.device)
        spectrum = torch.complex(noise[:, 0], noise[:, 1]) * self._amplitude
        coeffs = torch.randn((b, 2, k), generator=generator, device=self.device)
        return spectrum, torch.complex(coeffs[:, 0], coeffs[:, 1]) * self._wave_amplitude

    def moved(self, spectrum, coeffs, shift_px=None):
        """Complex screens (b, crop_px, crop_px) at r0 = 1 m (piston not removed) of ``spectra``,
        the pattern moved by ``shift_px`` (b, 2) pixels (x: toward increasing column, y: toward
        increasing row; sub-pixel exact, a phase ramp on every Fourier component, the
        subharmonics' included). The FFT screen is periodic: the pattern repeats after fft_px of
        travel."""
        import torch

        c = self.crop_px
        if shift_px is not None:
            dx, dy = shift_px[:, 0, None, None], shift_px[:, 1, None, None]
            fx, fy = self._fft_frequency_px
            spectrum = spectrum * torch.exp(-2j * torch.pi * (fx * dx + fy * dy))
            coeffs = coeffs * torch.exp(-2j * torch.pi * (shift_px @ self._wave_frequency_px.T))
        screens = torch.fft.ifft2(spectrum)[:, :c, :c]
        return screens + (coeffs @ self._waves).reshape(-1, c, c)


def without_piston(screens):
    """(B, N, N) screens minus each one's mean over the square."""
    return screens - screens.mean(dim=(-2, -1), keepdim=True)
