"""The soak benchmark's short form (benchmarks/soak.py): every fault the twins inject, at
rates high enough that each fires in a few hundred frames, and nothing lost beyond them —
every frame the loop produced is in its recording, every fault injected is reported (with
the same count), the recorder dropped nothing. The full soak's figures are in the README."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import soak


def test_short_soak_loses_nothing_beyond_the_injected_faults(tmp_path):
    out = tmp_path / "soak.json"
    results = soak.main(
        [
            "--frames",
            "600",
            "--session-frames",
            "300",
            "--window",
            "50",
            "--seed",
            "4",
            "--drop-every",
            "37",  # the sessions end (fault, divergence) before the full soak's 997th frame id
            "--out",
            str(out),
            "--wfs-timeout-rate",
            "0.01",
            "--wfs-stuck-rate",
            "0.01",
            "--science-timeout-rate",
            "0.01",
            "--slm-write-error-rate",
            "0.004",
            "--slm-disconnect-rate",
            "0.004",
        ]
    )
    totals = results["totals"]
    # The seed makes every kind fire; a draw that missed one would test less, so it is asserted.
    assert set(totals["faults_injected"]) == {
        "wfs_camera timeout",
        "wfs_camera stuck",
        "wfs_camera dropped",
        "science_camera timeout",
        "slm error",
        "slm disconnected",
    }
    assert totals["sessions_ended_by_slm_fault"] >= 2 and totals["frames_produced"] >= 600
    for session in results["sessions"]:
        assert session["telemetry_recorded"] == session["frames_produced"], session
        assert session["wfs_images_recorded"] == session["wfs_images_expected"], session
        assert session["faults_reported"] == session["faults_injected"], session
        assert session["recorder_dropped_messages"] == 0
    assert out.is_file() and results["memory"] and all(s["writer_rss_mib"] for s in results["memory"])
