"""Pyramid wavefront sensor forward model (Fourier optics), numpy and batched torch.

Field E = A·exp(iφ) on an (N, N) pupil, zero-padded to (M, M); a half-pixel phasor puts the
PSF centre, and so the pyramid apex, between four focal-plane pixels; the four-sided pyramid
is the phase mask exp(i·2π·s·(|u|+|v|)/M) with s the half separation of the sub-pupil images;
the detector sees I = |IFFT(mask·FFT(E))|², cropped to the four sub-pupils and binned.
Modulation of r λ/D averages K tilted copies (K ≥ 2πr, a multiple of 4), computed as one batch.

The mask is separable, exp(i·2π·s·|u|/M)·exp(i·2π·s·|v|/M), so IFFT2(mask·FFT2(·)) is the
circulant 1-D operator T = IFFT·diag(a)·FFT applied to rows and columns. Only the N pupil
columns of the zero-padded field are non-zero and only the F detector rows are kept, so the
forward model is evaluated exactly as T_c·E·T_cᵀ with T_c the (F, N) block of T: two small
matrix products instead of two (M, M) FFTs (same numbers to float32 rounding).

Intensities are photons per unit input flux: a frame sums to ≤ 1 (light diffracted outside
the crop is lost, as on a detector).
"""

from __future__ import annotations

import math

import numpy as np

from benchctl.optics.pupil import circular_pupil


def modulation_points(radius_lambda_over_d: float, n_points: int | None = None) -> int:
    """Number of modulation points: at least 2πr, a multiple of 4; 1 without modulation."""
    if radius_lambda_over_d <= 0:
        return 1
    k = n_points or 4 * math.ceil(2 * math.pi * radius_lambda_over_d / 4)
    if k % 4:
        raise ValueError(f"modulation points must be a multiple of 4, got {k}")
    return k


class PyramidWFS:
    """Non-modulated or modulated PyWFS on an ``n_pupil`` px pupil.

    ``fft_px`` M (even, ≥ 2N) sets the focal sampling: M/N px per λ/D. ``separation_px``
    (even) is the centre-to-centre distance of adjacent sub-pupil images on the detector
    (default N: pupils touch, as in the paper's 68 px / 136 px geometry). ``binning`` b:
    the phase is given on N·b px and b×b detector pixels are summed, so each sub-pupil is
    N px across on the detector either way.

    ``forward(phase)``: phase (..., N·b, N·b) rad, numpy or torch → intensity
    (..., F, F) float32 of the same library, F = (separation + N).
    """

    def __init__(
        self,
        n_pupil: int,
        fft_px: int | None = None,
        separation_px: int | None = None,
        modulation_lambda_over_d: float = 0.0,
        n_modulation_points: int | None = None,
        binning: int = 1,
        obstruction: float = 0.0,
        half_pixel_centring: bool = True,
        chunk_elements: int = 2**20,
    ):
        self.n_pupil = n_pupil
        self.binning = binning
        n = n_pupil * binning
        self.separation_px = separation_px if separation_px is not None else n_pupil
        m = (fft_px or 4 * n_pupil) * binning
        if m % 2 or self.separation_px % 2:
            raise ValueError(f"fft_px and separation_px must be even, got {m // binning}, {self.separation_px}")
        if m < 2 * n:
            raise ValueError(f"fft_px must be at least 2 × pupil ({2 * n_pupil}), got {m // binning}")
        self.fft_px = m
        self.modulation_lambda_over_d = float(modulation_lambda_over_d)
        self.pupil = circular_pupil(n, obstruction)
        self.frame_px = self.separation_px + n_pupil
        self._n, self._chunk_elements = n, chunk_elements

        amplitude = self.pupil / np.sqrt(self.pupil.sum())
        idx = np.arange(m)
        lo = m // 2 - n // 2
        self._lo = lo
        # Half-pixel phasor: shifts the spectrum by +1/2 px in u and v.
        shift = 0.5 if half_pixel_centring else 0.0
        half = np.exp(2j * np.pi * shift * (idx[lo : lo + n, None] + idx[None, lo : lo + n]) / m)
        k = self.modulation_points = modulation_points(self.modulation_lambda_over_d, n_modulation_points)
        yy, xx = np.meshgrid(idx[lo : lo + n], idx[lo : lo + n], indexing="ij")
        radius_px = self.modulation_lambda_over_d * m / n  # focal px
        angles = 2 * np.pi * np.arange(k) / k
        tilts = np.exp(
            2j * np.pi * radius_px * (np.cos(angles)[:, None, None] * xx + np.sin(angles)[:, None, None] * yy) / m
        )
        self._pupil_field = (amplitude * half * (tilts if k > 1 else 1.0)).astype(np.complex64).reshape(k, n, n)

        # Focal coordinate of each FFT sample measured from the apex (where the phasor put the
        # PSF centre), taken on the M consecutive samples centred on the apex, so the periodic
        # focal field is a square stop symmetric about the apex: u in {-(M-1)/2 … (M-1)/2} with
        # centring, {-M/2 … M/2-1} without (there |−M/2| = M/2 makes it symmetric too).
        u = (idx - shift + m / 2) % m - m / 2
        s = (self.separation_px * binning) / 2
        a = np.exp(2j * np.pi * s * np.abs(u) / m)  # the mask is outer(a, a): separable
        c = m // 2
        half_frame = self.frame_px * binning // 2
        self._crop = (slice(c - half_frame, c + half_frame),) * 2
        # T_c = rows (detector crop) × columns (pupil) of IFFT·diag(a)·FFT on the padded axis.
        columns = np.zeros((m, n))
        columns[lo + np.arange(n), np.arange(n)] = 1.0
        t = np.fft.ifft(a[:, None] * np.fft.fft(columns, axis=0), axis=0)[self._crop[0]]
        self._propagator = {np.complex64: t.astype(np.complex64), np.complex128: t}
        self._torch_cache: dict = {}

    # -- geometry -------------------------------------------------------------------------
    @property
    def frame_shape(self) -> tuple[int, int]:
        return (self.frame_px, self.frame_px)

    def subpupil_centres(self) -> np.ndarray:
        """(4, 2) sub-pupil centres (y, x) on the detector frame, px (pixel-centre coordinates)."""
        c = self.frame_px / 2 - 0.5
        h = self.separation_px / 2
        return np.array([[c - h, c - h], [c - h, c + h], [c + h, c - h], [c + h, c + h]])

    def subpupil_slices(self) -> list[tuple[slice, slice]]:
        """(rows, cols) slices of the four N × N sub-pupil images in the frame, same order as centres."""
        n, sep = self.n_pupil, self.separation_px
        return [(slice(r, r + n), slice(q, q + n)) for r in (0, sep) for q in (0, sep)]

    def subpupil_mask(self) -> np.ndarray:
        """Boolean (F, F): union of the four geometric sub-pupil discs."""
        mask = np.zeros(self.frame_shape, bool)
        disc = circular_pupil(self.n_pupil)
        for rows, cols in self.subpupil_slices():
            mask[rows, cols] |= disc
        return mask

    # -- forward model --------------------------------------------------------------------
    def forward(self, phase):
        """Detector intensity for phase (..., N, N) rad; numpy → numpy, torch → torch."""
        if type(phase).__module__.startswith("torch"):
            import torch

            return self._forward_torch(torch.polar(torch.ones_like(phase), phase))
        return self._forward_numpy(np.exp(1j * np.asarray(phase, np.float32)))

    def forward_field(self, field):
        """Detector intensity for a complex field (..., N, N) on the pupil (amplitude ≤ 1,
        e.g. an SLM field area-averaged onto the model grid); numpy or torch."""
        if type(field).__module__.startswith("torch"):
            return self._forward_torch(field)
        return self._forward_numpy(np.asarray(field, np.complex64))

    def _bin(self, frames, xp_sum):
        b = self.binning
        if b == 1:
            return frames
        f = self.frame_px
        return xp_sum(frames.reshape((*frames.shape[:-2], f, b, f, b)))

    def _chunk_size(self) -> int:
        """Frames per chunk: the largest intermediate (K·F·F complex per frame) stays near
        ``chunk_elements`` (2**20: 8 MB in complex64, cache-sized; larger is slower)."""
        k, f = self.modulation_points, self._propagator[np.complex64].shape[0]
        return max(1, self._chunk_elements // (k * f * max(f, self._n)))

    def _forward_numpy(self, field: np.ndarray) -> np.ndarray:
        batch_shape = field.shape[:-2]
        flat = field.reshape((-1, *field.shape[-2:]))
        k, n = self.modulation_points, self._n
        t = self._propagator[np.complex64]  # numpy path: complex64 throughout (see forward)
        f = t.shape[0]
        step = self._chunk_size()
        out = np.empty((flat.shape[0], f, f), np.float32)
        pupil_field = self._pupil_field.transpose(1, 0, 2)[:, None]  # (N, 1, K, N)
        for start in range(0, flat.shape[0], step):
            chunk = flat[start : start + step]
            b = len(chunk)
            # Fields laid out (row, item, point, col) so that both products are single GEMMs
            # (numpy's stacked matmul does not use BLAS well for these shapes).
            fields = chunk.transpose(1, 0, 2)[:, :, None, :] * pupil_field  # (N, B, K, N)
            cols = (t @ fields.reshape(n, -1)).reshape(f * b * k, n)  # T_c·E, rows (F, B, K)
            det = cols @ t.T  # T_c·E·T_cᵀ, (F·B·K, F)
            intensity = (det.real**2 + det.imag**2).reshape(f, b, k, f).mean(axis=2)
            out[start : start + b] = intensity.transpose(1, 0, 2)
        out = self._bin(out, lambda a: a.sum(axis=(-3, -1)))
        return out.reshape(batch_shape + out.shape[-2:])

    def _torch_constants(self, device, dtype):
        import torch

        key = (str(device), dtype)
        if key not in self._torch_cache:
            double = dtype == torch.float64
            cdtype = torch.complex128 if double else torch.complex64
            t = self._propagator[np.complex128 if double else np.complex64]
            self._torch_cache[key] = (
                torch.as_tensor(self._pupil_field, device=device).to(cdtype),
                torch.as_tensor(t, device=device).to(cdtype),
            )
        return self._torch_cache[key]

    def _forward_torch(self, field):
        import torch

        real_dtype = torch.float64 if field.dtype == torch.complex128 else torch.float32
        field0, t = self._torch_constants(field.device, real_dtype)
        batch_shape = field.shape[:-2]
        flat = field.reshape((-1, *tuple(field.shape[-2:])))
        k, n, f = self.modulation_points, self._n, t.shape[0]
        step = self._chunk_size()
        frames = []
        for start in range(0, flat.shape[0], step):
            chunk = flat[start : start + step]
            fields = (chunk[:, None] * field0).reshape(-1, n, n)
            det = torch.matmul(t, torch.matmul(fields, t.T))  # T_c·E·T_cᵀ
            intensity = (det.real**2 + det.imag**2).reshape(len(chunk), k, f, f)
            frames.append(intensity.mean(dim=1))
        out = torch.cat(frames)
        out = self._bin(out, lambda a: a.sum(dim=(-3, -1)))
        return out.reshape(tuple(batch_shape) + tuple(out.shape[-2:]))
