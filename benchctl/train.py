"""``benchctl train``: the network estimator's training (the paper's curriculum), resumable.

Rerunning the same command on the same ``--out`` folder resumes from its saved state; a
folder copied to another machine resumes there. ``torchrun --nproc-per-node N -m benchctl
train ...`` trains on N processes (NCCL on GPUs, gloo on CPU).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchctl.close_loop import wind_speeds
from benchctl.optics.units import argparse_type, parse_frequency_hz, parse_length_m

DEFAULT_ARCHITECTURE = {"compact": "gcvit-narrow", "paper": "gcvit-xxtiny"}


def _integer(text: str) -> int:
    """A whole number, written 100000 or 1e5; 1.7 is refused rather than cut to 1."""
    value = float(text)
    if not value.is_integer():
        raise ValueError(text)
    return int(value)


def _range_of(parse_end):
    """A parser of ``MIN:MAX``, each end read by ``parse_end``."""

    def parse(text: str) -> tuple[float, float]:
        lo, colon, hi = text.partition(":")
        if not colon:
            raise ValueError(text)
        return parse_end(lo), parse_end(hi)

    return parse


_range = _range_of(float)
# Each end of an r0 range as close-loop's --r0 reads it: 5cm, 0.05; a bare 5 is a forgotten unit.
_length_range = _range_of(argparse_type(parse_length_m, positive=True, bare_max=1.0))


def _pairs(parse_value, form: str):
    """An argparse type for ``STAGE=VALUE``: (stage, parse_value(VALUE)), one usage line on bad input."""

    def parse(text: str):
        key, sep, value = text.partition("=")
        try:
            if not sep:
                raise ValueError(text)
            return key, parse_value(value)
        except (ValueError, OverflowError):
            raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}") from None
        except argparse.ArgumentTypeError as exc:  # a unit parser's own reason
            raise argparse.ArgumentTypeError(f"expected {form}, got {text!r}: {exc}") from None

    return parse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from benchctl.networks.estimator_net import ARCHITECTURES

    parser.add_argument(
        "--preset", choices=("compact", "paper"), default="compact", help="model optics (default compact)"
    )
    parser.add_argument(
        "--model", choices=ARCHITECTURES, help="architecture (default: gcvit-narrow on compact, gcvit-xxtiny on paper)"
    )
    parser.add_argument(
        "--modulation",
        type=float,
        default=0.0,
        metavar="LAMBDA/D",
        help="PyWFS modulation radius the network is for, λ/D (default 0: the bench's sensor)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        help="run folder (default benchctl-data/models/<preset>-<model>); an existing run there is resumed",
    )
    parser.add_argument("--samples", type=int, default=200_000, help="samples per stage (default 200000)")
    parser.add_argument(
        "--stage-samples",
        type=_pairs(_integer, "STAGE=N (e.g. 1=400000)"),
        action="append",
        default=[],
        metavar="STAGE=N",
        help="samples of one stage (name or 1-4), e.g. 1=400000",
    )
    parser.add_argument(
        "--lr",
        type=_pairs(float, "STAGE=LR (e.g. 2=2e-4)"),
        action="append",
        default=[],
        metavar="STAGE=LR",
        help="peak learning rate of one stage (defaults: the paper's 1e-5, 1e-6, 1e-6, 1e-6)",
    )
    parser.add_argument("--stages", nargs="+", metavar="STAGE", help="run only these stages (names or 1-4)")
    parser.add_argument(
        "--snr",
        type=_pairs(_range, "STAGE=MIN:MAX (e.g. closed-loop=0.7:7)"),
        action="append",
        default=[],
        metavar="STAGE=MIN:MAX",
        help="draw one stage's frames with photon noise at an SNR uniform in MIN..MAX (the paper's definition; "
        "default: the noise stage 0.7:7, the others noiseless), e.g. closed-loop=0.7:7",
    )
    parser.add_argument(
        "--r0",
        type=_pairs(_length_range, "STAGE=MIN:MAX (e.g. closed-loop=5cm:7.5cm)"),
        action="append",
        default=[],
        metavar="STAGE=MIN:MAX",
        help="draw one stage's r0 (at 550 nm) uniform in MIN..MAX (default: the paper's, 1-6 cm for "
        "open-loop-strong, 1-20 cm for the others), e.g. closed-loop=5cm:7.5cm",
    )
    parser.add_argument(
        "--residual-scale-min",
        type=float,
        metavar="S",
        help="closed-loop stages: keep s·(in-band error), s log-uniform in [S, 1] (default 1: one correction)",
    )
    parser.add_argument(
        "--open-loop-fraction",
        type=float,
        metavar="F",
        help="closed-loop stages: this fraction of samples uncorrected; with --loop-pool, of each batch fresh "
        "open-loop frames beside the pool's (default 0)",
    )
    parser.add_argument(
        "--independent-error-fraction",
        type=float,
        metavar="F",
        help="closed-loop stages: this fraction of samples with another screen's modes as the in-band error",
    )
    parser.add_argument(
        "--loop-pool",
        type=int,
        metavar="N",
        help="closed-loop stages: train on N frozen loops run by the network itself (default 0: off)",
    )
    parser.add_argument(
        "--loop-lifetime",
        type=int,
        metavar="FRAMES",
        help="with --loop-pool: a loop lives 1..FRAMES of its frames, then a fresh screen (default 40)",
    )
    parser.add_argument(
        "--loop-leak",
        type=float,
        metavar="LEAK",
        help="with --loop-pool: the pool loops' integrator leak per frame, as the loop's loop.leak "
        "(default 0); a leaky loop settles later and elsewhere, so give it a --loop-lifetime to get there",
    )
    parser.add_argument(
        "--loop-leak-from-order",
        type=int,
        metavar="N",
        help="with --loop-leak: the leak acts on radial orders N and above only, as the loop's "
        "loop.leak_from_order (default 1: every mode)",
    )
    parser.add_argument(
        "--loop-symmetry-average",
        type=int,
        metavar="K",
        help="with --loop-pool: the pool loops average the network's estimate over K of the pyramid's "
        "symmetries (1, 2, 4 or 8), as the loop's loop.reconstructor.symmetry_average (default 1: the network alone)",
    )
    parser.add_argument(
        "--loop-wind",
        type=wind_speeds,
        metavar="SPEEDS",
        help="with --loop-pool: the pool loops' turbulence moves, one or two frozen-flow layers at these "
        "speeds (e.g. 5,10m/s, the sim bench's), each toward a random direction (default 0: frozen)",
    )
    parser.add_argument(
        "--loop-wind-fraction",
        type=float,
        metavar="F",
        help="with --loop-wind: this fraction of the pool's loops moves, the others are frozen (default 1)",
    )
    parser.add_argument(
        "--loop-rate",
        type=argparse_type(parse_frequency_hz, positive=True),
        metavar="RATE",
        help="with --loop-wind: the pool loops' frame rate (default 250Hz, the sim bench's)",
    )
    parser.add_argument(
        "--mode-weighting",
        type=float,
        metavar="P",
        help="weight each mode's error in the loss by its rms^-P over the full range (default 0: the paper's "
        "loss on rad; 1: on whitened coefficients, every mode alike)",
    )
    parser.add_argument(
        "--init-from",
        type=Path,
        metavar="FILE",
        help="start a new run from this model's (or training state's) weights, same architecture and optics",
    )
    parser.add_argument(
        "--interpolate",
        type=float,
        metavar="A",
        help="with --init-from: export (1 - A) x its weights + A x the trained ones, A in (0, 1) "
        "(weight-space ensembling, WiSE-FT); the state keeps the trained weights",
    )
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto", help="auto (a GPU where there is one), cpu, cuda, cuda:1 ...")
    parser.add_argument("--threads", type=int, help="CPU threads for torch (default: torch's choice)")
    parser.add_argument("--max-minutes", type=float, help="stop (saving the state) after this much wall time")
    parser.add_argument("--checkpoint-minutes", type=float, default=10.0, help="save the state this often (default 10)")
    parser.add_argument("--full-precision", action="store_true", help="export float32 weights (default float16)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def recipe_from_args(args: argparse.Namespace):
    from benchctl.training.recipe import paper_recipe, with_overrides

    if args.samples < 1 or args.batch_size < 1:
        raise ValueError("--samples and --batch-size must be positive")
    recipe = paper_recipe(args.samples, args.batch_size, args.seed)
    return with_overrides(
        recipe,
        lr=dict(args.lr),
        samples=dict(args.stage_samples),
        only=tuple(args.stages) if args.stages else None,
        residual_scale_min=args.residual_scale_min,
        open_loop_fraction=args.open_loop_fraction,
        independent_error_fraction=args.independent_error_fraction,
        loop_pool=args.loop_pool,
        loop_lifetime=args.loop_lifetime,
        loop_leak=args.loop_leak,
        loop_leak_from_order=args.loop_leak_from_order,
        loop_symmetry_average=args.loop_symmetry_average,
        loop_wind_m_s=args.loop_wind,
        loop_rate_hz=args.loop_rate,
        loop_wind_fraction=args.loop_wind_fraction,
        snr=dict(args.snr),
        r0=dict(args.r0),
        mode_weight_power=args.mode_weighting,
    )


def run(args: argparse.Namespace) -> int:
    import torch

    from benchctl.networks.optics_spec import OpticsSpec
    from benchctl.optics.presets import get_preset
    from benchctl.training.trainer import Trainer

    if args.threads:
        torch.set_num_threads(args.threads)
    architecture = args.model or DEFAULT_ARCHITECTURE[args.preset]
    recipe = recipe_from_args(args)
    out = args.out or Path.cwd() / "benchctl-data" / "models" / f"{args.preset}-{architecture}"
    spec = OpticsSpec(preset=args.preset, modulation_lambda_over_d=args.modulation)
    trainer = Trainer(
        out,
        spec,
        recipe,
        architecture,
        get_preset(args.preset).network_input_px,
        device=args.device,
        log=lambda line: print(line, file=sys.stderr),
        checkpoint_every_s=args.checkpoint_minutes * 60,
        half_export=not args.full_precision,
        init_from=args.init_from,
        interpolate=args.interpolate,
    )
    try:
        validation = trainer.run(
            progress=not args.no_progress and sys.stderr.isatty(),
            max_wall_s=args.max_minutes * 60 if args.max_minutes else None,
        )
    except KeyboardInterrupt as exc:  # the trainer saved its state before passing it on
        import signal

        from benchctl.loop.stop import exit_status

        signum = signal.Signals(getattr(exc, "signum", signal.SIGINT))
        saved = (
            f"its state is saved in {out}: rerun the same command to resume"
            if trainer.state_path.is_file()
            else "it stopped before its first step; nothing was saved"
        )
        print(f"benchctl: train stopped by {signum.name}; {saved}", file=sys.stderr)
        return exit_status(signum)
    if validation:
        print(f"validation per-mode error {validation['val_error_nm']:.1f} nm; model: {out / 'model.safetensors'}")
    return 0
