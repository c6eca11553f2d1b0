"""Nothing lost, ever: a training run killed, on a full disk, started twice into one folder, or with a damaged
checkpoint either resumes to the uninterrupted run's result bit for bit or is refused in one line
(``tools/fault_injection.py``, one trial of each kind here; ``--trials 20`` before a release)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_one_trial_of_every_fault_resumes_exactly_or_is_refused_in_one_line(tmp_path):
    done = subprocess.run(
        [sys.executable, "tools/fault_injection.py", "--trials", "1", "--seed", "7", "--out", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((tmp_path / "faults.json").read_text())
    ran = {kind: row for kind, row in report["kinds"].items() if "not run" not in row}
    expected = {"sigkill", "concurrent", "truncated_array", "truncated_metadata", "missing_file"}
    assert set(ran) >= expected | ({"disk_full"} if os.geteuid() == 0 else set())
    for kind, row in ran.items():
        assert row["counts"]["anything else"] == 0 and row["lost"] == 0, (kind, row["trials"])
        assert sum(row["counts"].values()) == 1
    # A damaged newest checkpoint is passed over: the run resumes from the one before it, exactly.
    for kind in ("truncated_array", "truncated_metadata", "missing_file"):
        assert ran[kind]["counts"]["resumed exactly"] == 1, ran[kind]["trials"]
    assert "| concurrent | 1 | 1 | 0 | 0 | 0 |" in (tmp_path / "faults.md").read_text()
