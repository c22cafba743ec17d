"""Why the shipped GCViT's closed loop stalls: where it settles, what the network and the linear
matrix read there, and whether the training generator's own loops stall the same way.

    python benchmarks/gcvit_loop_stall.py [--r0 0.06] [--wind 0] [--leak 0.01] [--frames 300]

The twin's loop with the network (compact preset, non-modulated PyWFS, frozen turbulence by
default, r0 = 6 cm: D/r0 = 25) settles with a residual in the 209 corrected modes that the
network no longer reads. Each step here separates one possible cause:

(a) the twin's closed loop (``run_session``), recorded with its truth; (b) per frame, the
true in-band residual (the recorded residual phase projected on Noll j = 2…210, light-weighted
as ``sessions.series.ModalProjector``) and the network's estimate, as nm of wavefront rms per
mode (rms over the modes), over all 209 modes and j = 2–11; settled: the mean over the last
``--settled`` frames. With a leak l and gain g a settled loop's estimate is −(l/g)·command, so
the estimate norm there is set by the leak, not by what the sensor sees; (c) the last frame's
residual phase, rebuilt on the command grid (turbulence + the command the frame saw, checked
against the recorded truth), through the training generator's optics
(``frames_of_phase``, ``network_input``): the network inputs' difference (std of the
difference / std of the twin's input) and the two estimates; if they agree the stall is not a
twin/training mismatch; (d) the linear push-pull reconstructor on the same recorded frames:
its least-squares gain Σ e·t / Σ t² of estimate e against true in-band residual t, open loop
and settled (the network's beside it): a gain ≪ 1 is a sensor blind to that residual;
(e) frozen loops run entirely in the generator as the trainer's loop pool runs them (command
+= g·estimate, leak as the twin's, residual phase = phase − modal_phase(command)): ``--loops``
screens at the twin's D/r0, the twin's own screen, and ``--loops`` loops over the r0 range,
gain and misregistration of the pool the network was trained in (its recipe), no leak: the
states the closed-loop training saw (its "≈ 5.5 nm per mode"); in-band residual = labels
− command (command-grid projection). A loop has converged at the first frame its residual is
within 20 % of its lowest; settled against lowest shows whether it then holds or drifts;
(f) what the network and the linear matrix read of a small change in one mode: the diagonal
small-signal gain (e_j(φ + δ m_j) − e_j(φ − δ m_j)) / 2δ of each mode j, at ``--gain-screens``
settled states of (e)'s loops at the twin's r0 and at the same screens' fitting residual (all
209 modes removed), as means per radial-order band — a pyramid's optical gain, measured for the
network as for the matrix: a mode the estimator reads with gain ≈ 0 is one its loop leaves.

JSON: benchmarks/results/gcvit_loop_stall.json; PNGs beside it (residual and estimate against
frame since the loop closed; ``_gain.png``: (f)'s gains against Noll j). Uses the calibration
under ./benchctl-data (calibrates the twin
first where there is none).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from benchctl.optics.units import nm_per_rad
from benchctl.optics.zernike import noll_to_nm

if TYPE_CHECKING:
    import torch

    from benchctl.training.generator import WFSDataGenerator
    from calib.calibration_file import Calibration

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

LOW_ORDERS = 10  # Noll j = 2…11: the first 10 of the 209 modes
# Converged: within 20 % of the loop's lowest residual. Measured from the lowest, not from the
# end: a loop without a leak drifts up again along what the network does not see, and a band
# around its final value would time that drift instead of the convergence.
CONVERGED_BAND = 0.2


def nm_per_mode(modes: np.ndarray, nm_per_rad: float) -> np.ndarray:
    """rms over the last axis of modal coefficients (..., n) rad → (...) nm of wavefront per mode."""
    return np.sqrt(np.mean(np.square(modes, dtype=np.float64), axis=-1)) * nm_per_rad


def gain_fit(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Least-squares slope Σ e·t / Σ t² of estimates (N, n) against true residuals (N, n)."""
    e, t = estimate.astype(np.float64), truth.astype(np.float64)
    return float((e * t).sum() / (t * t).sum())


def converged_frame(curve: np.ndarray) -> int:
    """First index of a residual ``curve`` (frames,) within CONVERGED_BAND above its minimum."""
    return int(np.argmax(curve <= (1 + CONVERGED_BAND) * curve.min()))


# -- (a, b, d) the twin's loop ----------------------------------------------------------------
@dataclass
class TwinRun:
    """The twin's recorded loop, every array indexed by frame 0 … frames_run − 1 (n = 209 modes, rad rms).

    ``truth``: true in-band residual of each WFS frame; ``estimate``: the network's estimate
    the loop used; ``linear``: the calibration's linear matrix on the same frames; ``command``:
    the integrator's command after each frame; ``wfs_image``, ``truth_residual``,
    ``truth_weight``: the last frame's WFS camera image and recorded model-grid residual (rad)
    and light weights."""

    state: str
    closed_at: int
    nm_per_rad: float
    metadata: dict[str, Any]
    calibration: Calibration
    truth: np.ndarray
    estimate: np.ndarray
    linear: np.ndarray
    command: np.ndarray
    wfs_image: np.ndarray
    truth_residual: np.ndarray
    truth_weight: np.ndarray


def run_twin(args: argparse.Namespace, recording: Path) -> TwinRun:
    """Run the twin's loop into ``recording`` (MCAP) and read back what the diagnosis needs."""
    from benchctl.closed_loop_session import LoopRequest, run_session

    request = LoopRequest(
        r0_550_m=args.r0,
        reconstructor="gcvit",
        checkpoint=args.checkpoint,
        gain=args.gain,
        leak=args.leak,
        leak_from_order=1,  # on every mode, as the generator's loops (e) below
        frames=args.frames,
        close_at=args.close_at,
        wind_m_s=args.wind,
        seed=args.seed,
        out=recording,
    )
    outcome = run_session(request, log=lambda *a: None)
    if outcome.result.closed_at is None:
        raise RuntimeError(f"the twin's loop ended before it closed: {outcome.result.reason}")
    return read_twin(recording, outcome.result.state, outcome.result.frames_run - 1)


def read_twin(path: Path, state: str, last: int) -> TwinRun:
    """The recording at ``path`` of a run that ended ``state`` after frame ``last``; the linear
    matrix's estimates are computed here, from the recorded WFS frames and calibration."""
    from benchctl.reestimation import recorded_calibration, recorded_reconstructor, recorded_truth_modes, reestimates
    from sessions import schemas
    from sessions.reader import ImageMessage, SessionReader

    with SessionReader(path) as reader:
        metadata = reader.metadata
        cal = recorded_calibration(reader)
        truth = recorded_truth_modes(reader)
        modal: dict[str, dict[int, np.ndarray]] = {schemas.LOOP_ESTIMATE: {}, schemas.LOOP_COMMAND: {}}
        images: dict[str, np.ndarray] = {}
        wanted = [schemas.LOOP_ESTIMATE, schemas.LOOP_COMMAND, schemas.WFS_IMAGE]
        for message in reader.messages([*wanted, schemas.TRUTH_RESIDUAL, schemas.TRUTH_WEIGHT]):
            if isinstance(message, ImageMessage):
                if int(message.frame_id) == last:
                    images[message.topic] = np.array(message.array)
            else:
                modal[message.topic][int(message.data["frame"])] = np.asarray(message.data["modes_rad"], np.float32)
        linear = {frame: new for frame, new, _ in reestimates(reader, recorded_reconstructor(reader, "linear"), cal)}
    frames = range(last + 1)
    return TwinRun(
        state=state,
        closed_at=int(metadata["close_frame"]),
        nm_per_rad=nm_per_rad(float(metadata["wavelength_m"])),
        metadata=metadata,
        calibration=cal,
        truth=np.stack([truth[k] for k in frames]),
        estimate=np.stack([modal[schemas.LOOP_ESTIMATE][k] for k in frames]),
        linear=np.stack([linear[k] for k in frames]),
        command=np.stack([modal[schemas.LOOP_COMMAND][k] for k in frames]),
        wfs_image=images[schemas.WFS_IMAGE],
        truth_residual=images[schemas.TRUTH_RESIDUAL],
        truth_weight=images[schemas.TRUTH_WEIGHT],
    )


def twin_summary(twin: TwinRun, settled: int) -> dict[str, Any]:
    """(b) and (d): per-frame series, settled means, lowest residual and when it is reached, fitted gains."""
    nm, closed = twin.nm_per_rad, twin.closed_at
    window = slice(len(twin.truth) - settled, len(twin.truth))
    opened = slice(0, closed)
    truth_nm = nm_per_mode(twin.truth, nm)
    low_nm = nm_per_mode(twin.truth[:, :LOW_ORDERS], nm)
    estimate_nm = nm_per_mode(twin.estimate, nm)
    gain, leak = float(twin.metadata["gain"]), float(twin.metadata["leak"])
    settled_nm = float(truth_nm[window].mean())
    gains = {}
    for name, estimate in (("linear", twin.linear), ("gcvit", twin.estimate)):
        for part, modes in (("all", slice(None)), ("j2_11", slice(0, LOW_ORDERS))):
            for state, frames in (("open", opened), ("settled", window)):
                gains[f"{name}_{part}_{state}"] = gain_fit(estimate[frames, modes], twin.truth[frames, modes])
    return {
        "state": twin.state,
        "d_over_r0": float(twin.metadata["config"]["telescope"]["diameter_m"]) / float(twin.metadata["r0_m"]),
        "wind_speeds_m_s": twin.metadata["wind_speeds_m_s"],
        "frames_run": len(twin.truth),
        "closed_at": closed,
        "gain": gain,
        "leak": leak,
        "open_loop_nm_per_mode": float(truth_nm[opened].mean()),
        "settled_nm_per_mode": settled_nm,
        "settled_j2_11_nm_per_mode": float(low_nm[window].mean()),
        "settled_estimate_nm_per_mode": float(estimate_nm[window].mean()),
        "settled_estimate_j2_11_nm_per_mode": float(nm_per_mode(twin.estimate[window, :LOW_ORDERS], nm).mean()),
        # What the integrator's fixed point −(l/g)·c asks of the estimate.
        "leak_equilibrium_estimate_nm_per_mode": float((leak / gain) * nm_per_mode(twin.command[window], nm).mean()),
        "settled_over_open": settled_nm / float(truth_nm[opened].mean()),
        "lowest_nm_per_mode": float(truth_nm[closed:].min()),
        "converged_frame": converged_frame(truth_nm[closed:]),
        "fitted_gain": gains,
        "series_nm_per_mode": {
            "frame_since_close": list(range(-closed, len(truth_nm) - closed)),
            "truth": truth_nm.tolist(),
            "truth_j2_11": low_nm.tolist(),
            "estimate": estimate_nm.tolist(),
        },
    }


# -- (c) the settled frame through the generator ------------------------------------------------
def twin_residual_phase(twin: TwinRun) -> tuple[np.ndarray, np.ndarray]:
    """(residual, turbulence) on the command grid (g, g) rad that the last frame's WFS exposure
    saw: turbulence k − L plus the command of frame k − 1 − L, L the twin's latency (frames) —
    what ``WavefrontTruth`` tracks in the loop."""
    from benchctl.turbulence import TurbulenceSequence, TurbulenceSpec
    from calib.slm_modes import SLMModes

    md, loop = twin.metadata, twin.metadata["loop"]
    latency = int(md["config"]["simulation"].get("latency_frames", 0))
    k = len(twin.truth) - 1
    spec = TurbulenceSpec(
        r0_550_m=md["r0_m"],
        wavelength_m=md["wavelength_m"],
        diameter_m=md["config"]["telescope"]["diameter_m"],
        wind_speeds_m_s=tuple(md["wind_speeds_m_s"]),
        wind_directions_deg=tuple(md["wind_directions_deg"]),
        L0_m=loop["L0_m"],
        rate_hz=loop["rate_hz"],
        seed=md["seed"],
    )
    grid = int(twin.calibration.metadata["mode_grid_px"])
    # Only the command-grid basis is used: the SLM's own pupil size does not enter.
    modes = SLMModes(grid, int(twin.calibration.metadata["n_modes"]), grid)
    turbulence = TurbulenceSequence(spec).phase(k - latency, grid)
    return turbulence + modes.grid_phase(twin.command[k - 1 - latency]), turbulence


def generator_frame(
    twin: TwinRun, residual: np.ndarray, net: torch.nn.Module, generator: WFSDataGenerator
) -> dict[str, Any]:
    """The last frame's residual phase through the twin (recorded) and through the generator:
    network inputs and estimates compared, the reconstruction checked against the recording."""
    import torch

    from benchctl.loop.truth import ModelGridTruth
    from benchctl.optics.presets import get_preset
    from calib.procedure import preprocessor_for
    from calib.slm_modes import SLMModes

    nm = twin.nm_per_rad
    grid = residual.shape[0]
    modes = SLMModes(grid, int(twin.calibration.metadata["n_modes"]), grid)
    model = ModelGridTruth(modes.basis.pupil, get_preset(twin.metadata["config"]["preset"]).subpupil_px, modes)
    rebuilt, _ = model.to_model(residual)
    lit = twin.truth_weight > 0
    twin_input = preprocessor_for(twin.calibration).network_input(twin.wfs_image)
    phase = torch.as_tensor(residual, dtype=torch.float32)[None]
    ours = generator.network_input(generator.frames_of_phase(phase, misregister=False))
    pad = (generator.input_px - generator.frame_px) // 2
    theirs = torch.zeros_like(ours)
    theirs[0, 0, pad:-pad, pad:-pad] = torch.as_tensor(twin_input)
    with torch.inference_mode():
        estimates = net(torch.cat([theirs, ours])).numpy()
    ours_frame = ours[0, 0, pad:-pad, pad:-pad].numpy()
    return {
        "frame": len(twin.truth) - 1,
        "residual_rebuilt_max_abs_error_rad": float(np.abs(rebuilt[lit] - twin.truth_residual[lit]).max()),
        "truth_nm_per_mode": float(nm_per_mode(twin.truth[-1], nm)),
        "generator_label_nm_per_mode": float(nm_per_mode(generator.project(phase)[0].numpy(), nm)),
        "input_relative_difference": float(np.std(twin_input - ours_frame) / np.std(twin_input)),
        "estimate_loop_nm_per_mode": float(nm_per_mode(twin.estimate[-1], nm)),
        "estimate_twin_frame_nm_per_mode": float(nm_per_mode(estimates[0], nm)),
        "estimate_generator_frame_nm_per_mode": float(nm_per_mode(estimates[1], nm)),
        "estimate_difference_nm_per_mode": float(nm_per_mode(estimates[0] - estimates[1], nm)),
    }


# -- (e) loops inside the generator -------------------------------------------------------------
def generator_loops(
    net: torch.nn.Module,
    generator: WFSDataGenerator,
    phase: torch.Tensor,
    frames: int,
    gain: float,
    leak: float,
    rng: torch.Generator | None = None,
) -> tuple[dict[str, np.ndarray], torch.Tensor]:
    """Frozen loops on command-grid phases (B, g, g) rad for ``frames`` frames, as the
    trainer's loop pool: frame k shows phase − modal_phase(c_k), c_{k+1} = (1 − leak)·c_k +
    gain·estimate_k. ``rng``: a torch.Generator for the training's random misregistration per
    frame (None: nominal registration, as the twin). Returns (frames, B) nm per mode of the
    in-band residual (all modes and j = 2–11) and of the estimate, and the last command (B, n) rad."""
    import torch

    nm = nm_per_rad(generator.spec.wavelength_m)
    labels = generator.project(phase)
    command = torch.zeros_like(labels)
    out: dict[str, list[np.ndarray]] = {"truth": [], "truth_j2_11": [], "estimate": []}
    for _ in range(frames):
        frame = generator.frames_of_phase(phase - generator.modal_phase(command), rng)
        with torch.inference_mode():
            estimate = net(generator.network_input(frame))
        residual = (labels - command).numpy()
        out["truth"].append(nm_per_mode(residual, nm))
        out["truth_j2_11"].append(nm_per_mode(residual[:, :LOW_ORDERS], nm))
        out["estimate"].append(nm_per_mode(estimate.numpy(), nm))
        command = (1 - leak) * command + gain * estimate
    return {name: np.stack(series) for name, series in out.items()}, command


def loops_summary(label: str, series: dict[str, np.ndarray], settled: int, **settings: Any) -> dict[str, Any]:
    """Open-loop, lowest and settled levels, settled/open and the converged frame of each
    loop, as [10 %, median, 90 %] over the loops."""
    truth = series["truth"]
    level = truth[-settled:].mean(axis=0)

    def spread(values: np.ndarray | list[int]) -> list[float]:
        return [float(v) for v in np.percentile(values, [10, 50, 90])]

    return {
        "label": label,
        **settings,
        "loops": truth.shape[1],
        "open_loop_nm_per_mode": spread(truth[0]),
        "settled_nm_per_mode": spread(level),
        "settled_j2_11_nm_per_mode": spread(series["truth_j2_11"][-settled:].mean(axis=0)),
        "settled_estimate_nm_per_mode": spread(series["estimate"][-settled:].mean(axis=0)),
        "settled_over_open": spread(level / truth[0]),
        "lowest_nm_per_mode": spread(truth.min(axis=0)),
        "converged_frame": spread([converged_frame(truth[:, i]) for i in range(truth.shape[1])]),
        "series_nm_per_mode_p10_p50_p90": {
            name: np.percentile(values, [10, 50, 90], axis=1).T.tolist() for name, values in series.items()
        },
    }


def pool_settings(metadata: dict[str, Any]) -> dict[str, Any]:
    """r0 range (m at 550 nm), gain and misregistration of the loop pool the network was trained
    on (its recipe's closed-loop stage with a pool), else of ``benchctl train``'s closed-loop stage."""
    from benchctl.training.recipe import STAGE_NAMES, paper_recipe

    stages = [s for s in metadata.get("recipe", {}).get("stages", []) if s.get("closed_loop") and s.get("loop_pool")]
    stage = stages[-1] if stages else paper_recipe().stages[STAGE_NAMES.index("closed-loop")].to_dict()
    ranges = stage["ranges"]
    return {
        "r0_range_m": [ranges["r0_min_m"], ranges["r0_max_m"]],
        "gain": stage["loop_gain"],
        "leak": 0.0,  # the pool's integrator has none
        "misregistration": ranges["misregistration"],
        "from": "the network's recipe" if stages else "the default recipe",
    }


# -- (f) what each estimator reads of a small change, mode by mode ----------------------------------
def modal_gains(
    estimators: dict[str, Any], generator: WFSDataGenerator, bases: torch.Tensor, delta_rad: float
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Diagonal small-signal gain (e_j(base + δ m_j) − e_j(base − δ m_j)) / 2δ of each estimator
    (name → callable: model frames (B, F, F) → estimates (B, n)) for each mode j, at each
    command-grid phase of ``bases`` (B, g, g) rad: (name → (B, n)). 1 reads the change in full,
    0 not at all — a pyramid's optical gain, measured for the network as for the matrix. Returns
    (gains, base estimates: name → (B, n) rad, each estimator's estimate of the base phase itself)."""
    import torch

    n = generator.n_modes
    gains: dict[str, np.ndarray] = {name: np.zeros((len(bases), n)) for name in estimators}
    base_frames = generator.frames_of_phase(bases)
    with torch.inference_mode():
        at_base = {name: estimate(base_frames).numpy().astype(np.float64) for name, estimate in estimators.items()}
    chunk = 64
    # The probes do not depend on the base: one set of mode phases for every base.
    pushes = [generator.modal_phase(torch.eye(n)[first : first + chunk] * delta_rad) for first in range(0, n, chunk)]
    for b, base in enumerate(bases):
        for first, push in zip(range(0, n, chunk), pushes, strict=True):
            frames = generator.frames_of_phase(torch.cat([base + push, base - push]))
            k = np.arange(len(push))
            for name, estimate in estimators.items():
                with torch.inference_mode():
                    e = estimate(frames).numpy()
                gains[name][b, first + k] = (e[k, first + k] - e[len(k) + k, first + k]) / (2 * delta_rad)
    return gains, at_base


def estimators(net: torch.nn.Module, generator: WFSDataGenerator) -> dict[str, Any]:
    """The network and the linear push-pull matrix of the same optics (calibrated at a flat
    wavefront), each as model frames (B, F, F) → estimates (B, n) rad."""
    import torch

    from benchctl.optics.signals import normalized_frame
    from benchctl.training.heldout import linear_model_reconstructor

    matrix, valid, reference = linear_model_reconstructor(generator.spec)
    r = torch.as_tensor(matrix, dtype=torch.float32)
    return {
        "gcvit": lambda frames: net(generator.network_input(frames)),
        "linear": lambda frames: torch.as_tensor(normalized_frame(frames.numpy(), reference, valid)) @ r.T,
    }


def fitting_residual(generator: WFSDataGenerator, phase: torch.Tensor) -> torch.Tensor:
    """Phases (B, g, g) rad less their 209-mode projection: a perfect correction's residual."""
    return phase - generator.modal_phase(generator.project(phase))


GAIN_BANDS = ((1, 1), (2, 3), (4, 5), (6, 7), (8, 10), (11, 13), (14, 19))  # radial orders


def gains_summary(
    gains: dict[str, dict[str, np.ndarray]], bases: dict[str, dict[str, np.ndarray]], nm_per_rad: float
) -> dict[str, Any]:
    """Mean over the probed states and the modes of each radial-order band (and per mode, over
    the states), for each state name → estimator name → (B, n) gains; ``estimate_nm``: from
    ``bases`` (the same layout, the estimates of the states themselves, rad), nm rms per mode over
    the band (at the fitting residual the truth is 0: what it reads there is aliasing and crosstalk)."""
    n_modes = next(iter(next(iter(gains.values())).values())).shape[1]
    order = np.array([noll_to_nm(j)[0] for j in range(2, n_modes + 2)])
    bands = {f"n {lo}-{hi}" if lo != hi else f"n {lo}": (order >= lo) & (order <= hi) for lo, hi in GAIN_BANDS}
    return {
        "bands": {band: [int(np.flatnonzero(m)[0]) + 2, int(np.flatnonzero(m)[-1]) + 2] for band, m in bands.items()},
        "by_band": {
            state: {name: {band: float(g[:, m].mean()) for band, m in bands.items()} for name, g in per.items()}
            for state, per in gains.items()
        },
        "estimate_nm": {
            state: {
                name: {band: float(np.sqrt(np.mean(e[:, m] ** 2)) * nm_per_rad) for band, m in bands.items()}
                for name, e in per.items()
            }
            for state, per in bases.items()
        },
        "per_mode": {state: {name: g.mean(axis=0).tolist() for name, g in per.items()} for state, per in gains.items()},
    }


# -- output -------------------------------------------------------------------------------------
def plot(twin: dict[str, Any], loops: list[dict[str, Any]], path: Path) -> None:
    """PNG at ``path``: in-band residual (left) and network estimate (right), nm rms per mode,
    against frame since the loop closed, the twin's against each generator case's median."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 4.8))
    s = twin["series_nm_per_mode"]
    x = s["frame_since_close"]
    # The twin drawn wide beneath: the generator's loop on the twin's screen lies on top of it.
    left.plot(x, s["truth"], color="C0", lw=3, label="twin, 209 modes")
    left.plot(x, s["truth_j2_11"], color="C0", lw=2, ls="--", label="twin, j = 2–11")
    right.plot(x, s["estimate"], color="C0", lw=3, label="twin: network estimate")
    right.axhline(
        twin["leak_equilibrium_estimate_nm_per_mode"],
        color="grey",
        ls=":",
        label=f"twin: leak fixed point (l/g)·|command|, l = {twin['leak']:g}",
    )
    for colour, row in zip(("C1", "C2", "C3"), loops, strict=False):
        series = {k: np.asarray(v) for k, v in row["series_nm_per_mode_p10_p50_p90"].items()}
        k = np.arange(len(series["truth"]))
        many = row["loops"] > 1
        name = f"{row['label']} (median of {row['loops']})" if many else row["label"]
        left.plot(k, series["truth"][:, 1], color=colour, label=f"generator: {name}")
        left.plot(k, series["truth_j2_11"][:, 1], color=colour, ls="--", lw=0.8, label="    its j = 2–11")
        if many:
            left.fill_between(k, series["truth"][:, 0], series["truth"][:, 2], color=colour, alpha=0.15, lw=0)
        right.plot(k, series["estimate"][:, 1], color=colour, label=f"generator: {name}")
    left.axvline(0, color="k", lw=0.8, ls=":")
    right.axvline(0, color="k", lw=0.8, ls=":")
    wind = twin["wind_speeds_m_s"]
    flow = "frozen" if not any(wind) else f"wind {', '.join(f'{v:g}' for v in wind)} m/s"
    left.set(
        yscale="log",
        xlabel="frame since the loop closed",
        ylabel="true in-band residual (nm rms per mode)",
        title=f"residual in the 209 corrected modes (twin: D/r0 = {twin['d_over_r0']:g}, {flow})\n"
        "generator: median, band 10–90 % of its loops",
    )
    right.set(
        yscale="log",
        xlabel="frame since the loop closed",
        ylabel="network estimate (nm rms per mode)",
        title="what the network reads on the same frames\n(generator: median of its loops)",
    )
    for ax in (left, right):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_gains(modal: dict[str, Any], path: Path) -> None:
    """PNG at ``path``: each estimator's small-signal gain against Noll j, settled and at the fitting residual."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.5))
    styles = {"settled": "-", "fitting": "--"}
    for state, per in modal["per_mode"].items():
        for colour, (name, gains) in zip(("C0", "C1"), per.items(), strict=False):
            j = np.arange(2, len(gains) + 2)
            ax.plot(
                j, gains, color=colour, ls=styles[state], lw=1, label=f"{name}, {state} ({modal['screens']} screens)"
            )
    ax.axhline(1, color="k", lw=0.8, ls=":")
    ax.set(
        xlabel="Noll j",
        ylabel=f"small-signal gain (±{modal['delta_rad']:g} rad probe)",
        title="what each estimator reads of a small change in one mode\n"
        "settled: the network's frozen loop at D/r0 25; fitting: the 209 modes removed",
        ylim=(-0.3, 3),
    )
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _spread(values: list[float]) -> str:
    """'median (p10–p90)', or the one value where they coincide (a single loop)."""
    return f"{values[1]:.3g}" if values[0] == values[2] else f"{values[1]:.3g} ({values[0]:.3g}–{values[2]:.3g})"


def print_tables(results: dict[str, Any], settled: int) -> None:
    """The loops' levels, the fitted gains and the twin-against-generator frame, as plain tables."""
    twin, frame = results["twin"], results["generator_frame"]
    rows = [
        {
            "loop": f"twin ({twin['state']})",
            "open": twin["open_loop_nm_per_mode"],
            "settled": twin["settled_nm_per_mode"],
            "low": twin["settled_j2_11_nm_per_mode"],
            "estimate": twin["settled_estimate_nm_per_mode"],
            "ratio": twin["settled_over_open"],
            "lowest": twin["lowest_nm_per_mode"],
            "converged": twin["converged_frame"],
        }
    ]
    for row in results["generator_loops"]:
        rows.append(
            {
                "loop": f"generator: {row['label']} ×{row['loops']}",
                "open": _spread(row["open_loop_nm_per_mode"]),
                "settled": _spread(row["settled_nm_per_mode"]),
                "low": _spread(row["settled_j2_11_nm_per_mode"]),
                "estimate": _spread(row["settled_estimate_nm_per_mode"]),
                "ratio": _spread(row["settled_over_open"]),
                "lowest": _spread(row["lowest_nm_per_mode"]),
                "converged": _spread(row["converged_frame"]),
            }
        )
    print(
        format_table(
            rows,
            [
                ("loop", "loop"),
                ("open", "open nm/mode"),
                ("lowest", "lowest nm/mode"),
                ("converged", "converged by frame"),
                ("settled", "settled nm/mode"),
                ("low", "settled j2-11"),
                ("estimate", "estimate nm/mode"),
                ("ratio", "settled/open"),
            ],
        )
    )
    print(
        f"generator rows: median (10–90 % of loops); frames counted from the loop's closing; converged: "
        f"within {CONVERGED_BAND:.0%} of the lowest; settled: mean of the last {settled} frames; "
        f"twin leak fixed point {twin['leak_equilibrium_estimate_nm_per_mode']:.3g} nm/mode\n"
    )
    gains = twin["fitted_gain"]
    print(
        format_table(
            [
                {
                    "rec": name,
                    **{
                        key: gains[f"{name}_{key}"]
                        for key in ("all_open", "all_settled", "j2_11_open", "j2_11_settled")
                    },
                }
                for name in ("linear", "gcvit")
            ],
            [
                ("rec", "fitted gain Σe·t/Σt²"),
                ("all_open", "209 modes, open"),
                ("all_settled", "209 modes, settled"),
                ("j2_11_open", "j2-11, open"),
                ("j2_11_settled", "j2-11, settled"),
            ],
        )
    )
    print()
    modal = results["modal_gain"]
    print(
        format_table(
            [
                {
                    "band": f"{band} (j {lo}-{hi})",
                    **{
                        f"{state}_{name}": modal["by_band"][state][name][band]
                        for state in modal["by_band"]
                        for name in modal["by_band"][state]
                    },
                    **{f"alias_{name}": nm[band] for name, nm in modal["estimate_nm"]["fitting"].items()},
                }
                for band, (lo, hi) in modal["bands"].items()
            ],
            [
                ("band", "radial order"),
                *(
                    (f"{state}_{name}", f"{name}, {state}")
                    for state in modal["by_band"]
                    for name in modal["by_band"][state]
                ),
                *((f"alias_{name}", f"{name} reads at fitting, nm/mode") for name in modal["estimate_nm"]["fitting"]),
            ],
        )
    )
    print()
    print(
        format_table(
            [{"quantity": key, "value": value} for key, value in frame.items()],
            [("quantity", f"twin frame {frame['frame']} vs generator frame"), ("value", "value")],
        )
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--r0", type=float, default=0.06, help="Fried parameter at 550 nm, m (default 0.06: D/r0 25)")
    parser.add_argument(
        "--wind", type=float, nargs="+", default=[0.0], help="layer speeds, m/s, of the twin (default 0: frozen)"
    )
    parser.add_argument("--leak", type=float, default=0.01, help="integrator leak per frame, every mode (default 0.01)")
    parser.add_argument("--gain", type=float, default=0.5, help="integrator gain (default 0.5)")
    parser.add_argument("--frames", type=int, default=300, help="frames of the twin's run (default 300)")
    parser.add_argument("--close-at", type=int, default=20, help="frame the twin's loop closes at (default 20)")
    parser.add_argument("--settled", type=int, default=100, help="last frames averaged as settled (default 100)")
    parser.add_argument("--seed", type=int, default=1, help="turbulence seed of the twin and the generator's loops")
    parser.add_argument("--loops", type=int, default=32, help="generator loops per case (default 32)")
    parser.add_argument("--gain-screens", type=int, default=4, help="(f): settled loops probed (default 4)")
    parser.add_argument("--delta", type=float, default=0.05, help="(f): probe amplitude, rad rms (default 0.05)")
    parser.add_argument("--checkpoint", type=Path, help="network (default: the model shipped for the compact preset)")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "gcvit_loop_stall.json")
    args = parser.parse_args(argv)
    if args.close_at < 1:
        parser.error("--close-at must be at least 1: the open-loop frames are the reference")
    if args.gain_screens < 1 or args.delta <= 0:
        parser.error("--gain-screens must be at least 1 and --delta a positive amplitude (rad rms)")
    if args.frames - args.close_at <= args.settled:
        parser.error(f"--settled {args.settled} must be below the closed frames (--frames − --close-at)")

    import torch

    from benchctl.gcvit_reconstructor import packaged_model
    from benchctl.networks.inference import load_network
    from benchctl.networks.optics_spec import OpticsSpec
    from benchctl.training.generator import WFSDataGenerator

    torch.set_num_threads(1)  # one core: the machine's other may be training
    machine = machine_description(["torch"])
    started = time.perf_counter()
    checkpoint = args.checkpoint or packaged_model("compact", 0.0)
    print("(a) the twin's loop ...", flush=True)
    with tempfile.TemporaryDirectory() as folder:
        twin = run_twin(args, Path(folder) / "twin.mcap")
    twin_results = twin_summary(twin, args.settled)

    net, meta = load_network(checkpoint)
    generator = WFSDataGenerator(OpticsSpec(**meta["optics"]), int(meta["input"]["input_px"]))
    print("(c) its last frame through the generator ...", flush=True)
    residual, turbulence = twin_residual_phase(twin)
    frame = generator_frame(twin, residual, net, generator)

    closed_frames = args.frames - args.close_at
    rng = torch.Generator().manual_seed(args.seed)
    pool = pool_settings(meta)
    loops = []
    print(f"(e) generator loops: {args.loops} screens at r0 = {args.r0:g} m and the twin's screen ...", flush=True)
    screens, _ = generator.phases(torch.full((args.loops,), args.r0), rng)
    at_r0 = screens
    both, settled_command = generator_loops(
        net, generator, torch.cat([screens, torch.as_tensor(turbulence)[None]]), closed_frames, args.gain, args.leak
    )
    same = {"r0_range_m": [args.r0, args.r0], "gain": args.gain, "leak": args.leak, "misregistration": False}
    for label, part in ((f"r0 = {args.r0 * 100:g} cm", slice(0, -1)), ("the twin's screen", slice(-1, None))):
        loops.append(loops_summary(label, {k: v[:, part] for k, v in both.items()}, args.settled, **same))
    print(f"(e) generator loops: {args.loops} over the pool's r0 range ...", flush=True)
    low, high = pool["r0_range_m"]
    screens, _ = generator.phases(low + (high - low) * torch.rand(args.loops, generator=rng), rng)
    series, _ = generator_loops(
        net, generator, screens, closed_frames, pool["gain"], pool["leak"], rng if pool["misregistration"] else None
    )
    loops.append(loops_summary(f"the pool's r0 {low * 100:g}–{high * 100:g} cm", series, args.settled, **pool))
    k = min(args.gain_screens, args.loops)
    print(f"(f) modal gains at {k} settled loops and their fitting residuals ...", flush=True)
    gains, at_base = modal_gains(
        estimators(net, generator),
        generator,
        torch.cat([at_r0[:k] - generator.modal_phase(settled_command[:k]), fitting_residual(generator, at_r0[:k])]),
        args.delta,
    )

    def by_state(per_estimator: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        # the first k probed screens are the settled loops, the last k their fitting residuals
        rows = {"settled": slice(0, k), "fitting": slice(k, None)}
        return {state: {name: v[r] for name, v in per_estimator.items()} for state, r in rows.items()}

    modal = {
        **gains_summary(by_state(gains), by_state(at_base), nm_per_rad(generator.spec.wavelength_m)),
        "screens": k,
        "delta_rad": args.delta,
    }
    settings = {
        **{k: v for k, v in vars(args).items() if k != "out"},
        "checkpoint": str(checkpoint),
        "converged_band": CONVERGED_BAND,
    }
    results = {
        "twin": twin_results,
        "generator_frame": frame,
        "generator_loops": loops,
        "modal_gain": modal,
        "wall_s": time.perf_counter() - started,
    }
    print_tables(results, args.settled)
    write_json(args.out, "gcvit_loop_stall", results, settings, machine=machine)
    plot(twin_results, loops, args.out.with_suffix(".png"))
    gain_png = args.out.with_name(args.out.stem + "_gain.png")
    plot_gains(modal, gain_png)
    print(f"{results['wall_s']:.0f} s; written: {args.out}, {args.out.with_suffix('.png').name}, {gain_png.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
