"""Training throughput: how many samples a second ``benchctl train`` runs, and how much of each
step is spent making the data, per preset, batch size and kind of batch, on the CPU or a GPU.

    python benchmarks/training_throughput.py                                # compact, CPU, batch 32
    python benchmarks/training_throughput.py --device cuda --presets compact paper --batch-sizes 32 256

Each row builds a ``Trainer`` exactly as ``benchctl train`` does (its device, channels-last and
bfloat16 autocast on a GPU) and times, on that device, ``data``: ``Trainer.batch`` (the generator:
screens, SLM, PyWFS, noise, misregistration; for ``own loops`` also the network's estimate
that moves the pool's loops on) and ``step``: one AdamW step on that batch
(``training.trainer.train_step``), each the median of repeated calls after warm-up, with the
device synchronised. ``samples/s`` = batch / (data + step); ``data share`` = data / (data +
step): the generator runs in torch on the model's device, so on a GPU this is the part of the
GPU's time spent on data, not time it waits for a CPU loader. JSON:
benchmarks/results/training_throughput.json (training_throughput_cuda.json on a GPU).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, time_call, write_json

KINDS = ("open loop", "own loops")


def _trainer(folder: Path, preset: str, kind: str, batch: int, device: str):
    from benchctl.networks.optics_spec import OpticsSpec
    from benchctl.optics.presets import get_preset
    from benchctl.train import DEFAULT_ARCHITECTURE
    from benchctl.training.recipe import paper_recipe
    from benchctl.training.trainer import Trainer

    recipe = paper_recipe(samples_per_stage=10**6, batch_size=batch)
    # the paper's stage 2 (full range, MSE), or its closed-loop stage on the network's own loops
    # with the sim bench's loop (leak 0.02 from radial order 4)
    stage = (
        recipe.stages[1]
        if kind == "open loop"
        else replace(recipe.stages[2], loop_pool=4 * batch, loop_leak=0.02, loop_leak_from_order=4)
    )
    architecture = DEFAULT_ARCHITECTURE[preset]
    trainer = Trainer(
        folder,
        OpticsSpec(preset=preset),
        replace(recipe, stages=(stage,)),
        architecture,
        get_preset(preset).network_input_px,
        device=device,
        log=lambda *a: None,
    )
    trainer.initialise_standardisation(samples=256)
    return trainer, architecture


def measure(preset: str, kind: str, batch: int, device: str, max_time_s: float) -> dict:
    import torch

    from benchctl.training.trainer import train_step

    with tempfile.TemporaryDirectory() as folder:
        trainer, architecture = _trainer(Path(folder), preset, kind, batch, device)
        dev = trainer.device
        sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
        autocast = torch.bfloat16 if dev.type == "cuda" else None
        steps = iter(range(10**9))

        def data():
            out = trainer.batch(0, next(steps))
            sync()
            return out

        inputs, labels = data()
        stage = trainer.recipe.stages[0]

        def step():
            train_step(trainer.model, trainer.optimizer, inputs, labels, stage.loss, 1e-6, autocast)
            sync()

        if dev.type == "cuda":
            torch.cuda.reset_peak_memory_stats(dev)
        t_data = time_call(data, repeats=5, warmup=2, max_time_s=max_time_s)["median_s"]
        t_step = time_call(step, repeats=5, warmup=2, max_time_s=max_time_s)["median_s"]
        peak = torch.cuda.max_memory_allocated(dev) / 2**30 if dev.type == "cuda" else None
    row = {
        "preset": preset,
        "network": architecture,
        "kind": kind,
        "device": str(dev),
        "batch": batch,
        "data_ms": t_data * 1e3,
        "step_ms": t_step * 1e3,
        "samples_per_s": batch / (t_data + t_step),
        "data_share": t_data / (t_data + t_step),
        "peak_gpu_gib": peak,
    }
    print(
        f"  {preset} {kind} batch {batch} on {dev}: {row['samples_per_s']:.1f} samples/s, data {row['data_share']:.0%}",
        flush=True,
    )
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", choices=("compact", "paper"), default=["compact"])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[32])
    parser.add_argument("--kinds", nargs="+", choices=KINDS, default=list(KINDS))
    parser.add_argument("--device", default="cpu", help="cpu (default) or cuda / cuda:N")
    parser.add_argument("--threads", type=int, help="CPU threads for torch (default: torch's choice)")
    parser.add_argument("--max-seconds", type=float, default=30.0, help="timing budget per measurement")
    parser.add_argument("--out", type=Path, help="JSON (default results/training_throughput[_cuda].json)")
    args = parser.parse_args(argv)
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: this torch ({torch.__version__}) sees no CUDA device")
    if args.threads:
        torch.set_num_threads(args.threads)
    out = args.out or RESULTS_DIR / (
        "training_throughput.json" if args.device == "cpu" else "training_throughput_cuda.json"
    )
    rows = [
        measure(preset, kind, batch, args.device, args.max_seconds)
        for preset in args.presets
        for batch in args.batch_sizes
        for kind in args.kinds
    ]
    columns = [
        ("preset", "preset"),
        ("network", "network"),
        ("kind", "batches"),
        ("device", "device"),
        ("batch", "batch"),
        ("data_ms", "data ms"),
        ("step_ms", "step ms"),
        ("samples_per_s", "samples/s"),
        ("data_share", "data share"),
        ("peak_gpu_gib", "peak GPU GiB"),
    ]
    print(format_table(rows, columns))
    write_json(
        out,
        "training_throughput",
        rows,
        {k: getattr(args, k) for k in ("presets", "batch_sizes", "kinds", "device", "threads")},
        machine=machine_description(),
    )
    print(f"written: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
