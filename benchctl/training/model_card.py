"""The model card of a shipped network, written from its checkpoint and its evaluation JSON
(no figure typed by hand): what it is, the exact training command, wall time, machine,
samples seen, and its measured Table 1.

    python -m benchctl.training.model_card MODEL.safetensors EVALUATION.json --command "..." > CARD.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchctl.networks.checkpoint import read_metadata
from benchctl.training.evaluation import markdown


def model_card(model: Path, evaluation: dict, command: str, machine: str) -> str:
    meta = read_metadata(model)
    optics = meta["optics"]
    lines = [
        f"# {model.name}",
        "",
        f"{meta['architecture']} estimator of the {optics['preset']} preset's non-modulated PyWFS"
        if not optics["modulation_lambda_over_d"]
        else f"{meta['architecture']} estimator at modulation {optics['modulation_lambda_over_d']:g} λ/D",
        f"({meta['config']['n_outputs']} Noll modes j = 2…{meta['config']['n_outputs'] + 1}, rad rms at "
        f"{optics['wavelength_m'] * 1e9:.0f} nm; input: the normalised {meta['input']['frame_px']} px frame "
        f"zero-padded to {meta['input']['input_px']} px). Optics hash `{meta['optics_hash']}`; weights "
        f"{meta.get('weights_dtype', 'float32')}.",
        "",
        "## Training",
        "",
        f"- command: `{command}`",
        f"- machine: {machine}",
    ]
    if meta.get("interpolation"):
        a = meta["interpolation"]["trained_weight"]
        lines.append(
            f"- weights: {1 - a:g} × those it was initialised from + {a:g} × those this run trained "
            "(`--interpolate`, weight-space ensembling)"
        )
    runs = _lineage(meta)
    total_s = sum(run.get("elapsed_s") or 0 for run in runs)
    total_samples = sum(run.get("samples_seen") or 0 for run in runs)
    lines.append(f"- wall time in training steps: {total_s / 3600:.2f} h; samples seen: {total_samples}")
    for i, run in enumerate(runs):
        head = "this run" if i == 0 else f"initialised from {runs[i - 1]['initialised_from']['path']}"
        lines.append(
            f"- {head}: {(run.get('elapsed_s') or 0) / 3600:.2f} h, {run.get('samples_seen')} samples, stages run "
            f"{', '.join(run.get('stages_run') or []) or 'none complete'}; stages (loss, peak lr, samples, "
            "r0 range m, SNR):"
        )
        lines += [f"  - {_stage_line(s)}" for s in run["recipe"]["stages"]]
    lines += ["", "## Evaluation (`benchctl evaluate`, held-out set)", "", markdown(evaluation)]
    return "\n".join(lines) + "\n"


def _lineage(meta: dict) -> list[dict]:
    """This run's metadata, then that of the run it was initialised from, and so on back."""
    runs, run = [meta], meta
    while run.get("initialised_from"):
        parent = run["initialised_from"]
        run = {**parent, "initialised_from": parent.get("before")}
        runs.append(run)
    return runs


def _stage_line(s: dict) -> str:
    r = s["ranges"]
    snr = f"{r['snr_min']:g}-{r['snr_max']:g}" if r["snr_min"] is not None else "noiseless"
    line = f"{s['name']}: {s['loss']}, {s['lr']:g}, {s['samples']}, {r['r0_min_m']:g}-{r['r0_max_m']:g}, {snr}"
    if s["closed_loop"] and s.get("loop_pool"):
        wind = s.get("loop_wind_m_s")
        loop = [f"gain {s['loop_gain']:g}"]
        if s.get("loop_leak"):
            first = s.get("loop_leak_from_order", 1)
            loop.append(f"leak {s['loop_leak']:g}" + (f" from radial order {first}" if first > 1 else ""))
        if s.get("loop_symmetry_average", 1) > 1:
            loop.append(f"the estimate averaged over {s['loop_symmetry_average']} symmetries")
        if wind:
            share = s.get("loop_wind_fraction", 1.0)
            loop.append(
                f"wind {','.join(f'{v:g}' for v in wind)} m/s at {s['loop_rate_hz']:g} Hz"
                + (f" in {share:.0%} of them" if share < 1 else "")
            )
        loop.append(f"each renewed after 1-{s['loop_lifetime']} frames")
        line += f", on {s['loop_pool']} {'' if wind else 'frozen '}loops run by the network itself ({', '.join(loop)})"
        if s.get("open_loop_fraction"):
            line += f", {s['open_loop_fraction']:.0%} of each batch fresh open-loop frames"
    elif s["closed_loop"]:
        line += ", on residuals after its own correction"
        if s.get("residual_scale_min", 1.0) < 1:
            line += f", in-band error scaled by {s['residual_scale_min']:g}-1 (log-uniform)"
        if s.get("open_loop_fraction"):
            line += f", {s['open_loop_fraction']:.0%} uncorrected"
        if s.get("independent_error_fraction"):
            line += f", {s['independent_error_fraction']:.0%} with an independent screen's modes as the error"
    if s.get("mode_weight_power"):
        line += f", each mode's error weighted by its rms^-{s['mode_weight_power']:g}"
    return line


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="write a model card from a checkpoint and its evaluation")
    parser.add_argument("model", type=Path)
    parser.add_argument("evaluation", type=Path)
    parser.add_argument("--command", required=True)
    parser.add_argument("--machine", required=True)
    args = parser.parse_args(argv)
    sys.stdout.write(model_card(args.model, json.loads(args.evaluation.read_text()), args.command, args.machine))
    return 0


if __name__ == "__main__":
    sys.exit(main())
