"""The training curriculum: the paper's stages as the default recipe, every number overridable.

Weinberger et al. (2024, sec. 2-3): stage 1 MAE at lr 1e-5 on D/r0 25–150 (r0 1–6 cm at
D = 1.5 m); stage 2 MSE at lr 1e-6 on the full range (r0 1–20 cm); closed-loop retraining on
residual phases passed through the PyWFS again, MAE at lr 1e-6; noise retraining over SNR
0.7–7. The paper does not give its noise stage's loss and rate: MAE at 1e-6 here, like its
other retraining stage.
"""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, field, fields, replace

from benchctl.networks.symmetry import SYMMETRY_SETS
from benchctl.training.generator import SampleRange

STAGE_NAMES = ("open-loop-strong", "open-loop-full", "closed-loop", "noise")


@dataclass(frozen=True)
class Stage:
    """One stage: ``loss`` mae | mse, peak learning rate, samples to draw, draw ranges;
    ``closed_loop``: train on residuals after the current network's own correction.

    A converging loop leaves ever less of the in-band error: with ``residual_scale_min`` < 1
    the closed-loop sample keeps the scale s of the network's in-band error, s log-uniform in
    [residual_scale_min, 1] (1: the paper's one correction), down to a residual that is the
    uncorrectable high orders alone; ``open_loop_fraction`` of the samples keep the
    uncorrected phase (the frame at which the loop closes); ``independent_error_fraction`` of
    them take, in place of the network's own error, the in-band part of an independent screen
    (scaled the same way): a loop's residual is also what its lag and gain leave, weighted to
    the low orders as turbulence is, not only what the network misreads.

    ``loop_pool`` > 0 replaces those draws with that many frozen-turbulence loops run by the
    network being trained (integrator gain ``loop_gain``, leak ``loop_leak`` per frame on the radial
    orders from ``loop_leak_from_order`` up, as the loop's controller; its estimate averaged over
    ``loop_symmetry_average`` of the pyramid's symmetries, as loop.reconstructor.symmetry_average;
    with ``loop_wind_m_s`` the
    turbulence of ``loop_wind_fraction`` of them
    moves, the others' stays frozen: one or two frozen-flow layers at those speeds, each toward
    a random direction, a frame every 1/``loop_rate_hz``, as the bench's sequences): each batch
    advances the next batch-size of them by one frame and trains on the frames they show, so the network learns
    the residuals its own loop converges to — the states where it reads no error although
    some is left. A loop is replaced by a fresh screen after a lifetime drawn uniformly in
    1 … ``loop_lifetime`` of its frames (its first frame is an open-loop sample). There
    ``open_loop_fraction`` is the share of each batch that is fresh open-loop frames over the
    stage's ranges, the rest the pool's.

    ``mode_weight_power`` p weights each mode's error in the loss by σ_j^−p (σ_j the mode's rms
    over the full-range distribution, the network's output scale; weights of mean 1): p = 0 is
    the paper's loss on coefficients in rad, where a radial order-19 mode (σ ≈ 130× below tilt's)
    barely moves the shared features; p = 1 is the loss on whitened coefficients."""

    name: str
    loss: str
    lr: float
    samples: int
    ranges: SampleRange
    closed_loop: bool = False
    residual_scale_min: float = 1.0
    open_loop_fraction: float = 0.0
    independent_error_fraction: float = 0.0
    loop_pool: int = 0
    loop_gain: float = 0.5
    loop_lifetime: int = 40
    loop_leak: float = 0.0
    loop_leak_from_order: int = 1
    loop_symmetry_average: int = 1
    loop_wind_m_s: tuple[float, ...] = ()
    loop_rate_hz: float = 250.0
    loop_wind_fraction: float = 1.0
    mode_weight_power: float = 0.0

    def to_dict(self) -> dict:
        """The fields as JSON has them (a tuple is a list), so a saved stage compares equal."""
        return {k: _as_json(v) for k, v in asdict(self).items()}

    @classmethod
    def defaults(cls) -> dict:
        """The fields that have defaults, with them, as ``to_dict`` writes them."""
        return {f.name: _as_json(f.default) for f in fields(cls) if f.default is not MISSING}


def _as_json(value):
    return list(value) if isinstance(value, tuple) else value


@dataclass(frozen=True)
class Recipe:
    """Stages run in order with AdamW (``weight_decay``), per stage a linear warm-up over
    ``warmup_fraction`` of its steps then a cosine decay to ``final_lr_fraction`` of its peak."""

    stages: tuple[Stage, ...]
    batch_size: int = 32
    weight_decay: float = 0.05
    warmup_fraction: float = 0.03
    final_lr_fraction: float = 0.05
    seed: int = 0
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {**asdict(self), "stages": [s.to_dict() for s in self.stages]}

    def steps(self, stage: int) -> int:
        return max(1, self.stages[stage].samples // self.batch_size)

    def lr(self, stage: int, step: int) -> float:
        import math

        s, total = self.stages[stage], self.steps(stage)
        warm = max(1, int(self.warmup_fraction * total))
        if step < warm:
            return s.lr * (step + 1) / warm
        t = (step - warm) / max(1, total - warm)
        return s.lr * (self.final_lr_fraction + (1 - self.final_lr_fraction) * 0.5 * (1 + math.cos(math.pi * t)))


def paper_recipe(samples_per_stage: int = 200_000, batch_size: int = 32, seed: int = 0) -> Recipe:
    """The paper's curriculum with its learning rates."""
    strong = SampleRange(r0_min_m=0.01, r0_max_m=0.06)
    full = SampleRange(r0_min_m=0.01, r0_max_m=0.20)
    noisy = SampleRange(r0_min_m=0.01, r0_max_m=0.20, snr_min=0.7, snr_max=7.0)
    stages = (
        Stage(STAGE_NAMES[0], "mae", 1e-5, samples_per_stage, strong),
        Stage(STAGE_NAMES[1], "mse", 1e-6, samples_per_stage, full),
        Stage(STAGE_NAMES[2], "mae", 1e-6, samples_per_stage, full, closed_loop=True),
        Stage(STAGE_NAMES[3], "mae", 1e-6, samples_per_stage, noisy),
    )
    return Recipe(stages=stages, batch_size=batch_size, seed=seed)


def with_overrides(
    recipe: Recipe,
    lr: dict[str, float] | None = None,
    samples: dict[str, int] | None = None,
    only: tuple[str, ...] | None = None,
    residual_scale_min: float | None = None,
    open_loop_fraction: float | None = None,
    independent_error_fraction: float | None = None,
    loop_pool: int | None = None,
    loop_lifetime: int | None = None,
    loop_leak: float | None = None,
    loop_leak_from_order: int | None = None,
    loop_symmetry_average: int | None = None,
    loop_wind_m_s: list[float] | None = None,
    loop_rate_hz: float | None = None,
    loop_wind_fraction: float | None = None,
    snr: dict[str, tuple[float, float]] | None = None,
    mode_weight_power: float | None = None,
    r0: dict[str, tuple[float, float]] | None = None,
) -> Recipe:
    """``lr`` / ``samples``: stage name (or 1-based number) → value; ``snr``: stage → (min, max)
    of the SNR its frames are drawn at (any stage, the closed-loop ones' residual and pool frames
    included); ``r0``: stage → (min, max) of its r0 at 550 nm, m (its pool loops' included);
    ``only``: keep these stages; ``residual_scale_min`` / ``open_loop_fraction`` /
    ``independent_error_fraction`` / ``loop_pool`` / ``loop_lifetime`` / ``loop_leak`` /
    ``loop_leak_from_order`` / ``loop_symmetry_average`` /
    ``loop_wind_m_s`` (``[]`` or ``[0]``: frozen) / ``loop_rate_hz`` / ``loop_wind_fraction``: of every closed-loop
    stage; ``mode_weight_power``: of every stage."""
    stages = list(recipe.stages)
    for overrides, attr in ((lr or {}, "lr"), (samples or {}, "samples")):
        for key, value in overrides.items():
            i = _stage_index(stages, key)
            stages[i] = replace(stages[i], **{attr: value})
    range_options = (("--snr", snr, "snr_min", "snr_max", ""), ("--r0", r0, "r0_min_m", "r0_max_m", " m"))
    for option, given_ranges, low, high, unit in range_options:
        for key, (lo, hi) in (given_ranges or {}).items():
            if not 0 < lo <= hi:
                raise ValueError(f"{option} {key}={lo:g}:{hi:g}{unit}: give 0 < MIN <= MAX")
            i = _stage_index(stages, key)
            stages[i] = replace(stages[i], ranges=replace(stages[i].ranges, **{low: lo, high: hi}))
    if residual_scale_min is not None and not 0 < residual_scale_min <= 1:
        raise ValueError(f"--residual-scale-min {residual_scale_min}: give a scale in (0, 1]")
    fractions = {"open_loop_fraction": open_loop_fraction, "independent_error_fraction": independent_error_fraction}
    for name, value in fractions.items():
        if value is not None and not 0 <= value < 1:
            raise ValueError(f"--{name.replace('_', '-')} {value}: give a fraction in [0, 1)")
    if loop_wind_fraction is not None and not 0 <= loop_wind_fraction <= 1:
        raise ValueError(f"--loop-wind-fraction {loop_wind_fraction:g}: give a fraction in [0, 1]")
    if loop_pool is not None and loop_pool < 0:
        raise ValueError(f"--loop-pool {loop_pool}: give a number of loops, 0 for none")
    if loop_lifetime is not None and loop_lifetime < 1:
        raise ValueError(f"--loop-lifetime {loop_lifetime}: give a whole number of frames, at least 1")
    if loop_leak is not None and not 0 <= loop_leak < 1:
        raise ValueError(f"--loop-leak {loop_leak:g}: give a leak per frame in [0, 1), as loop.leak")
    if loop_leak_from_order is not None and loop_leak_from_order < 1:
        raise ValueError(f"--loop-leak-from-order {loop_leak_from_order}: give a radial order >= 1 (1: tip/tilt)")
    if loop_symmetry_average is not None and loop_symmetry_average not in SYMMETRY_SETS:
        raise ValueError(
            f"--loop-symmetry-average {loop_symmetry_average}: give 1, 2, 4 or 8, "
            "as loop.reconstructor.symmetry_average"
        )
    if loop_wind_m_s is not None:
        if any(v < 0 for v in loop_wind_m_s) or len(loop_wind_m_s) > 2:
            raise ValueError(
                f"--loop-wind {','.join(f'{v:g}' for v in loop_wind_m_s)}m/s: give one or two layer speeds "
                "of 0 m/s or more (0: frozen turbulence)"
            )
        loop_wind_m_s = () if not any(loop_wind_m_s) else tuple(float(v) for v in loop_wind_m_s)
    if loop_rate_hz is not None and not loop_rate_hz > 0:
        raise ValueError(f"--loop-rate {loop_rate_hz:g}Hz: give a frame rate above 0")
    given = {
        "residual_scale_min": residual_scale_min,
        **fractions,
        "loop_pool": loop_pool,
        "loop_lifetime": loop_lifetime,
        "loop_leak": loop_leak,
        "loop_leak_from_order": loop_leak_from_order,
        "loop_symmetry_average": loop_symmetry_average,
        "loop_wind_m_s": loop_wind_m_s,
        "loop_rate_hz": loop_rate_hz,
        "loop_wind_fraction": loop_wind_fraction,
    }
    given = {name: value for name, value in given.items() if value is not None}
    for i, stage in enumerate(stages):
        if stage.closed_loop:
            stages[i] = replace(stage, **given)
    if mode_weight_power is not None:
        if not 0 <= mode_weight_power <= 2:
            raise ValueError(f"--mode-weighting {mode_weight_power:g}: give a power in [0, 2] (0: the paper's loss)")
        stages = [replace(s, mode_weight_power=mode_weight_power) for s in stages]
    if only:
        keep = {_stage_index(stages, key) for key in only}
        stages = [s for i, s in enumerate(stages) if i in keep]
    return replace(recipe, stages=tuple(stages))


def _stage_index(stages: list[Stage], key: str) -> int:
    names = [s.name for s in stages]
    if key in names:
        return names.index(key)
    if str(key).isdigit() and 1 <= int(key) <= len(stages):
        return int(key) - 1
    raise ValueError(f"unknown training stage {key!r}; stages are {', '.join(names)} (or 1-{len(stages)})")
