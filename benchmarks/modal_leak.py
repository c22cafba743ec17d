"""Where the GCViT's frozen loop leaves its residual, radial order by radial order, for an
integrator leak on every mode and for the same leak on the high orders only.

    python benchmarks/modal_leak.py                       # every setting below, seeds 1-3
    python benchmarks/modal_leak.py --seeds 1 --setting 0.02:4 --setting 0.01:1

The packaged `sim` bench (non-modulated PyWFS, the shipped GCViT, gain 0.5), frozen
turbulence at r0 = 6 cm (D/r0 = 25), 1000 frames closed at frame 100, the loop's leak set to
each ``--setting LEAK:FIRST_ORDER`` (the leak per frame on radial orders FIRST_ORDER and up,
none below; ``loop.leak`` / ``loop.leak_from_order``). Each run is recorded (truth residual
every frame, camera images decimated) and read back with ``sessions.series.read_series``: the
residual's modal variance over the settled closed frames (from closed_at + 50), summed per
radial order, and the network's estimate the same way. A leak l bounds what the estimator
reads poorly and costs each leaky mode a standing estimate (l/g)·command, which the loop can
only hold with an equal residual where the network reads the mode well; tip/tilt carries most
of the command. Columns: full-pupil residual mean over the closed frames and over the last 50
(nm, light-weighted), the 209-mode fitting residual, the in-band residual of orders 1-3 and
4-19 (nm rms). JSON: benchmarks/results/modal_leak.json; PNG beside it.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import RESULTS_DIR, format_table, machine_description, write_json

SETTINGS = ("0.01:1", "0.02:1", "0.02:2", "0.02:3", "0.02:4", "0.02:5", "0.02:6", "0.015:4", "0.03:4")
LOW_ORDERS = 3  # orders 1-3: tip/tilt, focus and astigmatism, coma and trefoil
DECIMATED = ("/wfs/image", "/science/image", "/slm/phase")


def setting(text: str) -> tuple[float, int]:
    """``LEAK:FIRST_ORDER`` as (leak per frame, first radial order)."""
    leak, sep, order = text.partition(":")
    try:
        value, first = float(leak), int(order)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give LEAK:FIRST_ORDER, e.g. 0.02:4") from None
    if not sep or not 0 <= value < 1 or first < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: a leak in [0, 1) and a first radial order >= 1, e.g. 0.02:4")
    return value, first


def run_case(folder: Path, leak: float, first_order: int, seed: int, r0_m: float, frames: int) -> dict:
    from benchctl.closed_loop_session import LoopRequest, run_session
    from benchctl.optics.zernike import noll_to_nm
    from sessions.reader import SessionReader
    from sessions.series import read_series

    out = folder / f"leak{leak:g}-from{first_order}-seed{seed}.mcap"
    request = LoopRequest(
        r0_550_m=r0_m,
        wind_m_s=[0.0],
        leak=leak,
        leak_from_order=first_order,
        frames=frames,
        seed=seed,
        out=out,
        record_every=dict.fromkeys(DECIMATED, frames),
    )
    outcome = run_session(request, log=lambda *a: None)
    r, s = outcome.result, outcome.summary
    with SessionReader(out) as reader:
        series = read_series(reader)
    out.unlink()
    orders = np.array([noll_to_nm(int(j))[0] for j in series.noll_j])
    true, seen = series.modal_variance_true_nm2, series.modal_variance_estimate_nm2
    last = [x for x in r.residual_nm[max(r.frames_run - 50, 0) : r.frames_run] if x is not None]

    def rms(variance: np.ndarray, mask: np.ndarray) -> float:
        return float(math.sqrt(variance[mask].sum()))

    return {
        "leak": leak,
        "leak_from_order": first_order,
        "seed": seed,
        "state": r.state,
        "frames_run": r.frames_run,
        "residual_nm": s.get("residual_rms_nm_mean_closed"),
        "residual_last50_nm": float(np.mean(last)) if last else None,
        "fitting_nm": r.fitting_residual_nm,
        "strehl_closed": s.get("strehl_mean_closed"),
        "in_band_nm": rms(true, orders > 0),
        "in_band_low_orders_nm": rms(true, orders <= LOW_ORDERS),
        "in_band_high_orders_nm": rms(true, orders > LOW_ORDERS),
        "tip_tilt_nm": rms(true, orders == 1),
        "estimate_low_orders_nm": rms(seen, orders <= LOW_ORDERS),
        "estimate_high_orders_nm": rms(seen, orders > LOW_ORDERS),
        "per_order_nm": {int(n): rms(true, orders == n) for n in np.unique(orders)},
    }


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for (leak, first), group in _groups(rows).items():
        orders = sorted(int(n) for n in group[0]["per_order_nm"])
        mean = [statistics.mean(g["per_order_nm"][n] for g in group) for n in orders]
        ax.plot(orders, mean, marker="o", ms=3, label=f"leak {leak:g} from order {first}")
    ax.set(xlabel="radial order", ylabel="in-band residual per order (nm rms)", yscale="log")
    ax.set_title("frozen D/r0 = 25, shipped GCViT: settled residual per radial order (mean of seeds)", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _groups(rows: list[dict]) -> dict[tuple[float, int], list[dict]]:
    groups: dict[tuple[float, int], list[dict]] = {}
    for row in rows:
        groups.setdefault((row["leak"], row["leak_from_order"]), []).append(row)
    return groups


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument(
        "--setting", type=setting, action="append", metavar="LEAK:FIRST_ORDER", help=f"(default: {' '.join(SETTINGS)})"
    )
    parser.add_argument("--r0", type=float, default=0.06, help="Fried parameter at 550 nm, m (default 0.06)")
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "modal_leak.json")
    args = parser.parse_args(argv)
    settings = args.setting or [setting(s) for s in SETTINGS]
    machine = machine_description(["torch"])
    out = args.out.resolve()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)  # the calibration goes under this run's own benchctl-data/
        for leak, first in settings:
            for seed in args.seeds:
                rows.append(run_case(Path(tmp), leak, first, seed, args.r0, args.frames))
                r = rows[-1]
                print(
                    f"  leak {leak:g} from order {first}, seed {seed}: {r['state']}, {r['residual_nm']:.1f} nm "
                    f"(orders 1-3 {r['in_band_low_orders_nm']:.1f}, 4+ {r['in_band_high_orders_nm']:.1f})",
                    flush=True,
                )
    summary = []
    for (leak, first), group in _groups(rows).items():
        summary.append(
            {
                "setting": f"{leak:g} from order {first}",
                **{
                    key: statistics.mean(g[key] for g in group)
                    for key in (
                        "residual_nm",
                        "residual_last50_nm",
                        "fitting_nm",
                        "in_band_low_orders_nm",
                        "in_band_high_orders_nm",
                        "tip_tilt_nm",
                    )
                },
                "seeds": " / ".join(f"{g['residual_nm']:.1f}" for g in group),
            }
        )
    columns = [
        ("setting", "leak"),
        ("seeds", "residual nm per seed"),
        ("residual_nm", "mean nm"),
        ("residual_last50_nm", "last 50 nm"),
        ("fitting_nm", "fitting nm"),
        ("tip_tilt_nm", "tip/tilt nm"),
        ("in_band_low_orders_nm", "orders 1-3 nm"),
        ("in_band_high_orders_nm", "orders 4+ nm"),
    ]
    print(format_table(summary, columns))
    from benchctl.config import load_config

    symmetries = load_config(None).config.loop.reconstructor.symmetry_average
    settings = {"seeds": args.seeds, "r0_m": args.r0, "frames": args.frames, "gcvit_symmetry_average": symmetries}
    write_json(out, "modal_leak", rows, settings, machine=machine)
    plot(rows, out.with_suffix(".png"))
    print(f"written: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
