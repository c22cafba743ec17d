"""Installing a fixture distribution for real (pip, into a target folder) and running benchctl
with that folder on PYTHONPATH, so a plugin is found through its entry point alone."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path


def pip_install_target(fixture: Path, root: Path) -> Path:
    """``fixture`` installed with pip into ``root/site`` (built from a copy, so the build leaves
    nothing in the source tree); returns the folder to put on PYTHONPATH."""
    source = shutil.copytree(fixture, root / "src")
    target = root / "site"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "--no-build-isolation",
            "--no-index",
            "--quiet",
            "--target",
            str(target),
            str(source),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    return target


def benchctl(
    args: list[str], cwd: Path, pythonpath: Path | None = None, timeout: float = 120
) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(pythonpath), env.get("PYTHONPATH")]))
    return subprocess.run(
        [sys.executable, "-m", "benchctl", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
