"""The README's measured figures, generated from ``benchmarks/results/*.json``.

Every block of README.md between ``<!-- table:NAME -->`` and ``<!-- /table -->`` is the
output of the function registered here as NAME, given the results files. After a benchmark
run::

    python benchmarks/readme_tables.py            # rewrite the README's blocks
    python benchmarks/readme_tables.py --check    # exit 1 with a diff where they differ

``tests/test_readme_tables.py`` runs the check, so the README cannot drift from the JSON.

To add a figure: have the benchmark write its JSON with ``_common.write_json``; add a function
``@table("NAME") def NAME(results: Results) -> str`` that returns the block's Markdown from
``results["<json stem>"]``; put the two marker lines where the block goes in the README; run
this script. Prose elsewhere (and code comments) cites the JSON file and key rather than
copying a number.
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import statistics
import sys
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"

Results = Mapping[str, dict[str, Any]]
"""JSON stem (``closed_loop`` for ``closed_loop.json``) -> the file's parsed content."""

TABLES: dict[str, Callable[[Results], str]] = {}
_OPEN = re.compile(r"(?P<indent>[ \t]*)<!-- table:(?P<name>[\w-]+) -->[ \t]*")
_CLOSE = re.compile(r"[ \t]*<!-- /table -->[ \t]*")


class TableError(ValueError):
    """The README's markers or a results file do not fit the registered tables."""


def table(name: str) -> Callable[[Callable[[Results], str]], Callable[[Results], str]]:
    """Register a block generator under ``name`` (the README's ``<!-- table:name -->``)."""

    def register(fn: Callable[[Results], str]) -> Callable[[Results], str]:
        if name in TABLES:
            raise TableError(f"table {name!r} is registered twice")
        TABLES[name] = fn
        return fn

    return register


# -- formatting -------------------------------------------------------------------------------
def sig(x: float, digits: int = 3) -> str:
    """``x`` to ``digits`` significant figures, without an exponent for everyday sizes."""
    if x == 0:
        return "0"
    if abs(x) < 1e-3 or abs(x) >= 1e5:
        return f"{x:.{digits - 1}e}"
    text = f"{x:.{digits}g}"
    if "e" in text:  # 1.23e+03 style for values >= 10**digits
        text = f"{x:.0f}"
    return text


def fixed(x: float, decimals: int) -> str:
    return f"{x:.{decimals}f}"


def percent(fraction: float, decimals: int = 1) -> str:
    return f"{100 * fraction:.{decimals}f} %"


def strehl(x: float) -> str:
    """Strehl ratios to 3 decimals; ones below 0.01 (no correction) to 2 significant figures."""
    return f"{x:.3f}" if x >= 0.01 else sig(x, 2)


def lam(modulation: float) -> str:
    return "0 (non-modulated)" if modulation == 0 else f"{modulation:g} λ/D"


def end_state(state: str, frames_run: int) -> str:
    """How a loop run ended: "completed", or its state and the frame the safety stopped it at."""
    return state if state == "completed" else f"{state} at frame {frames_run}"


def markdown_table(headers: Iterable[str], rows: Iterable[Iterable[str]]) -> str:
    headers = list(headers)
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def source(results: Results, *stems: str) -> str:
    """The line under a block naming where its figures come from."""
    parts = [f"`benchmarks/results/{s}.json` (`{results[s]['command']}`, {results[s]['date'][:10]})" for s in stems]
    return "Source: " + "; ".join(parts) + "."


def part_source(results: Results, stem: str, part: str) -> str:
    """``source`` for one part of a results file whose parts are run apart (each part records
    the command and date it came from; a file written before that: the file's own)."""
    own = results[stem]["results"].get(part)
    if own is None:
        return source(results, stem)
    return f"Source: `benchmarks/results/{stem}.json` (`{own['command']}`, {own['date'][:10]})."


# -- the tables ---------------------------------------------------------------------------------
@table("pywfs")
def pywfs(results: Results) -> str:
    rows = []
    for r in results["pywfs"]["results"]:
        ours = min(r["numpy_ms"], r["torch_ms"])
        rows.append(
            [
                r["preset"],
                f"{r['modulation_lambda_over_d']:g}",
                str(r["modulation_points"]),
                str(r["batch"]),
                sig(r["numpy_ms"]),
                sig(r["torch_ms"]),
                sig(r["hcipy_ms"]),
                f"{r['hcipy_ms'] / ours:.0f}×",
            ]
        )
    headers = ["preset", "mod. λ/D", "points", "batch", "numpy ms", "torch ms", "HCIPy ms", "HCIPy / ours"]
    threads = results["pywfs"]["settings"]["threads"]
    note = f"ms per frame, {threads} thread per library; ours is the faster of numpy and torch."
    return markdown_table(headers, rows) + "\n\n" + note + " " + source(results, "pywfs")


@table("calibration")
def calibration(results: Results) -> str:
    rows = [
        [
            r["preset"],
            str(r["averages"]),
            str(r["modes"]),
            str(r["wfs_frames"]),
            fixed(r["wall_s"], 1),
            f"{r['fps']:.0f}",
            f"{r['driver_fps']:.0f}",
            fixed(r["condition_number"], 1),
        ]
        for r in results["calibration"]["results"]
    ]
    headers = ["preset", "averages", "modes", "WFS frames", "wall s", "frames/s", "driver frames/s", "condition no."]
    return markdown_table(headers, rows) + "\n\n" + source(results, "calibration")


@table("closed_loop")
def closed_loop(results: Results) -> str:
    runs = results["closed_loop"]["results"]["paper_comparison"]
    snrs = sorted({r["snr"] for r in runs}, reverse=True)
    cases = sorted({(r["d_over_r0"], r["modulation"]) for r in runs})
    cell = {(r["d_over_r0"], r["modulation"], r["snr"]): r for r in runs}

    def text(r: dict[str, Any]) -> str:
        sr = strehl(r["strehl_mean"])
        return f"diverges at frame {r['frames_run']} ({sr})" if r["state"] == "diverged" else sr

    rows = [[str(d), lam(m)] + [text(cell[d, m, s]) for s in snrs] for d, m in cases]
    headers = ["D/r0", "modulation"] + [f"SR at SNR {s:g}" for s in snrs]
    return markdown_table(headers, rows) + "\n\n" + part_source(results, "closed_loop", "paper_source")


@table("loop_rate")
def loop_rate(results: Results) -> str:
    rows = []
    for r in results["closed_loop"]["results"]["timings"]:
        runs = r["rate_hz_runs"]
        cost = r.get("recording_cost_runs")
        rows.append(
            [
                r["preset"],
                "on" if r["recording"] else "off",
                f"{statistics.median(runs):.0f}",
                f"{min(runs):.0f}–{max(runs):.0f}",
                f"{percent(statistics.median(cost))} ({percent(min(cost))}–{percent(max(cost))})" if cost else "",
                fixed(r["record_p50_ms"], 2),
                fixed(r["writer_cpu_ms_per_frame"], 1) if r["writer_cpu_ms_per_frame"] is not None else "",
                f"{r['latency_p50_ms']:.2f} / {r['latency_p99_ms']:.2f}",
            ]
        )
    headers = [
        "preset",
        "recording",
        "frames/s (median)",
        "frames/s (runs)",
        "recording cost: median pair (pairs)",
        "record stage p50 ms",
        "writer CPU ms/frame",
        "latency p50 / p99 ms",
    ]
    timings = results["closed_loop"]["results"].get("timings_source")
    pairs = (timings or results["closed_loop"]["settings"])["timing_repeats"]
    note = f"{pairs} adjacent off/on pairs per preset, order alternating."
    return markdown_table(headers, rows) + "\n\n" + note + " " + part_source(results, "closed_loop", "timings_source")


@table("preset_sampling")
def preset_sampling(results: Results) -> str:
    rows = [
        [
            str(r["subpupil_px"]),
            fixed(r["fitting_nm"], 1),
            fixed(r["residual_nm_150_199"], 1),
            f"{r['ratio']:.2f}×",
            f"{r['full_pupil_nm_199']:.0f}",
        ]
        for r in results["preset_sampling"]["results"]
    ]
    headers = [
        "sub-pupil px",
        "209-mode fitting nm",
        "inner-pupil residual nm, frames 150–199",
        "residual / fitting",
        "full-pupil residual nm, frame 199",
    ]
    return markdown_table(headers, rows) + "\n\n" + source(results, "preset_sampling")


@table("pupil_rim_diagnosis")
def pupil_rim_diagnosis(results: Results) -> str:
    d = results["pupil_rim"]["results"]["diagnosis"]
    gains = d["gain_along_drift"]
    rows = [[where, fixed(g, 2)] for where, g in gains.items()]
    counts = ", ".join(f"{n} with {k}" for k, n in d["directions_by_rim_fraction"].items())
    estimate = ", ".join(f"{fixed(v, 3)} rad at {k}" for k, v in d["estimate_along_drift_rad"].items())
    return (
        f"The drift direction has {percent(d['drift_rim_energy_fraction'], 0)} of its energy in the outer rim; "
        f"directions of the 209-mode space by rim energy fraction: {counts}. "
        f"The estimate along it per frame: {estimate}.\n\n"
        + markdown_table(["sensor gain along the drift direction", "of the calibration"], rows)
        + "\n\n"
        + source(results, "pupil_rim")
    )


@table("pupil_rim_remedies")
def pupil_rim_remedies(results: Results) -> str:
    r = results["pupil_rim"]["results"]
    rows = []
    for remedy in r["remedies"]:
        wind = ""
        if "wind_sr_mean" in remedy:
            wind = strehl(remedy["wind_sr_mean"])
            if remedy["wind_state"] != "completed":
                wind += f" ({remedy['wind_state']} at frame {remedy['wind_frames']})"
        rows.append(
            [
                remedy["remedy"],
                f"{remedy['leak']:g}",
                fixed(remedy["static_sr_last50"], 2),
                f"{remedy['static_residual_nm_end']:.0f}",
                wind,
            ]
        )
    headers = ["remedy", "leak", "static SR, last 50", "static full-pupil nm, frame 399", "wind: mean SR"]
    leak_1000 = r["leak_0.01_static_residual_nm_frame_1000"]
    return (
        markdown_table(headers, rows)
        + f"\n\nWith the 0.01 leak the static full-pupil residual is {leak_1000:.0f} nm at frame 1000. "
        + source(results, "pupil_rim")
    )


@table("gcvit_table1")
def gcvit_table1(results: Results) -> str:
    """The paper's Table 1 on our held-out set (noiseless and SNR 1.41), from ``benchctl evaluate``."""
    from benchctl.training.evaluation import markdown

    table = results["gcvit_evaluation"]["results"]
    shown = {**table, "snrs": [s for s in table["snrs"] if s in ("noiseless", "SNR 1.41")]}
    return markdown(shown).strip() + "\n\n" + source(results, "gcvit_evaluation")


@table("gcvit_table1_symmetry")
def gcvit_table1_symmetry(results: Results) -> str:
    """The shipped network alone and averaged over the pyramid's symmetries, on Table 1's samples."""
    from benchctl.training.evaluation import markdown

    table = results["gcvit_evaluation_symmetry"]["results"]
    shown = {**table, "snrs": [s for s in table["snrs"] if s in ("noiseless", "SNR 1.41")]}
    return markdown(shown).strip() + "\n\n" + source(results, "gcvit_evaluation_symmetry")


@table("gcvit_closed_loop")
def gcvit_closed_loop(results: Results) -> str:
    rows = []
    for r in results["gcvit_closed_loop"]["results"]:
        if r["part"] == "rate":
            continue
        rows.append(
            [
                r["part"],
                f"{r['d_over_r0']:g}",
                "—" if r["snr"] is None else f"{r['snr']:g}",
                r["label"],
                end_state(r["state"], r["frames_run"]),
                "—" if r["strehl_mean"] is None else strehl(r["strehl_mean"]),
                "—" if r["residual_nm_mean"] is None else f"{r['residual_nm_mean']:.0f}",
                "—" if r["residual_nm_last50"] is None else f"{r['residual_nm_last50']:.0f}",
                "—" if r["fitting_nm"] is None else f"{r['fitting_nm']:.0f}",
            ]
        )
    headers = ["case", "D/r0", "SNR", "estimator", "end", "SR closed", "residual nm", "last 50 frames nm", "fitting nm"]
    runs = results["gcvit_closed_loop"]["results"]
    loops = [r for r in runs if r["part"] != "rate"]
    commands = ", ".join(f"`{c}`" for c in dict.fromkeys(r["command"] for r in loops))
    frames = max(r["frames_run"] for r in loops)
    leaks = "/".join(sorted({_leak_text(r.get("leak", 0.0), r.get("leak_from_order", 1)) for r in loops}))
    # Runs measured before the setting existed ran each network alone.
    averaged = sorted({r.get("symmetry_average") or 1 for r in loops if r["reconstructor"] == "gcvit"})
    symmetries = "/".join(map(str, averaged))
    note = (
        f"Gain 0.5, leak {leaks}, every network's estimate averaged over {symmetries} of the pyramid's "
        f"symmetries (1: the network alone), {frames} frames a run (fewer where the divergence safety opened "
        "the loop), "
        "full-pupil residual (nm rms) over the closed frames; frozen: closed at frame 20, "
        f"sequences: the paper's wind, closed at frame 100. Source: `benchmarks/results/gcvit_closed_loop.json` "
        f"({commands})."
    )
    return markdown_table(headers, rows) + "\n\n" + note


@table("gcvit_rate")
def gcvit_rate(results: Results) -> str:
    rows = [r for r in results["gcvit_closed_loop"]["results"] if r["part"] == "rate"]
    by = {name: [r["loop_rate_hz"] for r in rows if r["label"] == name] for name in ("gcvit", "linear")}
    ratio = statistics.median(g / lin for g, lin in zip(by["gcvit"], by["linear"], strict=True))
    body = markdown_table(
        ["reconstructor", "frames/s with recording (each run)", "median"],
        [
            [name, ", ".join(f"{v:.0f}" for v in values), f"{statistics.median(values):.0f}"]
            for name, values in by.items()
        ],
    )
    # The rate rows are kept across runs of the other parts: cite the run that measured them.
    command = rows[0]["command"]
    cited = f"Source: `benchmarks/results/gcvit_closed_loop.json` (`{command}`)."
    return body + f"\n\nGCViT / linear, median of the pairs: {ratio:.2f}. " + cited


@table("main_command")
def main_command(results: Results) -> str:
    return _main_command_table(results, "main_command")


@table("main_command_previous")
def main_command_previous(results: Results) -> str:
    return _main_command_table(results, "main_command_previous")


def _leak_text(leak: float, from_order: int) -> str:
    """A leak per frame and the first radial order it acts on, as the tables write it."""
    return f"{leak:g}" if leak == 0 or from_order == 1 else f"{leak:g} from order {from_order}"


def _main_command_table(results: Results, stem: str) -> str:
    def nm(value: float | None) -> str:
        return "—" if value is None else f"{value:.0f}"

    def sr(value: float | None) -> str:
        return "—" if value is None else strehl(value)

    r = results[stem]
    rows = []
    for x in r["results"]:
        wind = "frozen" if x["wind_m_s"] == [0.0] else "5, 10 m/s"
        if x.get("snr") is not None:
            wind += f", SNR {x['snr']:g}"
        config = x.get("config", "sim")
        if x["leak"] is not None:
            leak = _leak_text(x["leak"], x.get("leak_from_order") or 1)
        elif config != "sim":
            leak = "0"
        else:  # the sim config's; tables measured before it was recorded had 0.01 on every mode
            leak = _leak_text(r["settings"].get("config_leak", 0.01), r["settings"].get("config_leak_from_order", 1))
        end = end_state(x["state"], x["frames_run"])
        # Tables measured before the setting existed ran the network alone.
        symmetries = x.get("symmetry_average", r["settings"].get("config_symmetry_average", 1))

        rows.append(
            [
                f"`{config}`, {x['reconstructor']}",
                f"{x['r0_cm']:g}",
                str(x["seed"]),
                wind,
                leak,
                str(symmetries) if x["reconstructor"] == "gcvit" and symmetries is not None else "—",
                end,
                sr(x["strehl_open"]),
                sr(x["strehl_closed"]),
                nm(x["residual_full_nm"]),
                nm(x["residual_full_last50_nm"]),
                nm(x["fitting_nm"]),
                nm(x["residual_inner_nm"]),
                nm(x["residual_ring_last50_nm"]),
                sr(x["marechal_full"]),
                sr(x["marechal_inner"]),
                sr(x["marechal_full_core"]),
            ]
        )
    headers = [
        "config, estimator",
        "r0 cm",
        "seed",
        "wind, noise",
        "leak",
        "symmetries",
        "end",
        "SR open",
        "SR closed",
        "full nm",
        "full nm, last 50 frames",
        "fitting nm",
        "inner nm",
        "ring nm, last 50 frames",
        "Maréchal full",
        "Maréchal inner",
        "Maréchal full × core",
    ]
    lam_nm = r["settings"]["wavelength_m"] * 1e9
    checkpoint = r["settings"].get("checkpoint")
    network = f"The `sim` rows' network: `--checkpoint {checkpoint}`. " if checkpoint else ""
    note = network + (
        "The packaged configs as a user gets them (gain 0.5, 1000 frames closed at frame 100), no recording; "
        "symmetries: the network's estimate averaged over that many of the pyramid's symmetries. "
        "Residuals: light-weighted rms, means over the closed frames; the ring (0.9 R < r < R) from the "
        "full and inner residuals and the flat pupil's light weights; Maréchal: exp(−(2πσ/λ)²) at "
        f"λ = {lam_nm:.0f} nm; × core: times the peak's loss to the phase varying inside each model pixel "
        "(the 209-mode fitting residual's coherence over the run's first screen). " + source(results, stem)
    )
    return markdown_table(headers, rows) + "\n\n" + note


@table("modal_leak")
def modal_leak(results: Results) -> str:
    r = results["modal_leak"]
    groups: dict[tuple[float, int], list[dict]] = {}
    for row in r["results"]:
        groups.setdefault((row["leak"], row["leak_from_order"]), []).append(row)
    rows = []
    for (leak, first), group in groups.items():

        def mean(key: str, runs: list[dict] = group) -> str:
            return f"{statistics.mean(g[key] for g in runs):.0f}"

        rows.append(
            [
                _leak_text(leak, first) if first > 1 else f"{leak:g} on every mode",
                " / ".join(f"{g['residual_nm']:.0f}" for g in group),
                mean("residual_last50_nm"),
                mean("fitting_nm"),
                mean("tip_tilt_nm"),
                mean("in_band_low_orders_nm"),
                mean("in_band_high_orders_nm"),
            ]
        )
    headers = [
        "leak",
        "residual nm, seed " + " / ".join(str(s) for s in r["settings"]["seeds"]),
        "last 50 frames nm",
        "fitting nm",
        "tip/tilt nm",
        "orders 1–3 nm",
        "orders 4–19 nm",
    ]
    note = (
        f"Frozen r0 = {r['settings']['r0_m'] * 100:g} cm, the `sim` bench and its GCViT, gain 0.5, "
        f"{r['settings']['frames']} frames closed at frame 100. Residual: full pupil, light-weighted, mean over the "
        "closed frames; the other columns are means over the seeds, the last three of the in-band residual's rms "
        "over the settled frames (from frame 150) in those radial orders. PNG: `benchmarks/results/modal_leak.png`. "
        + source(results, "modal_leak")
    )
    return markdown_table(headers, rows) + "\n\n" + note


@table("symmetry_average")
def symmetry_average(results: Results) -> str:
    r = results["symmetry_average"]
    latency = {(x["backend"], x["symmetries"]): x["latency_ms"] for x in r["results"] if x["part"] == "latency"}
    backends = list(dict.fromkeys(b for b, _ in latency))
    loops: dict[int, list[dict]] = {}
    for x in r["results"]:
        if x["part"] == "loop":
            loops.setdefault(x["symmetries"], []).append(x)
    rows = []
    for k in sorted({k for _, k in latency}):
        runs = loops.get(k, [])
        rows.append(
            [
                str(k),
                *(f"{latency[(b, k)]:.1f}" if (b, k) in latency else "—" for b in backends),
                " / ".join(f"{x['loop_rate_hz']:.0f}" for x in runs) or "—",
                " / ".join(str(x["dropped_frames"]) for x in runs) or "—",
                f"{runs[0]['residual_nm']:.1f} ({strehl(runs[0]['strehl'])})" if runs else "—",
            ]
        )
    headers = [
        "symmetries K",
        *(f"batch-1 ms, {b}" for b in backends),
        "loop frames/s with recording, passes",
        "dropped frames",
        "r0 6 cm residual nm (SR)",
    ]
    note = (
        "The shipped GCViT through the loop's estimator on one thread; the loop is `benchctl close-loop --r0 6cm "
        f"--symmetry-average K` on the `sim` bench, {r['settings']['frames']} frames, recording on, the K in turn "
        "and in reverse on the next pass. " + source(results, "symmetry_average")
    )
    return markdown_table(headers, rows) + "\n\n" + note


@table("gcvit_loop_stall")
def gcvit_loop_stall(results: Results) -> str:
    r = results["gcvit_loop_stall"]["results"]
    twin, frame, gains = r["twin"], r["generator_frame"], r["twin"]["fitted_gain"]
    per_mode = ["loop", "open nm/mode", "settled nm/mode", "settled j2-11 nm/mode", "estimate nm/mode"]
    rows = [
        [
            "twin",
            sig(twin["open_loop_nm_per_mode"]),
            sig(twin["settled_nm_per_mode"]),
            sig(twin["settled_j2_11_nm_per_mode"]),
            sig(twin["settled_estimate_nm_per_mode"]),
        ]
    ]
    for loops in r["generator_loops"]:
        what = f"generator, {loops['label']} (median of {loops['loops']}, leak {loops['leak']:g})"
        keys = ("open_loop_nm_per_mode", "settled_nm_per_mode", "settled_j2_11_nm_per_mode")
        rows.append([what, *(sig(loops[k][1]) for k in keys), sig(loops["settled_estimate_nm_per_mode"][1])])
    parts = ("all_open", "all_settled", "j2_11_open", "j2_11_settled")
    gain_rows = [
        [name, *(fixed(gains[f"{key}_{part}"], 3) for part in parts)]
        for name, key in (("gcvit", "gcvit"), ("linear 0 λ/D", "linear"))
    ]
    note = (
        f"Settled: mean of the last frames of {twin['frames_run']}, frozen D/r0 {twin['d_over_r0']:g}, gain "
        f"{twin['gain']:g}, leak {twin['leak']:g} (its fixed point: an estimate of "
        f"{sig(twin['leak_equilibrium_estimate_nm_per_mode'])} nm/mode). The twin's last frame through the "
        f"training generator: network inputs {percent(frame['input_relative_difference'])} apart, estimates "
        f"{sig(frame['estimate_difference_nm_per_mode'])} nm/mode apart on a residual of "
        f"{sig(frame['truth_nm_per_mode'])} nm/mode. " + source(results, "gcvit_loop_stall")
    )
    modal = r["modal_gain"]
    states = (("settled", "settled"), ("fitting", "at the fitting residual"))

    def gain(value: float) -> str:
        return fixed(value if abs(value) >= 5e-3 else 0.0, 2)  # 0.00, not −0.00

    modal_rows = [
        [
            f"{band} (j {lo}–{hi})",
            *(gain(modal["by_band"][state][name][band]) for name in ("gcvit", "linear") for state, _ in states),
            *(sig(modal["estimate_nm"]["fitting"][name][band]) for name in ("gcvit", "linear")),
        ]
        for band, (lo, hi) in modal["bands"].items()
    ]
    modal_headers = [
        "radial order",
        *(f"{name}, {label}" for name in ("gcvit", "linear 0 λ/D") for _, label in states),
        *(f"{name}'s estimate of the fitting residual, nm/mode" for name in ("gcvit", "linear")),
    ]
    modal_note = (
        f"Small-signal gain per mode, (e_j(φ + δ m_j) − e_j(φ − δ m_j)) / 2δ with δ = {modal['delta_rad']:g} rad, "
        f"mean over the band's modes and {modal['screens']} of the generator's settled loops at r0 = 6 cm "
        "(settled) and the same screens with their 209 modes removed (at the fitting residual, where the "
        "true in-band residual is 0: what an estimator reads there is aliasing and crosstalk); linear: the "
        "push-pull matrix of the same optics, calibrated at a flat wavefront. PNG: "
        "`benchmarks/results/gcvit_loop_stall_gain.png`."
    )
    return (
        markdown_table(per_mode, rows)
        + "\n\n"
        + markdown_table(
            ["fitted gain (estimate on true residual)", "209 modes, open", "settled", "j2-11, open", "settled"],
            gain_rows,
        )
        + "\n\n"
        + markdown_table(modal_headers, modal_rows)
        + "\n\n"
        + modal_note
        + " "
        + note
    )


def count(n: int) -> str:
    return f"{n:,}".replace(",", " ")


@table("cnn_baseline")
def cnn_baseline(results: Results) -> str:
    r = results["cnn_baseline"]["results"]
    bins = ("7.5_15", "15_30", "30_75", "75_150.1")
    budget = markdown_table(
        [
            "budget",
            "model (validation)",
            "samples seen",
            "all D/r0",
            *(f"D/r0 {b.replace('_', '-').removesuffix('.1')}" for b in bins),
        ],
        [
            [count(row["budget"]), row["model"], count(row["samples_seen"]), fixed(row["val_error_nm"], 1)]
            + [fixed(row[f"val_error_nm_dr0_{b}"], 1) for b in bins]
            for row in r["budgets"]
        ],
    )
    heldout = markdown_table(
        ["model (held-out, noiseless)", "all D/r0", "border (r > 0.9 R)", "inner", "border / inner"],
        [
            [
                row["model"],
                fixed(row["all_nm"], 1),
                sig(row["border_nm"]),
                sig(row["inner_nm"]),
                fixed(row["border_over_inner"], 2),
            ]
            for row in r["heldout"]
        ],
    )
    note = (
        "All D/r0: per-mode error, nm; border and inner: the wavefront error's rms over the samples and the "
        "pixels there, nm. " + source(results, "cnn_baseline")
    )
    return budget + "\n\n" + heldout + "\n\n" + note


@table("live_cost")
def live_cost(results: Results) -> str:
    data = results["closed_loop_live"]
    off, on = (next(r for r in data["results"] if r["live"] is live) for live in (False, True))
    load = data["machine"].get("load_average_1_5_15_min")
    rows = [
        [
            "on" if row["live"] else "off",
            ", ".join(f"{v:.0f}" for v in row["rate_hz_runs"]),
            f"{statistics.median(row['rate_hz_runs']):.0f}",
            fixed(row["writer_cpu_ms_per_frame"], 2),
        ]
        for row in (off, on)
    ]
    pairs = ", ".join(percent(c, 0) for c in on["live_cost_runs"])
    note = (
        f"Live cost, the median of {len(on['live_cost_runs'])} adjacent pairs: {percent(on['live_cost'])} "
        f"(pairs {pairs}); load average at the start {load[0]:g}. " + source(results, "closed_loop_live")
    )
    return (
        markdown_table(["live view", "frames/s with recording (each run)", "median", "writer CPU ms/frame"], rows)
        + "\n\n"
        + note
    )


@table("inference")
def inference(results: Results) -> str:
    rows = [
        [
            r["preset"],
            r["network"],
            f"{r['parameters_m']:.2f} M",
            r["backend"],
            r.get("device", "cpu"),
            str(r["threads"]),
            sig(r["latency_ms"]),
            f"{r['speedup_vs_eager']:.2f}×",
            f"{r['throughput_per_s']:.0f}",
            f"{r['agrees']:.0e}",
        ]
        for r in results["inference"]["results"]
    ]
    headers = [
        "preset",
        "network",
        "params",
        "backend",
        "device",
        "threads",
        "batch-1 ms",
        "vs eager",
        "batch-64 /s",
        "rms diff",
    ]
    return markdown_table(headers, rows) + "\n\n" + source(results, "inference")


@table("training_throughput")
def training_throughput(results: Results) -> str:
    rows = [
        [
            r["preset"],
            r["network"],
            r["kind"],
            r["device"],
            str(r["batch"]),
            sig(r["data_ms"]),
            sig(r["step_ms"]),
            sig(r["samples_per_s"]),
            f"{r['data_share']:.0%}",
        ]
        for r in results["training_throughput"]["results"]
    ]
    headers = ["preset", "network", "batches", "device", "batch", "data ms", "step ms", "samples/s", "data share"]
    return markdown_table(headers, rows) + "\n\n" + source(results, "training_throughput")


# -- the README ---------------------------------------------------------------------------------
@table("turbulence")
def turbulence(results: Results) -> str:
    r = results["turbulence"]["results"]
    timing = markdown_table(
        ["code", "wind", "CPU ms/frame", "wall ms/frame"],
        [
            [t["code"], t["wind"], fixed(t["cpu_ms_per_frame"], 2), fixed(t["wall_ms_per_frame"], 2)]
            for t in r["timings"]
        ],
    )
    memory = markdown_table(
        ["frames", "traced peak MiB", "screen buffers MiB"],
        [[f"{m['frames']:,}", fixed(m["traced_peak_mib"], 2), fixed(m["screen_buffers_mib"], 2)] for m in r["memory"]],
    )
    load = results["turbulence"]["machine"]["load_average_1_5_15_min"]
    note = (
        "128 px screens onto the 128 px command grid, frames in order past the first 1100; CPU time beside wall "
        f"time, the machine shared (load average {load[0]:g} on 2 cores during the run)."
    )
    return timing + "\n\n" + memory + "\n\n" + note + " " + source(results, "turbulence")


@table("error_budget")
def error_budget(results: Results) -> str:
    terms = [t for t in results["error_budget"]["results"]["terms"] if t["term_nm"] is not None]
    d_values = sorted({t["d_over_r0"] for t in terms})
    # Rows in the benchmark's own order (fitting, servo-lag, noise, estimation), taken from the
    # D/r0 that has the most terms.
    fullest = max(d_values, key=lambda d: sum(t["d_over_r0"] == d for t in terms))
    names = [t["term"] for t in terms if t["d_over_r0"] == fullest]
    names += [n for n in dict.fromkeys(t["term"] for t in terms) if n not in names]
    cell = {(t["term"], t["d_over_r0"]): t for t in terms}

    def text(t: dict[str, Any] | None) -> str:
        if t is None:
            return ""
        diverged = ", diverged" if t["state"] == "diverged" else ""
        sr = "" if t["run_strehl"] is None else f" ({strehl(t['run_strehl'])}{diverged})"
        return f"{t['term_nm']:.0f}{sr}"

    rows = [[name] + [text(cell.get((name, d))) for d in d_values] for name in names]
    frames = results["error_budget"]["settings"]["budget_frames"]
    note = (
        f"Each cell: the term in nm of wavefront (σ_term² = σ_run² − σ_reference², means over frames "
        f"100-{frames}) and, in brackets, the mean SR of the run that carries it. The runs come from "
        "several invocations (parts); each run's settings are in the JSON (`runs`)."
    )
    return (
        markdown_table(["term"] + [f"D/r0 = {d:g}" for d in d_values], rows)
        + "\n\n"
        + note
        + " "
        + source(results, "error_budget")
    )


@table("bench_ceiling")
def bench_ceiling(results: Results) -> str:
    bench = results["error_budget"]["results"]["bench"]
    scales = [k for k in bench[0] if k.startswith("truth_sr_x")]
    rows = [
        [f"{b['r0_cm']:g}", f"{b['d_over_r0']:g}", strehl(b["paper_gcvit_sr"])]
        + [strehl(b[k]) if b[k] is not None else "" for k in scales]
        for b in bench
    ]
    headers = ["r0 cm", "D/r0", "paper's bench, GCViT"] + [f"truth, wind × {k[len('truth_sr_x') :]}" for k in scales]
    return markdown_table(headers, rows) + "\n\n" + source(results, "error_budget")


def load_results(directory: Path = RESULTS_DIR) -> dict[str, dict[str, Any]]:
    return {path.stem: json.loads(path.read_text()) for path in sorted(directory.glob("*.json"))}


def _generate(name: str, results: Results, indent: str) -> list[str]:
    if name not in TABLES:
        raise TableError(f"no table {name!r} in benchmarks/readme_tables.py (have {', '.join(TABLES)})")
    try:
        body = TABLES[name](results).strip("\n")
    except KeyError as exc:
        raise TableError(f"table {name!r}: {exc} missing from benchmarks/results") from exc
    return [f"{indent}{line}".rstrip() + "\n" for line in body.split("\n")]


@table("soak")
def soak(results: Results) -> str:
    data = results["soak"]["results"]
    totals, settings = data["totals"], results["soak"]["settings"]
    kinds = sorted(set(totals["faults_injected"]) | set(totals["faults_reported"]))
    faults = markdown_table(
        ["fault", "injected", "reported"],
        [[k, str(totals["faults_injected"].get(k, 0)), str(totals["faults_reported"].get(k, 0))] for k in kinds],
    )
    rates = [w["rate_hz"] for w in data["windows"] if w["rate_hz"]]
    p99 = [w["latency_ms_p99"] for w in data["windows"]]
    growth = data["memory_growth_mib"]
    loop_rss = [m["loop_rss_mib"] for m in data["memory"] if m["loop_rss_mib"]]
    writer_rss = [m["writer_rss_mib"] for m in data["memory"] if m["writer_rss_mib"]]
    ended: dict[str, int] = {}
    for session in data["sessions"]:
        ended[session["state"]] = ended.get(session["state"], 0) + 1
    states = ", ".join(f"{n} {state}" for state, n in sorted(ended.items()))
    partial = (
        ""
        if data.get("complete", True)
        else f" (partial: the soak asked for {settings['frames']} frames and was stopped after these)"
    )
    lines = [
        f"{totals['frames_produced']} frames{partial} in {totals['sessions']} sessions "
        f"({totals['sessions_ended_by_slm_fault']} ended by an SLM write error or disconnect, each followed by a "
        f"fresh session: the reconnect; {states}); {totals['telemetry_recorded']} frames recorded, "
        f"{totals['wfs_images_recorded']} WFS images recorded of {totals['wfs_images_expected']} expected "
        f"(frames less timed-out and stuck ones), {totals['recorder_dropped_messages']} messages dropped by the "
        f"recorder.",
        "",
        faults,
        "",
        f"Loop rate per {settings['window']} frames {min(rates):.0f}–{max(rates):.0f} frames/s (median "
        f"{statistics.median(rates):.0f}), latency p99 {min(p99):.1f}–{max(p99):.1f} ms; resident memory "
        f"of the loop process {min(loop_rss):.0f}–{max(loop_rss):.0f} MiB (growth from the second to the last "
        f"quarter {growth['loop']:+.1f} MiB), of the recording writer {min(writer_rss):.0f}–{max(writer_rss):.0f} "
        f"MiB ({growth['writer']:+.1f} MiB). " + source(results, "soak"),
    ]
    return "\n".join(lines)


@table("crash")
def crash(results: Results) -> str:
    runs = (
        results["crash"]["results"]["runs"]
        if isinstance(results["crash"]["results"], dict)
        else results["crash"]["results"]
    )
    rows = []
    for way in dict.fromkeys(r["way"] for r in runs):
        mine = [r for r in runs if r["way"] == way]
        rows.append(
            [
                way,
                str(len(mine)),
                ", ".join(str(r["frames_finished"]) for r in mine),
                str(sum(r["lost"] for r in mine)),
                f"{sum(bool(r['finalised']) for r in mine)} of {len(mine)}",
                ", ".join(sorted({str(r["end_state"] or "none (cut short)") for r in mine})),
            ]
        )
    return (
        markdown_table(["ended by", "runs", "frames run", "frames lost", "finalised", "end state"], rows)
        + "\n\n"
        + source(results, "crash")
    )


def render(readme: str, results: Results) -> str:
    """``readme`` with every marked block regenerated. A marker is a line of its own (indented
    inside a list item, the block is indented alike); raises TableError on an unknown name,
    an unclosed or unopened block, or a results file a table needs but does not find."""
    out: list[str] = []
    open_at: int | None = None
    for number, line in enumerate(readme.splitlines(keepends=True), 1):
        opening, closing = _OPEN.fullmatch(line.rstrip("\n")), _CLOSE.fullmatch(line.rstrip("\n"))
        if open_at is None:
            if closing:
                raise TableError(f"README line {number}: '<!-- /table -->' without an opening marker")
            out.append(line)
            if opening:
                open_at = number
                out += _generate(opening["name"], results, opening["indent"])
        elif opening:
            raise TableError(f"README line {number}: a table opens inside the one opened at line {open_at}")
        elif closing:
            out.append(line)
            open_at = None
    if open_at is not None:
        raise TableError(f"README line {open_at}: the table opened here is never closed ('<!-- /table -->')")
    return "".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 with a diff if the README is not up to date")
    parser.add_argument("--readme", type=Path, default=README)
    parser.add_argument("--results", type=Path, default=RESULTS_DIR, help="directory of the benchmarks' JSON")
    args = parser.parse_args(argv)
    current = args.readme.read_text()
    try:
        wanted = render(current, load_results(args.results))
    except TableError as exc:
        print(f"readme_tables: error: {exc}", file=sys.stderr)
        return 2
    if wanted == current:
        print(f"{args.readme}: tables up to date")
        return 0
    if args.check:
        diff = difflib.unified_diff(current.splitlines(True), wanted.splitlines(True), "README.md", "generated")
        sys.stdout.writelines(diff)
        print(f"{args.readme}: tables differ from benchmarks/results; run python benchmarks/readme_tables.py")
        return 1
    args.readme.write_text(wanted)
    print(f"{args.readme}: tables regenerated")
    return 0


if __name__ == "__main__":
    sys.exit(main())
