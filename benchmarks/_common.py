"""Helpers shared by the benchmarks: the machine a timing was taken on, a timer that warms up
and takes the median of repeats, a plain-text table, and JSON output with the machine beside
the numbers (so a result file says where it came from).

Benchmarks import this as ``from _common import ...`` (they run as scripts from any
directory: each adds its own folder to ``sys.path``); tests/conftest.py loads it by path for
``THREAD_VARIABLES`` and ``usable_cores`` when it sets its workers' threads. Timings are never
asserted in tests.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"
THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "NUMBA_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    try:
        return round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        return None


def _version(module: str) -> str | None:
    import contextlib
    import io

    try:
        with contextlib.redirect_stdout(io.StringIO()):  # some packages print a banner on import
            mod = __import__(module)
    except Exception:
        return None
    return getattr(mod, "__version__", "unknown")


def _numpy_blas() -> str | None:
    try:
        import numpy as np

        config = np.show_config(mode="dicts")
        blas = config.get("Build Dependencies", {}).get("blas", {})
        return f"{blas.get('name', '?')} {blas.get('version', '')}".strip()
    except Exception:
        return None


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS has one), not the machine's."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def machine_description(extra_packages: Sequence[str] = ()) -> dict[str, Any]:
    """CPU model, cores (logical and usable by this process), RAM, OS, Python and library
    versions, and the thread settings that decide how many cores numpy/torch use."""
    threads: dict[str, Any] = {name: os.environ.get(name) for name in THREAD_VARIABLES}
    packages = {name: _version(name) for name in ("numpy", "scipy", "torch", *extra_packages)}
    if packages.get("torch"):
        import torch

        threads["torch_num_threads"] = torch.get_num_threads()
        threads["torch_num_interop_threads"] = torch.get_num_interop_threads()
        if torch.cuda.is_available():
            packages["cuda"] = torch.version.cuda
            packages["gpus"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {
        "cpu_model": _cpu_model(),
        "load_average_1_5_15_min": load,  # other work on a shared machine skews timings
        "logical_cores": os.cpu_count(),
        "usable_cores": usable_cores(),
        "memory_gib": _memory_gib(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "python_executable": sys.executable,
        "packages": packages,
        "numpy_blas": _numpy_blas(),
        "threads": threads,
    }


def time_call(
    fn: Callable[[], Any], repeats: int = 7, warmup: int = 1, min_time_s: float = 0.2, max_time_s: float = 10.0
) -> dict[str, float]:
    """Median wall time of ``fn()`` over at least ``repeats`` calls after ``warmup`` calls.

    More repeats are taken while the total stays under ``min_time_s`` (short calls are noisy);
    fewer than ``repeats`` if ``max_time_s`` would be exceeded (at least one is always taken).
    """
    for _ in range(warmup):
        fn()
    samples: list[float] = []
    start = time.perf_counter()
    while True:
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
        elapsed = time.perf_counter() - start
        if len(samples) >= repeats and elapsed >= min_time_s:
            break
        if elapsed + samples[-1] > max_time_s:
            break
        if len(samples) >= 1000:
            break
    return {"median_s": statistics.median(samples), "min_s": min(samples), "n_repeats": len(samples)}


def format_table(
    rows: Sequence[dict[str, Any]], columns: Sequence[tuple[str, str]], float_format: str = "{:.3g}"
) -> str:
    """Aligned plain-text table. ``columns``: (key in each row, header); None → '—'."""

    def cell(value: Any) -> str:
        if value is None:
            return "—"
        if isinstance(value, float):
            return float_format.format(value)
        return str(value)

    body = [[cell(row.get(key)) for key, _ in columns] for row in rows]
    headers = [header for _, header in columns]
    widths = [max(len(h), *(len(r[i]) for r in body)) if body else len(h) for i, h in enumerate(headers)]
    line = "  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True))
    rule = "  ".join("-" * w for w in widths)
    return "\n".join([line, rule] + ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in body])


def invocation() -> dict[str, str]:
    """This run's ``date`` (UTC, ISO 8601) and ``command`` (script name and arguments)."""
    return {
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
    }


def write_json(
    path: str | Path,
    name: str,
    results: Any,
    settings: dict[str, Any] | None = None,
    extra_packages: Sequence[str] = (),
    machine: dict[str, Any] | None = None,
) -> Path:
    """Write ``{"benchmark", "date", "command", "machine", "settings", "results"}`` to ``path``;
    ``machine`` is the description taken when the run started (default: taken now)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "benchmark": name,
        **invocation(),
        "machine": machine or machine_description(extra_packages),
        "settings": settings or {},
        "results": results,
    }
    path.write_text(json.dumps(payload, indent=2, default=str) + "\n")
    return path
