"""Training loop: resumable, logged, single process or torch.distributed (``torchrun``).

State lives in ``<run>/state.safetensors`` (weights, standardisation, AdamW moments, the
stage and step reached, samples seen, the recipe): batches are pure functions of (seed,
stage, step, rank) and the learning rate a pure function of (stage, step), so a resumed run
continues exactly where the saved one stopped, on this machine or another. Logs: ``log.csv``,
TensorBoard events where the ``tensorboard`` package is installed, ``loss.png``; the model
for use is exported to ``<run>/model.safetensors`` (half precision optional).
"""

from __future__ import annotations

import csv
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from benchctl.networks.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from benchctl.networks.estimator_net import EstimatorNet, architecture_config
from benchctl.networks.optics_spec import OpticsSpec
from benchctl.progress import Progress
from benchctl.training.generator import SampleRange, WFSDataGenerator
from benchctl.training.heldout import per_mode_error_nm
from benchctl.training.recipe import Recipe, Stage

VALIDATION_SEED = 2**31 - 1  # a stream the training batches never use
FLOW_KEYS = ("spectrum", "subharmonics", "scale", "step_px")  # a moving-turbulence pool loop's flow


def train_step(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    inputs: torch.Tensor,
    labels: torch.Tensor,
    loss_name: str,
    lr: float,
    autocast_dtype=None,
    mode_weights: torch.Tensor | None = None,
) -> float:
    """One optimiser step on a batch; returns the loss (rad or rad², each mode's error times
    its ``mode_weights`` (n_modes,) where given)."""
    for group in optimizer.param_groups:
        group["lr"] = lr
    model.train()
    with torch.autocast(inputs.device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
        out = model(inputs)
    err = out.float() - labels
    if mode_weights is not None:
        err = err * mode_weights
    loss = err.abs().mean() if loss_name == "mae" else err.pow(2).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return float(loss.detach())


class Trainer:
    """Trains ``architecture`` on ``spec``'s optics with ``recipe`` into the folder ``run_dir``."""

    def __init__(
        self,
        run_dir: Path,
        spec: OpticsSpec,
        recipe: Recipe,
        architecture: str,
        input_px: int,
        device: str = "auto",
        log=print,
        checkpoint_every_s: float = 600.0,
        half_export: bool = True,
        init_from: Path | None = None,
        interpolate: float | None = None,
    ):
        """``interpolate`` α in (0, 1), with ``init_from``: the exported model's weights are
        (1 − α)·(the ``init_from`` weights) + α·(the trained ones), the state keeps the trained ones."""
        if interpolate is not None and (init_from is None or not 0 < interpolate < 1):
            raise ValueError(
                f"--interpolate {interpolate:g}: give a weight in (0, 1) for the trained weights, with --init-from"
            )
        self.run_dir, self.spec, self.recipe, self.architecture = Path(run_dir), spec, recipe, architecture
        self.init_from = Path(init_from) if init_from is not None else None
        self.interpolate = interpolate
        self.initialised_from: dict | None = None
        self._init_weights: dict[str, torch.Tensor] | None = None
        self.log, self.checkpoint_every_s, self.half_export = log, checkpoint_every_s, half_export
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        if self.distributed and not torch.distributed.is_initialized():
            backend = "nccl" if torch.cuda.is_available() and device != "cpu" else "gloo"
            torch.distributed.init_process_group(backend)
        self.rank = torch.distributed.get_rank() if self.distributed else 0
        self.world = torch.distributed.get_world_size() if self.distributed else 1
        if device == "auto":
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        self.generator = WFSDataGenerator(spec, input_px, self.device)
        self.model = EstimatorNet(architecture, architecture_config(architecture, input_px, self.generator.n_modes))
        self.model.to(self.device)
        if self.device.type == "cuda":
            self.model = self.model.to(memory_format=torch.channels_last)
        self.optimizer = torch.optim.AdamW(
            self.model.parameters(), lr=recipe.stages[0].lr, weight_decay=recipe.weight_decay
        )
        self.stage, self.step, self.samples_seen, self.elapsed_s = 0, 0, 0, 0.0
        self.history: list[dict] = []
        self._ddp = None
        self._pool: dict | None = None  # the closed-loop stage's own loops (loop_pool), per rank
        self._pool_estimators: dict = {}  # symmetry average -> the model as the pool loops run it

    # -- state -------------------------------------------------------------------------------
    @property
    def state_path(self) -> Path:
        return self.run_dir / "state.safetensors"

    def metadata(self) -> dict:
        import benchctl

        return {
            "kind": "training-state",
            "architecture": self.architecture,
            "config": self.model.config,
            "optics": self.spec.to_dict(),
            "optics_hash": self.spec.optics_hash(),
            "preset": self.spec.preset,
            "input": {
                "function": "benchctl.optics.signals.network_frame",
                "frame_px": self.generator.frame_px,
                "input_px": self.generator.input_px,
                "padding": "zeros, centred",
            },
            "modal_basis": {
                "kind": "noll-zernike, orthonormal on the pixel pupil",
                "grid_px": self.spec.grid_px,
                "j_min": 2,
                "j_max": self.generator.n_modes + 1,
                "units": "rad rms at the WFS wavelength",
            },
            "recipe": self.recipe.to_dict(),
            "stage": self.stage,
            "step": self.step,
            "samples_seen": self.samples_seen,
            "elapsed_s": self.elapsed_s,
            "world_size": self.world,
            "stages_run": [s.name for s in self.recipe.stages[: self.stage]],
            "initialised_from": self.initialised_from,
            "history": self.history[-200:],
            "versions": {"benchctl": benchctl.__version__, "torch": torch.__version__},
        }

    def save_state(self) -> None:
        self._save_pool()
        if self.rank:
            return
        tensors = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        opt = self.optimizer.state_dict()
        for pid, state in opt["state"].items():
            for key, value in state.items():
                tensors[f"optim.{pid}.{key}"] = value if torch.is_tensor(value) else torch.tensor(value)
        save_checkpoint(self.state_path, tensors, self.metadata())

    def _save_pool(self) -> None:
        # Every rank runs its own loops: each keeps them in its own file for an exact resume.
        if self._pool is None:
            self.pool_path.unlink(missing_ok=True)
            return
        save_checkpoint(
            self.pool_path,
            {k: v.contiguous() for k, v in self._pool.items()},
            {"kind": "loop-pool", "stage": self.stage, "step": self.step, "rank": self.rank},
        )

    def resume(self) -> bool:
        """Load ``state.safetensors`` if the run folder has one; False when starting fresh."""
        if not self.state_path.exists():
            return False
        tensors, meta = load_checkpoint(self.state_path, self.device)
        if meta.get("optics_hash") != self.spec.optics_hash() or meta.get("architecture") != self.architecture:
            raise CheckpointError(
                f"{self.state_path}: the run was started for {meta.get('architecture')} on optics "
                f"{meta.get('optics_hash')}, not {self.architecture} on {self.spec.optics_hash()}; "
                "use a new --out folder"
            )
        # A state saved before a Stage field existed ran with that field's default.
        saved = [{**Stage.defaults(), **st} for st in meta.get("recipe", {}).get("stages") or []]
        if saved != self.recipe.to_dict()["stages"]:
            raise CheckpointError(
                f"{self.state_path}: the run was started with another recipe; resume it with the "
                "same options (see its metadata) or use a new --out folder"
            )
        self.model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
        opt = self.optimizer.state_dict()
        for pid in range(len(opt["param_groups"][0]["params"])):
            keys = [k for k in tensors if k.startswith(f"optim.{pid}.")]
            if keys:
                opt["state"][pid] = {k.split(".", 2)[2]: tensors[k] for k in keys}
        self.optimizer.load_state_dict(opt)
        self.stage, self.step = meta["stage"], meta["step"]
        self.samples_seen, self.elapsed_s, self.history = (
            meta["samples_seen"],
            meta["elapsed_s"],
            meta.get("history", []),
        )
        self.initialised_from = meta.get("initialised_from")
        if self.pool_path.exists():
            pool, pool_meta = load_checkpoint(self.pool_path, self.device)
            if (pool_meta.get("stage"), pool_meta.get("step")) != (self.stage, self.step):
                raise CheckpointError(
                    f"{self.pool_path}: saved at stage {pool_meta.get('stage')} step {pool_meta.get('step')}, "
                    f"the state at stage {self.stage} step {self.step}: the run folder is inconsistent; "
                    "restore both files from one save"
                )
            self._pool = pool
        return True

    def initialise_from(self, path: Path) -> None:
        """Start from the weights (and input/output standardisation) of a model or training
        state for the same architecture and optics; the optimiser and schedule start afresh.
        Its training so far is kept in the metadata (``initialised_from``)."""
        weights, meta = self._read_init(path)
        self.model.load_state_dict(weights)
        if self.interpolate is not None:  # only the interpolated export needs this copy of every weight
            self._init_weights = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        self.initialised_from = {
            "path": path.name,
            "sha256": _sha256(path),
            "samples_seen": meta.get("samples_seen"),
            "elapsed_s": meta.get("elapsed_s"),
            "stages_run": meta.get("stages_run"),
            "recipe": meta.get("recipe"),
            "before": meta.get("initialised_from"),
        }

    def _read_init(self, path: Path) -> tuple[dict[str, torch.Tensor], dict]:
        """The weights of a model or training state for this run's architecture and optics, in
        this model's dtypes, and its metadata."""
        tensors, meta = load_checkpoint(path, self.device)
        if meta.get("optics_hash") != self.spec.optics_hash() or meta.get("architecture") != self.architecture:
            raise CheckpointError(
                f"{path}: --init-from is {meta.get('architecture')} on optics {meta.get('optics_hash')}, "
                f"this run {self.architecture} on {self.spec.optics_hash()}; start from a model of this run's kind"
            )
        weights = (
            {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
            if meta.get("kind") == "training-state"
            else tensors
        )
        own = self.model.state_dict()
        return {k: v.to(own[k].dtype) for k, v in weights.items()}, meta

    def _initial_weights(self) -> dict[str, torch.Tensor]:
        # A resumed run did not load them: read the --init-from file again, the same file.
        if self._init_weights is None:
            if self.init_from is None or _sha256(self.init_from) != (self.initialised_from or {}).get("sha256"):
                raise CheckpointError(
                    f"{self.init_from}: not the --init-from file this run started from (its sha256 differs); "
                    "give that file to --interpolate from it"
                )
            self._init_weights = self._read_init(self.init_from)[0]
        return self._init_weights

    def export(self, path: Path | None = None, metrics: dict | None = None) -> Path:
        """The model for use: weights (float16 where ``half_export``) and metadata, no optimiser."""
        path = path or self.run_dir / "model.safetensors"
        dtype = torch.float16 if self.half_export else torch.float32
        tensors = {
            k: (v.to(dtype) if v.is_floating_point() and k.startswith("backbone.") else v)
            for k, v in self.model.state_dict().items()
        }
        meta = {**self.metadata(), "kind": "model", "metrics": metrics or {}, "weights_dtype": str(dtype)[6:]}
        if self.interpolate is not None:
            meta["interpolation"] = {"trained_weight": self.interpolate, "init_sha256": self.initialised_from["sha256"]}
        return save_checkpoint(path, tensors, meta)

    def export_model(self, validation: dict) -> dict:
        """Export ``model.safetensors``; with ``interpolate`` α, of the weights (1 − α)·init +
        α·trained (weight-space ensembling of a fine-tune with its start, WiSE-FT, Wortsman et
        al. 2022), validated again. Returns the exported model's validation."""
        if self.interpolate is None:
            self.export(metrics=validation)
            return validation
        trained = {k: v.detach().clone() for k, v in self.model.state_dict().items()}
        init, a = self._initial_weights(), self.interpolate
        self.model.load_state_dict(
            {k: (1 - a) * init[k] + a * v if v.is_floating_point() else v for k, v in trained.items()}
        )
        try:
            validation = self.validate()
            self.export(metrics=validation)
        finally:
            self.model.load_state_dict(trained)
        return validation

    # -- training ------------------------------------------------------------------------------
    def _model_for_step(self) -> nn.Module:
        if not self.distributed:
            return self.model
        if self._ddp is None:
            self._ddp = nn.parallel.DistributedDataParallel(self.model)
        return self._ddp

    def batch(self, stage: int, step: int):
        s: Stage = self.recipe.stages[stage]
        if s.closed_loop and s.loop_pool:
            # A share of fresh open-loop frames keeps what the network knew of strong turbulence:
            # trained on its converged loops alone it forgets it.
            n_open = round(s.open_loop_fraction * self.recipe.batch_size)
            inputs, labels = self._loop_pool_batch(s, stage, step, self.recipe.batch_size - n_open)
            if n_open:
                more_inputs, more_labels, _r0 = self.generator.batch(
                    n_open, s.ranges, self.recipe.seed, stage, step, self.rank
                )
                inputs, labels = torch.cat([inputs, more_inputs]), torch.cat([labels, more_labels])
        elif s.closed_loop:
            inputs, labels = self._closed_loop(s, stage, step)
        else:
            inputs, labels, _r0 = self.generator.batch(
                self.recipe.batch_size, s.ranges, self.recipe.seed, stage, step, self.rank
            )
        if self.device.type == "cuda":
            inputs = inputs.contiguous(memory_format=torch.channels_last)
        return inputs, labels

    def _closed_loop(self, s: Stage, stage: int, step: int):
        from benchctl.training.generator import batch_seed

        gen = torch.Generator(device=self.device).manual_seed(batch_seed(self.recipe.seed, stage, step, self.rank) ^ 1)
        r0 = s.ranges.r0_min_m + (s.ranges.r0_max_m - s.ranges.r0_min_m) * torch.rand(
            self.recipe.batch_size, generator=gen, device=self.device
        )
        phase, labels = self.generator.phases(r0, gen)
        first = self.generator.network_input(self.generator.frames_of_phase(phase, gen))
        self.model.eval()
        with torch.no_grad():
            estimate = self.model(first).float()
        scale = None
        if s.residual_scale_min < 1 or s.open_loop_fraction > 0 or s.independent_error_fraction > 0:
            u, v, w = torch.rand((3, self.recipe.batch_size), generator=gen, device=self.device)
            if s.independent_error_fraction > 0:
                # estimate = labels − (another screen's modes): that screen's in-band part is the error
                _, other = self.generator.phases(r0[torch.randperm(len(r0), generator=gen, device=self.device)], gen)
                estimate = torch.where((w < s.independent_error_fraction)[:, None], labels - other, estimate)
            open_loop = v < s.open_loop_fraction
            # No correction (estimate 0, scale 1): the sample is the open-loop phase itself.
            scale = torch.where(open_loop, 1.0, torch.exp(u * math.log(s.residual_scale_min)))
            estimate = torch.where(open_loop[:, None], 0.0, estimate)
        return self.generator.residual_batch(phase, labels, estimate, gen, s.ranges, scale)

    # -- the network's own loops -------------------------------------------------------------

    @property
    def pool_path(self) -> Path:
        return self.run_dir / f"loop-pool-rank{self.rank}.safetensors"

    def _fresh_loops(self, s: Stage, n: int, gen) -> dict:
        r0 = s.ranges.r0_min_m + (s.ranges.r0_max_m - s.ranges.r0_min_m) * torch.rand(
            n, generator=gen, device=self.device
        )
        if s.loop_wind_m_s:
            # Moving turbulence: its phase and labels are made at each visit from the flow's spectra.
            loops = self.generator.flow(r0, s.loop_wind_m_s, s.loop_rate_hz, gen, s.loop_wind_fraction)
        else:
            phase, labels = self.generator.phases(r0, gen)
            loops = {"phase": phase, "labels": labels}
        life = torch.randint(1, s.loop_lifetime + 1, (n,), generator=gen, device=self.device)
        return {
            **loops,
            "command": torch.zeros((n, self.generator.n_modes), device=self.device),
            "age": torch.zeros(n, dtype=torch.int64, device=self.device),
            "life": life,
        }

    def _pool_leak(self, s: Stage) -> torch.Tensor:
        """(n_modes,) the pool loops' leak per frame, as the loop's controller applies it."""
        from benchctl.loop.controller import modal_leak

        leak = modal_leak(self.generator.n_modes, s.loop_leak, s.loop_leak_from_order)
        return torch.as_tensor(leak, device=self.device)

    def _pool_estimator(self, s: Stage):
        """The network as the pool loops run it: averaged over ``loop_symmetry_average`` of the
        pyramid's symmetries, as the loop's estimator (the model itself for 1)."""
        from benchctl.networks.symmetry import symmetrised

        k = s.loop_symmetry_average
        if k not in self._pool_estimators:  # the modal maps once a run; the wrapper holds the live model
            self._pool_estimators[k] = symmetrised(self.model, k, self.generator.basis)
        return self._pool_estimators[k]

    def _loop_pool_batch(self, s: Stage, stage: int, step: int, b: int):
        """The next ``b`` of the pool's loops, one frame on: their network inputs and in-band
        residuals (the labels); then each loop integrates the network's estimate. The loops'
        turbulence is frozen, or with ``loop_wind_m_s`` moves on by one frame at ``loop_rate_hz``
        (its frame is the loop's age), as the bench's does between two loop frames."""
        from benchctl.training.generator import batch_seed

        gen = torch.Generator(device=self.device).manual_seed(batch_seed(self.recipe.seed, stage, step, self.rank) ^ 2)
        if self._pool is None:
            self._pool = self._fresh_loops(s, s.loop_pool, gen)
        pool = self._pool
        index = (step * b + torch.arange(b, device=self.device)) % s.loop_pool
        expired = index[pool["age"][index] >= pool["life"][index]]
        if len(expired):
            for key, value in self._fresh_loops(s, len(expired), gen).items():
                pool[key][expired] = value
        if "phase" in pool:
            phase, labels = pool["phase"][index], pool["labels"][index]
        else:
            phase, labels = self.generator.flow_phases({k: pool[k][index] for k in FLOW_KEYS}, pool["age"][index])
        command = pool["command"][index]
        target = labels - command  # the in-band residual the frame shows
        frames = self.generator.frames_of_phase(
            phase - self.generator.modal_phase(command), gen if s.ranges.misregistration else None
        )
        inputs = self.generator.network_input(self.generator.with_noise(frames, s.ranges, gen))
        self.model.eval()
        with torch.no_grad():
            estimate = self._pool_estimator(s)(inputs).float()
        command = (1.0 - self._pool_leak(s)) * command + s.loop_gain * estimate
        pool["command"][index] = command
        # A loop that has run away (residual above its open-loop phase) ends with this frame.
        runaway = (labels - command).norm(dim=1) > labels.norm(dim=1)
        pool["age"][index] = torch.where(runaway, pool["life"][index], pool["age"][index] + 1)
        return inputs, target

    def _mode_weights(self, s: Stage) -> torch.Tensor | None:
        """(n_modes,) σ_j^−p of mean 1 for the stage's ``mode_weight_power`` p (σ_j the output
        scale, fixed for the run); None for p = 0, the unweighted loss."""
        if s.mode_weight_power == 0:
            return None
        w = self.model.output_scale.float().pow(-s.mode_weight_power)
        return w / w.mean()

    def initialise_standardisation(self, samples: int = 2048) -> None:
        """Input mean/std and output scale from the full-range distribution (fixed for the whole run)."""
        chunks = [
            self.generator.batch(256, SampleRange(), self.recipe.seed, stage=10_000, step=i)
            for i in range(max(1, samples // 256))
        ]
        self.model.set_standardisation(torch.cat([c[0] for c in chunks]), torch.cat([c[1] for c in chunks]))

    @torch.no_grad()
    def validate(self, samples: int = 256) -> dict:
        """Per-mode error (nm) on a fixed noiseless full-range batch, overall and in D/r0 bins."""
        self.model.eval()
        inputs, labels, r0 = self.generator.batch(samples, SampleRange(), VALIDATION_SEED)
        err = per_mode_error_nm(self.model(inputs).float(), labels, self.spec.wavelength_m)
        open_loop = per_mode_error_nm(torch.zeros_like(labels), labels, self.spec.wavelength_m)
        d_r0 = self.spec.diameter_m / r0
        out = {"val_error_nm": float(err.mean()), "val_open_loop_nm": float(open_loop.mean())}
        for lo, hi in ((7.5, 15), (15, 30), (30, 75), (75, 150.1)):
            sel = (d_r0 >= lo) & (d_r0 < hi)
            if sel.any():
                out[f"val_error_nm_dr0_{lo:g}_{hi:g}"] = float(err[sel].mean())
        return out

    def run(self, progress: bool = True, max_wall_s: float | None = None, max_steps: int | None = None) -> dict:
        """Train to the end of the recipe (or for ``max_wall_s`` / ``max_steps`` more steps),
        saving the state every ``checkpoint_every_s`` and at every stage end; returns the last
        validation."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        resumed = self.resume()
        if not resumed and self.init_from is not None:
            self.initialise_from(self.init_from)
        elif not resumed:
            self.initialise_standardisation()
        total = sum(self.recipe.steps(i) for i in range(len(self.recipe.stages)))
        done = sum(self.recipe.steps(i) for i in range(self.stage)) + self.step
        bar, validation = None, {}
        try:  # from here a stop saves the state: the log line below tells a watcher it may stop the run
            self.log(
                f"{'resuming' if resumed else 'starting'} {self.architecture} on {self.device} x{self.world}: "
                f"stage {self.stage + 1}/{len(self.recipe.stages)}, step {done}/{total}, "
                f"{self.samples_seen} samples seen"
            )
            bar = Progress(total, "train", unit="step", initial=done) if progress and not self.rank else None
            writer = _tensorboard(self.run_dir) if not self.rank else None
            started, last_save, running, steps_run = time.perf_counter(), time.perf_counter(), [], 0
            autocast = torch.bfloat16 if self.device.type == "cuda" else None
            while self.stage < len(self.recipe.stages):
                s = self.recipe.stages[self.stage]
                steps = self.recipe.steps(self.stage)
                while self.step < steps:
                    if max_wall_s is not None and time.perf_counter() - started > max_wall_s:
                        return self._stop(validation, bar, "wall-time budget reached")
                    if max_steps is not None and steps_run >= max_steps:
                        return self._stop(validation, bar, f"{max_steps} steps run")
                    t0 = time.perf_counter()
                    inputs, labels = self.batch(self.stage, self.step)
                    lr = self.recipe.lr(self.stage, self.step)
                    loss = train_step(
                        self._model_for_step(),
                        self.optimizer,
                        inputs,
                        labels,
                        s.loss,
                        lr,
                        autocast,
                        self._mode_weights(s),
                    )
                    self.step += 1
                    steps_run += 1
                    self.samples_seen += self.recipe.batch_size * self.world
                    self.elapsed_s += time.perf_counter() - t0
                    running.append(loss)
                    if bar is not None:
                        bar.update(1, stage=s.name, loss=f"{np.mean(running[-50:]):.4g}", lr=f"{lr:.2g}")
                    if self.step % 50 == 0:
                        self._record(s, float(np.mean(running)), lr, writer, {})
                        running = []
                    if time.perf_counter() - last_save > self.checkpoint_every_s:
                        validation = self.validate()
                        self._record(s, _mean_or_nan(running), lr, writer, validation)
                        self.save_state()
                        last_save = time.perf_counter()
                validation = self.validate()
                self._record(s, _mean_or_nan(running), lr, writer, validation)
                self.log(
                    f"stage {s.name} done: validation per-mode error {validation['val_error_nm']:.1f} nm "
                    f"(open loop {validation['val_open_loop_nm']:.1f} nm)"
                )
                self.stage, self.step, running, self._pool = self.stage + 1, 0, [], None
                self.save_state()
            return self._stop(validation, bar, "recipe complete")
        except KeyboardInterrupt:
            self._stop(validation, bar, "interrupted")
            raise

    def _stop(self, validation: dict, bar, why: str) -> dict:
        if bar is not None:
            bar.close()
        self.save_state()
        if not self.rank:
            validation = self.export_model(validation)
            plot_losses(self.run_dir / "log.csv", self.run_dir / "loss.png")
        self.log(f"{why}: state saved to {self.state_path} ({self.samples_seen} samples seen)")
        return validation

    def _record(self, s: Stage, loss: float, lr: float, writer, validation: dict) -> None:
        if self.rank:
            return
        row = {
            "stage": s.name,
            "stage_index": self.stage,
            "step": self.step,
            "samples_seen": self.samples_seen,
            "elapsed_s": round(self.elapsed_s, 2),
            "loss": loss,
            "lr": lr,
            **validation,
        }
        if validation:
            # A validation row right after a logged one has no losses of its own: null in the
            # metadata's strict JSON (the CSV keeps nan).
            self.history.append({**row, "loss": loss if math.isfinite(loss) else None})
        path = self.run_dir / "log.csv"
        fields = [
            "stage",
            "stage_index",
            "step",
            "samples_seen",
            "elapsed_s",
            "loss",
            "lr",
            "val_error_nm",
            "val_open_loop_nm",
        ] + [f"val_error_nm_dr0_{a}_{b}" for a, b in (("7.5", "15"), ("15", "30"), ("30", "75"), ("75", "150.1"))]
        new = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)
        if writer is not None:
            writer.add_scalar(f"loss/{s.loss}", loss, self.samples_seen)
            writer.add_scalar("lr", lr, self.samples_seen)
            for k, v in validation.items():
                writer.add_scalar(f"validation/{k}", v, self.samples_seen)
            writer.flush()


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _mean_or_nan(losses: list[float]) -> float:
    # A validation row right after a logged one has no batches of its own: no loss, not one
    # batch's (which drew a dip into loss.png at every stage end).
    return float(np.mean(losses)) if losses else float("nan")


def plot_losses(csv_path: Path, png_path: Path) -> None:
    """Training loss and validation error against samples seen, one colour per stage."""
    if not csv_path.exists():
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for stage in dict.fromkeys(r["stage"] for r in rows):
        sel = [r for r in rows if r["stage"] == stage]
        a.plot([int(r["samples_seen"]) for r in sel], [float(r["loss"]) for r in sel], label=stage)
        val = [r for r in sel if r.get("val_error_nm")]
        if val:
            b.plot([int(r["samples_seen"]) for r in val], [float(r["val_error_nm"]) for r in val], "o-", label=stage)
    a.set(xlabel="samples seen", ylabel="training loss (MAE: rad, MSE: rad²)", yscale="log", title="training loss")
    b.set(
        xlabel="samples seen",
        ylabel="per-mode error (nm, validation, noiseless)",
        yscale="log",
        title="validation: D/r0 7.5–150",
    )
    for ax in (a, b):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)
    plt.close(fig)


def _tensorboard(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is an optional extra; the CSV and PNG carry the same numbers
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))
