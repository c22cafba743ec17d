"""On-the-fly training data: turbulent phases → PyWFS frames as the loop sees them, with labels.

One sample: a von Kármán screen on the 128 px command grid (the grid the loop's modal basis
lives on) at r0 drawn uniformly in the stage's range; its label is the projection on the
loop's 209-mode basis (rad rms at the WFS wavelength, the linear reconstructor's units and
sign). The frame goes through what the bench does to light: the command grid's bilinear
upsampling to SLM pixels (``slm_oversampling`` per model pixel), SLM quantisation (the phase
wrapped to [0, 2π) in ``slm_levels`` steps), the aperture stop cut at that resolution,
complex area-averaging onto the model pupil (as ``drivers.sim.light_path`` does from the SLM
pixels), the same ``PyramidWFS`` as the twin, optional photon noise at a sampled SNR, and the
camera → model resampling modelled as a small random misregistration (bilinear resampling of
the model frame: shift, rotation, magnification within the registration's tolerance). The
network input is ``optics.signals.network_frame`` of that frame, the function the loop and
replay use, zero-padded to the network's input size.

Every batch is a pure function of (seed, stage, step, rank): training resumes exactly and two
processes draw disjoint data without sharing state. Everything runs in torch on the device
of the model, so a GPU never waits on a CPU data loader.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from benchctl.networks.optics_spec import OpticsSpec
from benchctl.optics.presets import get_preset
from benchctl.optics.pupil import circular_pupil
from benchctl.optics.pywfs import PyramidWFS
from benchctl.optics.screen_batch import ScreenBatch, without_piston
from benchctl.optics.signals import network_frame
from benchctl.optics.zernike import zernike_basis


@dataclass(frozen=True)
class SampleRange:
    """Draw ranges of one stage: r0 at 550 nm uniform in [r0_min_m, r0_max_m] (the paper's
    r0 = 1–20 cm gives D/r0 7.5–150 at D = 1.5 m); SNR uniform in [snr_min, snr_max] or no noise."""

    r0_min_m: float = 0.01
    r0_max_m: float = 0.20
    snr_min: float | None = None
    snr_max: float | None = None
    misregistration: bool = True


def batch_seed(seed: int, stage: int, step: int, rank: int) -> int:
    digest = hashlib.sha256(f"{seed}/{stage}/{step}/{rank}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & (2**63 - 1)


class WFSDataGenerator:
    """Batches (network input (B, 1, P, P), labels (B, n_modes) rad) for ``input_px`` P."""

    def __init__(
        self,
        spec: OpticsSpec,
        input_px: int,
        device="cpu",
        max_shift_px: float = 0.1,
        max_rotation_deg: float = 0.1,
        max_magnification: float = 0.002,
    ):
        import torch

        self.spec, self.device = spec, torch.device(device)
        preset = get_preset(spec.preset)
        self.n_modes = preset.n_modes
        self.wfs = PyramidWFS(preset.subpupil_px, preset.fft_px, preset.separation_px, spec.modulation_lambda_over_d)
        self.frame_px = self.wfs.frame_px
        if input_px < self.frame_px or (input_px - self.frame_px) % 2:
            raise ValueError(f"network input {input_px} px must be the {self.frame_px} px frame plus an even margin")
        self.input_px = input_px
        self.max_shift_px, self.max_rotation_deg, self.max_magnification = (
            max_shift_px,
            max_rotation_deg,
            max_magnification,
        )
        g = spec.grid_px
        self.basis = zernike_basis(g, j_max=self.n_modes + 1)
        self._pupil_index = torch.as_tensor(np.flatnonzero(self.basis.pupil.ravel()), device=self.device)
        self._projector = torch.as_tensor(
            self.basis.matrix / self.basis.n_valid, dtype=torch.float32, device=self.device
        )  # (n_valid, modes)
        self._modes = torch.as_tensor(self.basis.matrix.T, dtype=torch.float32, device=self.device)  # (modes, n_valid)
        self.fine_px = spec.slm_oversampling * preset.subpupil_px
        level_phase = torch.arange(spec.slm_levels, dtype=torch.float64) * (2 * math.pi / spec.slm_levels)
        self._level_field = torch.polar(torch.ones_like(level_phase), level_phase).to(torch.complex64).to(self.device)
        self._stop = torch.as_tensor(circular_pupil(self.fine_px), dtype=torch.float32, device=self.device)
        self._area = torch.as_tensor(
            _area_matrix(self.fine_px, preset.subpupil_px), dtype=torch.complex64, device=self.device
        )
        roundtrip = camera_roundtrip_matrix(
            preset.frame_px, preset.subpupil_px, spec.camera_subpupil_px, spec.camera_roi_px
        ).tocoo()
        self._roundtrip = torch.sparse_coo_tensor(
            np.vstack([roundtrip.row, roundtrip.col]),
            roundtrip.data,
            roundtrip.shape,
            dtype=torch.float32,
            device=self.device,
            check_invariants=False,
        ).coalesce()
        self.screens = ScreenBatch(g, spec.diameter_m / g, spec.L0_m, device=self.device)
        self.reference = self.frames_of_phase(torch.zeros((1, g, g), device=self.device), misregister=False)[0]

    # -- physics ---------------------------------------------------------------------------
    def phases(self, r0_550_m, generator):
        """Screens (B, g, g) rad at the WFS wavelength for r0 (B,) at 550 nm, and their labels (B, n_modes)."""
        import torch

        r0 = (
            torch.as_tensor(r0_550_m, dtype=torch.float32, device=self.device)
            * (self.spec.wavelength_m / 550e-9) ** 1.2
        )
        phase = self.screens.draw(r0, generator)
        return phase, self.project(phase)

    def flow(self, r0_550_m, speeds_m_s, rate_hz: float, generator, moving_fraction: float = 1.0) -> dict:
        """Frozen-flow turbulence for B loops (r0 (B,) at 550 nm): one layer per wind speed
        (m/s; one or two, of equal Cn²: the real and imaginary parts of one complex screen),
        each moving toward a direction drawn uniformly on the circle, sampled at ``rate_hz``;
        a loop moves with probability ``moving_fraction``, the others are frozen (no travel).
        Tensors a pool can keep: 'spectrum' (B, n, n, 2) and 'subharmonics' (B, k, 2) (real views
        of ``ScreenBatch.spectra``), 'scale' (B,) (r0 at the WFS wavelength)^(−5/6) · (1/L)^½ for
        L layers, 'step_px' (B, L, 2) the layers' travel per frame in pixels (x, y)."""
        import torch

        if not 1 <= len(speeds_m_s) <= 2:
            raise ValueError(f"a pool loop's flow has one or two layers, got {len(speeds_m_s)} wind speeds")
        r0 = (
            torch.as_tensor(r0_550_m, dtype=torch.float32, device=self.device)
            * (self.spec.wavelength_m / 550e-9) ** 1.2
        )
        spectrum, coeffs = self.screens.spectra(r0.shape[0], generator)
        theta = 2 * math.pi * torch.rand((r0.shape[0], len(speeds_m_s)), generator=generator, device=self.device)
        pixel_m = self.spec.diameter_m / self.spec.grid_px
        speed_px = torch.as_tensor(speeds_m_s, dtype=torch.float32, device=self.device) / (rate_hz * pixel_m)
        moving = torch.rand(r0.shape[0], generator=generator, device=self.device) < moving_fraction
        speed_px = speed_px[None, :] * moving[:, None]
        return {
            "spectrum": torch.view_as_real(spectrum),
            "subharmonics": torch.view_as_real(coeffs),
            "scale": r0 ** (-5 / 6) / math.sqrt(len(speeds_m_s)),
            "step_px": speed_px[:, :, None] * torch.stack([torch.cos(theta), torch.sin(theta)], dim=-1),
        }

    def flow_phases(self, flow: dict, frame):
        """Screens (B, g, g) rad at the WFS wavelength of ``flow`` loops at frame ``frame`` (B,)
        of each, and their labels (B, n_modes)."""
        import torch

        spectrum, coeffs = torch.view_as_complex(flow["spectrum"]), torch.view_as_complex(flow["subharmonics"])
        t = frame.to(torch.float32)[:, None]
        step = flow["step_px"]
        phase = self.screens.moved(spectrum, coeffs, t * step[:, 0]).real
        if step.shape[1] == 2:
            phase = phase + self.screens.moved(spectrum, coeffs, t * step[:, 1]).imag
        phase = without_piston(phase) * flow["scale"][:, None, None]
        return phase, self.project(phase)

    def project(self, phase):
        """Modal coefficients (B, n_modes) rad rms of command-grid phases (B, g, g)."""
        return phase.reshape(phase.shape[0], -1)[:, self._pupil_index] @ self._projector

    def modal_phase(self, coeffs):
        """Command-grid phases (B, g, g) of modal coefficients (B, n_modes), zero outside the pupil."""
        import torch

        g = self.spec.grid_px
        out = torch.zeros((coeffs.shape[0], g * g), dtype=torch.float32, device=self.device)
        out[:, self._pupil_index] = coeffs @ self._modes
        return out.reshape(-1, g, g)

    def frames_of_phase(self, phase, generator=None, misregister: bool = True):
        """Model-grid WFS frames (B, F, F) (unit input flux) of command-grid phases (B, g, g) rad."""
        import torch
        from torch.nn import functional as F

        fine = F.interpolate(phase[:, None], size=(self.fine_px,) * 2, mode="bilinear", align_corners=False)[:, 0]
        # exp(i·level·2π/L) is 2π-periodic in the level, so wrapping and quantising is one
        # rounding and a table look-up of the L level fields.
        levels = (
            torch.round(fine.mul_(self.spec.slm_levels / (2 * math.pi)))
            .to(torch.int64)
            .remainder_(self.spec.slm_levels)
        )
        field = self._level_field[levels] * self._stop
        model_field = self._area @ field @ self._area.T
        frames = self.wfs.forward_field(model_field)
        if misregister and generator is not None and self.max_shift_px > 0:
            frames = self._misregister(frames, generator)
        b, f = frames.shape[0], frames.shape[-1]
        return torch.sparse.mm(self._roundtrip, frames.reshape(b, f * f).T).T.reshape(b, f, f)

    def _misregister(self, frames, generator):
        import torch
        from torch.nn import functional as F

        b, f = frames.shape[0], frames.shape[-1]
        u = torch.rand((b, 4), generator=generator, device=self.device) * 2 - 1
        theta = torch.deg2rad(u[:, 0] * self.max_rotation_deg)
        scale = 1 + u[:, 1] * self.max_magnification
        shift = u[:, 2:] * self.max_shift_px * 2 / f  # normalised coordinates span 2 over f px
        cos, sin = torch.cos(theta) * scale, torch.sin(theta) * scale
        affine = torch.stack([torch.stack([cos, -sin, shift[:, 0]], 1), torch.stack([sin, cos, shift[:, 1]], 1)], 1)
        grid = F.affine_grid(affine, (b, 1, f, f), align_corners=False)
        return F.grid_sample(frames[:, None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[:, 0]

    def add_photon_noise(self, frames, snr, generator):
        return add_photon_noise(frames, snr, generator)

    def with_noise(self, frames, ranges: SampleRange, generator):
        """``frames`` (B, F, F) with photon noise at an SNR drawn uniformly in the ranges' (unchanged
        where the ranges have none)."""
        import torch

        if ranges.snr_min is None:
            return frames
        v = torch.rand(frames.shape[0], generator=generator, device=self.device)
        return self.add_photon_noise(frames, ranges.snr_min + (ranges.snr_max - ranges.snr_min) * v, generator)

    def network_input(self, frames):
        """(B, 1, P, P) network input of model frames (B, F, F): ``network_frame`` zero-padded."""
        from torch.nn import functional as F

        pad = (self.input_px - self.frame_px) // 2
        return F.pad(network_frame(frames, self.reference), (pad, pad, pad, pad))[:, None]

    # -- batches ---------------------------------------------------------------------------
    def batch(self, size: int, ranges: SampleRange, seed: int, stage: int = 0, step: int = 0, rank: int = 0):
        """(inputs (B, 1, P, P), labels (B, n_modes), r0 (B,) m at 550 nm), deterministic in its arguments."""
        import torch

        generator = torch.Generator(device=self.device).manual_seed(batch_seed(seed, stage, step, rank))
        u = torch.rand(size, generator=generator, device=self.device)
        r0 = ranges.r0_min_m + (ranges.r0_max_m - ranges.r0_min_m) * u
        phase, labels = self.phases(r0, generator)
        frames = self.frames_of_phase(phase, generator if ranges.misregistration else None)
        return self.network_input(self.with_noise(frames, ranges, generator)), labels, r0

    def residual_batch(self, phase, labels, estimate, generator, ranges: SampleRange, scale=None):
        """Closed-loop retraining sample: the residual phase − modal_phase(estimate) through the
        PyWFS again; labels − estimate are its modes (the paper's closed-loop retraining).
        ``scale`` (B,): the in-band error kept is scale·(labels − estimate), on the residual's
        high orders (the part no 209-mode correction removes) — a loop further converged;
        scale 1 is the paper's sample."""
        error = labels - estimate
        if scale is not None:
            error = error * scale[:, None]
        residual = phase - self.modal_phase(labels - error)
        frames = self.frames_of_phase(residual, generator if ranges.misregistration else None)
        return self.network_input(self.with_noise(frames, ranges, generator)), error


def add_photon_noise(frames, snr, generator):
    """Frames (B, F, F) with Poisson noise at the paper's SNR per frame, σ(I)/σ(I − I_noisy) =
    ``snr`` (B,), over the whole frame (``optics.noise.flux_scale_for_snr`` without read noise:
    k = SNR²·μ/σ² photons per unit of the frame); the result is in the frame's units."""
    import torch

    mean = frames.mean(dim=(-2, -1), keepdim=True)
    var = frames.var(dim=(-2, -1), keepdim=True, unbiased=False)
    k = torch.as_tensor(snr, dtype=torch.float32, device=frames.device).reshape(-1, 1, 1) ** 2 * mean / var
    return torch.poisson(frames * k, generator=generator) / k


def camera_roundtrip_matrix(frame_px: int, subpupil_px: int, camera_subpupil_px: float, roi_px: int):
    """(F², F²) sparse operator: a model frame placed on the WFS camera (bilinear, scale
    camera/model sub-pupil px, centred, as ``drivers.sim`` places it) and resampled back onto
    the model grid by the loop's ``calib.registration.CameraToModel`` at the nominal registration:
    the blur the real sampling chain adds, which the network must be trained through."""
    from scipy import sparse

    from benchctl.optics.resample import invert, similarity_transform
    from calib.registration import CameraToModel, Registration

    scale = camera_subpupil_px / subpupil_px
    c_model, c_cam = (frame_px - 1) / 2, (roi_px - 1) / 2
    to_camera = similarity_transform(scale, 0.0, (c_model, c_model), (c_cam, c_cam))
    # Bilinear placement: each camera pixel samples the model frame at the inverse-mapped point.
    cy, cx = np.mgrid[0:roi_px, 0:roi_px]
    back = invert(to_camera)
    x = back[0, 0] * cx + back[0, 1] * cy + back[0, 2]
    y = back[1, 0] * cx + back[1, 1] * cy + back[1, 2]
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    rows, cols, vals = [], [], []
    for dy, dx, w in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        xi, yi = x0 + dx, y0 + dy
        ok = (xi >= 0) & (xi < frame_px) & (yi >= 0) & (yi < frame_px)
        rows.append((cy * roi_px + cx)[ok])
        cols.append((yi * frame_px + xi)[ok])
        vals.append(w[ok])
    placement = sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(roi_px * roi_px, frame_px * frame_px),
    )
    nominal = Registration(
        centre_xy=(c_cam, c_cam),
        scale=scale,
        rotation_deg=0.0,
        subpupil_centres_xy=(),
        radius_px=camera_subpupil_px / 2,
        frame_px=frame_px,
        residual_rms=0.0,
    )
    back_to_model = CameraToModel(nominal, (roi_px, roi_px)).matrix
    return (back_to_model @ placement).tocsr()


def _area_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) area-averaging weights: output pixel i is the mean of input [i·s, (i+1)·s), s = n_in/n_out
    (what cv2's INTER_AREA does when shrinking; separable, so a 2-D resize is A·X·Aᵀ)."""
    s = n_in / n_out
    a = np.zeros((n_out, n_in))
    for i in range(n_out):
        lo, hi = i * s, (i + 1) * s
        for j in range(int(np.floor(lo)), int(np.ceil(hi))):
            a[i, j] = min(hi, j + 1) - max(lo, j)
    return a / s
