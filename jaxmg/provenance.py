"""What a result was made from: the case's data (a hash of its files) and the code (the git revision)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import tomllib
from pathlib import Path

from jaxmg.grid.case import Case


def case_fingerprint(case: Case) -> str:
    """SHA-256 over the case's and its feeder's data files: each file's name, then a CSV table's bytes or a
    TOML file's parsed content (as canonical JSON), so that a comment or a reformatting of a TOML file does not
    change which case a run was trained on, and any changed value does."""
    digest = hashlib.sha256()
    folders = sorted({case.folder.resolve(), case.feeder.folder.resolve()})
    for folder in folders:
        for path in sorted(p for p in folder.iterdir() if p.suffix in {".csv", ".toml"}):
            digest.update(f"{folder.name}/{path.name}".encode())
            if path.suffix == ".toml":
                content = tomllib.loads(path.read_text())
                digest.update(json.dumps(content, sort_keys=True, default=str).encode())
            else:
                digest.update(path.read_bytes())
    return digest.hexdigest()


def git_revision() -> str:
    """The checkout's commit, or ``"unknown"`` outside a git checkout (an installed package)."""
    try:
        done = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10, cwd=Path(__file__).parent
        )
        return done.stdout.strip() or "unknown"
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"


__all__ = ["case_fingerprint", "git_revision"]
