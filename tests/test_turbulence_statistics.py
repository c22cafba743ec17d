"""Statistics of the turbulence sequences the loop runs on (benchctl.turbulence), against
von Kármán theory: structure function along and across the wind, total and tip/tilt variance,
Noll Zernike variances, and the temporal structure function at 1, 5 and 15 frames — for
sequences as long as the CLI's default (1000 frames) and ten times longer, wind on every layer.

Ensembles: independent sequences (one seed each); each sequence contributes the mean of its
samples, so the standard error σ below is the scatter between sequences over √n, which counts
the correlation between one sequence's samples (they share the largest scales) correctly.
Tolerances are k·σ plus a stated systematic allowance, with σ measured by the test itself.

Theory, computed independently of the generator:
- D(r) = 0.17253 (L0/r0)^(5/3) [1 − 2^(1/6)/Γ(5/6) x^(5/6) K_{5/6}(x)], the same for one layer
  or several (the layers' Cn² add up to r0); the screens are point samples of the von Kármán
  covariance, so at whole output pixels there is no band-limit bias. Allowance 3 %: the bicubic
  resampling of the screen onto the output grid at sub-pixel offsets smooths the field a little
  (the PSD at half Nyquist is kept to 4 %, test_optics_phasescreen), which lowers D at 2-3 px by
  about 1 % (measured 0.998 ± 0.022, 64 px grid), nothing measurable at larger r.
- Zernike variances: Noll's filters integrated over the von Kármán PSD for L0/D = 25/1.5
  (tests/_turbulence_theory.py, which reproduces Noll 1976 for L0 → ∞). Allowance 5 %: the
  basis is orthonormalised on a 64-128 px pixel pupil, the theory is for the continuous disc
  (discretisation moves the low-order variances by ~1 %), and the PSD constant 0.023 is 0.5 %
  off the exact 0.02289.
- Temporal structure function: frozen flow is a translation of each layer, so
  D_τ = <(φ(t + τ) − φ(t))²> over the pupil is Σ_layers D(v_l τ / rate; r0_l), exactly.
  Allowance 3 % (the same resampling as for D(r)).
"""

from __future__ import annotations

import tracemalloc
from dataclasses import dataclass

import numpy as np
import pytest
from _turbulence_theory import noll_residuals, zernike_variances

from benchctl.optics.phasescreen import von_karman_structure_function
from benchctl.optics.zernike import zernike_basis
from benchctl.turbulence import TurbulenceSequence, TurbulenceSpec

DIAMETER_M, R0_M, L0_M, RATE_HZ = 1.5, 0.1, 25.0, 250.0  # D/r0 = 15 at 550 nm (paper's middle case)
SEPARATIONS_M = np.array([0.0375, 0.30, 1.2])
TAUS = (1, 5, 15)
J_MAX = 21
PAPER_WIND = ((5.0, 0.0), (10.0, 90.0))  # (m/s, deg): the sim default, one layer each
SAMPLE_STEP = 50  # frames between samples: 2 m of travel at 10 m/s, > D
D_ALLOWANCE, Z_ALLOWANCE, TAU_ALLOWANCE = 0.03, 0.05, 0.03
K_SIGMA = 3.5  # per quantity; with ~30 quantities per ensemble, 3σ would fail by chance ~8 % of seeds


@dataclass
class Ensemble:
    mean: dict[str, np.ndarray]
    err: dict[str, np.ndarray]
    n: int


def _separation_px(n_px: int) -> np.ndarray:
    return np.maximum(1, np.round(SEPARATIONS_M / (DIAMETER_M / n_px))).astype(int)


def _structure(p: np.ndarray, seps: np.ndarray) -> dict[str, np.ndarray]:
    """D along x, along y, along (1, 1) and along (1, −1) at each separation (px, over the square)."""
    x = [((p[:, s:] - p[:, :-s]) ** 2).mean() for s in seps]
    y = [((p[s:] - p[:-s]) ** 2).mean() for s in seps]
    d = [((p[s:, s:] - p[:-s, :-s]) ** 2).mean() for s in seps]
    a = [((p[s:, :-s] - p[:-s, s:]) ** 2).mean() for s in seps]
    return {"Dx": np.array(x), "Dy": np.array(y), "Dd": np.array(d), "Da": np.array(a)}


def _ensemble(wind: tuple[tuple[float, float], ...], frames: int, n_seq: int, n_px: int, seed0: int) -> Ensemble:
    """Statistics over ``n_seq`` sequences of ``frames`` frames, sampled every SAMPLE_STEP frames
    over the sequence's last 1000 frames (all of it for the default length)."""
    basis = zernike_basis(n_px, J_MAX, 2)
    pupil = basis.pupil
    seps = _separation_px(n_px)
    per_seq: dict[str, list] = {}
    for i in range(n_seq):
        spec = TurbulenceSpec(
            R0_M,
            550e-9,
            DIAMETER_M,
            tuple(v for v, _ in wind),
            tuple(d for _, d in wind),
            L0_M,
            RATE_HZ,
            frames,
            seed0 + i,
            screen_px_across=n_px,
        )
        seq = TurbulenceSequence(spec)
        samples: dict[str, list] = {}
        for k in range(max(0, frames - 1000), frames - max(TAUS), SAMPLE_STEP):
            p = seq.phase(k, n_px).astype(np.float64)
            later = [seq.phase(k + tau, n_px).astype(np.float64) for tau in TAUS]
            values = _structure(p, seps)
            values["zernike"] = basis.project(p[None])[0] ** 2
            values["total"] = np.array([p[pupil].var()])
            values["temporal"] = np.array([((q - p)[pupil] ** 2).mean() for q in later])
            for key, value in values.items():
                samples.setdefault(key, []).append(value)
        for key, value in samples.items():
            per_seq.setdefault(key, []).append(np.mean(value, axis=0))
    arrays = {key: np.array(value) for key, value in per_seq.items()}
    return Ensemble(
        {k: v.mean(axis=0) for k, v in arrays.items()},
        {k: v.std(axis=0, ddof=1) / np.sqrt(n_seq) for k, v in arrays.items()},
        n_seq,
    )


def _within(name: str, measured: np.ndarray, err: np.ndarray, theory: np.ndarray, allowance: float) -> None:
    ratio, sigma = measured / theory, err / theory
    bad = np.abs(ratio - 1) > allowance + K_SIGMA * sigma
    assert not bad.any(), f"{name}: measured/theory {np.round(ratio, 3)} ± {np.round(sigma, 3)}"


def _theory_structure(n_px: int, diagonal: bool = False) -> np.ndarray:
    r = _separation_px(n_px) * DIAMETER_M / n_px * (np.sqrt(2) if diagonal else 1.0)
    return von_karman_structure_function(r, R0_M, L0_M)


def _check_structure(e: Ensemble, n_px: int, along: str, across: str, diagonal: bool) -> None:
    theory = _theory_structure(n_px, diagonal)
    _within(f"D along the wind ({along})", e.mean[along], e.err[along], theory, D_ALLOWANCE)
    _within(f"D across the wind ({across})", e.mean[across], e.err[across], theory, D_ALLOWANCE)
    # The direct anisotropy figure: along/across, each sequence's own ratio would share its
    # large scales; the ensemble ratio's error is taken as the two errors in quadrature.
    ratio = e.mean[along] / e.mean[across]
    sigma = ratio * np.hypot(e.err[along] / e.mean[along], e.err[across] / e.mean[across])
    assert np.all(np.abs(ratio - 1) < 2 * D_ALLOWANCE + K_SIGMA * sigma), (ratio, sigma)


def _check_modal_and_temporal(e: Ensemble, wind, n_px: int) -> None:
    d_over_r0, L0_over_d = DIAMETER_M / R0_M, L0_M / DIAMETER_M
    zernike = zernike_variances(J_MAX, d_over_r0, L0_over_d)
    _within("Zernike variances j = 2..21", e.mean["zernike"], e.err["zernike"], zernike, Z_ALLOWANCE)
    # Joint check: the 20 modes' normalised deviations (allowance removed as the worst case)
    # must look like 20 unit normals, χ² below its 0.1 % point (45.3).
    excess = np.maximum(np.abs(e.mean["zernike"] - zernike) - Z_ALLOWANCE * zernike, 0) / e.err["zernike"]
    assert (excess**2).sum() < 45.3, excess
    tip_tilt = zernike[0] + zernike[1]
    measured = e.mean["zernike"][0] + e.mean["zernike"][1]
    _within(
        "tip/tilt variance",
        np.array([measured]),
        np.array([np.hypot(*e.err["zernike"][:2])]),
        np.array([tip_tilt]),
        Z_ALLOWANCE,
    )
    total = noll_residuals(1, L0_over_d)[0] * d_over_r0 ** (5 / 3)  # piston removed
    _within("total variance (piston removed)", e.mean["total"], e.err["total"], np.array([total]), Z_ALLOWANCE)
    weight = 1.0 / len(wind)
    temporal = np.array(
        [
            sum(von_karman_structure_function(v * tau / RATE_HZ, R0_M * weight ** (-3 / 5), L0_M) for v, _ in wind)
            for tau in TAUS
        ]
    )
    _within(
        "temporal structure function at 1, 5, 15 frames", e.mean["temporal"], e.err["temporal"], temporal, TAU_ALLOWANCE
    )


# -- the default suite: 64 px screens, the CLI's default length ------------------------------
# Ensemble sizes (σ measured, 64 px; 20 samples per sequence, 50 frames apart): 80 sequences of
# one layer give σ ≈ 0.8 % on D at 4 cm, 2 % at 0.3 m, 3-4 % at 1.2 m; 100 sequences of the
# paper's wind ≈ 3 % per Zernike variance, 2.5 % on the tip/tilt, 2 % on the total variance,
# 0.5-2 % on the temporal structure function. Measured against theory (seeds as below): one
# layer D along 0.995 / 0.994 / 0.988, across 0.995 / 1.000 / 0.993; paper wind tip/tilt 0.97,
# total 0.97, temporal 0.983 / 1.009 / 1.009 (one frame is 1.7 px at 10 m/s: the resampling
# smooths it, inside the 3 % allowance). The landed strip method these tests exist for was far
# outside: D along the wind 1.14-1.65× theory and across 0.53-0.90×, tip/tilt +36 %, total
# +27 %, temporal +24 % at one frame. Cost ≈ 65 ms of CPU per 1000-frame sequence.

N_PX_FAST = 64


@pytest.fixture(scope="module")
def paper_wind_default_length() -> Ensemble:
    return _ensemble(PAPER_WIND, 1000, 100, N_PX_FAST, seed0=1000)


def test_one_layer_is_isotropic_along_and_across_its_wind():
    e = _ensemble(((10.0, 0.0),), 1000, 80, N_PX_FAST, seed0=2000)
    _check_structure(e, N_PX_FAST, along="Dx", across="Dy", diagonal=False)


def test_paper_wind_structure_function(paper_wind_default_length):
    # Two layers, one along x and one along y: both axes hold the full D(r).
    _check_structure(paper_wind_default_length, N_PX_FAST, along="Dx", across="Dy", diagonal=False)


def test_paper_wind_zernike_total_and_temporal(paper_wind_default_length):
    _check_modal_and_temporal(paper_wind_default_length, PAPER_WIND, N_PX_FAST)


def test_memory_does_not_grow_with_the_sequence_length():
    # Peak traced allocation while running 1000 and 10 000 frames of the paper's wind (10 m/s
    # brings 3.4 screen rows per frame: 34 000 rows in the long run). The screens keep a fixed
    # depth of rows, so the peaks match (allowance 20 % for allocator noise); a screen that
    # kept its rows would hold 10× more in the long run.
    def peak(frames: int) -> int:
        seq = TurbulenceSequence(
            TurbulenceSpec(
                R0_M, 550e-9, DIAMETER_M, (5.0, 10.0), (0.0, 90.0), frames=frames, seed=5, screen_px_across=N_PX_FAST
            )
        )
        seq.phase(0, N_PX_FAST)  # matrices made and cached before tracing
        tracemalloc.start()
        for k in range(0, frames, 10):
            seq.phase(k, N_PX_FAST)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    short, long = peak(1000), peak(10_000)
    assert long < 1.2 * short, (short, long)


def test_sequences_are_deterministic_and_random_access():
    spec = TurbulenceSpec(
        R0_M, 550e-9, DIAMETER_M, (5.0, 10.0), (0.0, 90.0), frames=2000, seed=7, screen_px_across=N_PX_FAST
    )
    forward = TurbulenceSequence(spec)
    frames = [0, 1, 700, 1500]
    seen = {k: forward.phase(k, N_PX_FAST) for k in frames}
    # Going back past what the screens keep (1500 frames at 10 m/s is 60 m) makes the rows again
    # from the seed: the same phase, to the bit.
    for k in (0, 700, 1500, 1):
        assert np.array_equal(forward.phase(k, N_PX_FAST), seen[k]), k
    fresh = TurbulenceSequence(spec)
    assert np.array_equal(fresh.phase(1500, N_PX_FAST), seen[1500])  # random access from the start
    other = TurbulenceSequence(
        TurbulenceSpec(R0_M, 550e-9, DIAMETER_M, (5.0, 10.0), (0.0, 90.0), seed=8, screen_px_across=N_PX_FAST)
    )
    assert not np.allclose(other.phase(0, N_PX_FAST), seen[0])
    with pytest.raises(ValueError):
        forward.phase(-1, N_PX_FAST)


# -- slow: an oblique wind, larger ensembles, ten times the default length, 128 px screens -----


@pytest.mark.slow
def test_an_oblique_wind_is_isotropic_too():
    # 45°: along the wind is the (1, 1) diagonal, across it (1, −1); every output pixel is
    # interpolated from the rotated screen.
    e = _ensemble(((10.0, 45.0),), 1000, 120, N_PX_FAST, seed0=3000)
    _check_structure(e, N_PX_FAST, along="Dd", across="Da", diagonal=True)


@pytest.mark.slow
def test_default_length_large_ensemble():
    # 400 sequences: σ ≈ 1.2 % on the tip/tilt, 1.5 % per Zernike variance, < 1 % on D.
    e = _ensemble(PAPER_WIND, 1000, 400, N_PX_FAST, seed0=7000)
    _check_structure(e, N_PX_FAST, along="Dx", across="Dy", diagonal=False)
    _check_modal_and_temporal(e, PAPER_WIND, N_PX_FAST)
    e = _ensemble(((10.0, 0.0),), 1000, 300, N_PX_FAST, seed0=8000)
    _check_structure(e, N_PX_FAST, along="Dx", across="Dy", diagonal=False)


# Ten times the default length: sampled over frames 9000-9999 of 10 000-frame sequences (the
# layer at 10 m/s has travelled 400 m, 17 000 screen rows past its start at 64 px). ≈ 0.35 s of
# CPU per sequence; on a loaded 2-core machine several times that, hence the longer timeout.


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_ten_times_the_default_length_keeps_the_statistics():
    e = _ensemble(PAPER_WIND, 10_000, 120, N_PX_FAST, seed0=4000)
    _check_structure(e, N_PX_FAST, along="Dx", across="Dy", diagonal=False)
    _check_modal_and_temporal(e, PAPER_WIND, N_PX_FAST)


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_ten_times_the_default_length_one_layer_stays_isotropic():
    e = _ensemble(((10.0, 0.0),), 10_000, 80, N_PX_FAST, seed0=5000)
    _check_structure(e, N_PX_FAST, along="Dx", across="Dy", diagonal=False)


@pytest.mark.slow
def test_the_loop_screen_sampling_keeps_the_statistics():
    # The loop's own sampling: 128 px screens across 1.5 m onto the 128 px command grid.
    e = _ensemble(PAPER_WIND, 1000, 100, 128, seed0=6000)
    _check_structure(e, 128, along="Dx", across="Dy", diagonal=False)
    _check_modal_and_temporal(e, PAPER_WIND, 128)
