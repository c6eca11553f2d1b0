"""The README's first two lines are the commands users copy; CI must run exactly the second one."""

from __future__ import annotations

from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[1]


def _commands() -> list[str]:
    lines = ROOT.joinpath("README.md").read_text().splitlines()
    return [line.strip().strip("`") for line in lines[:2]]


def test_readme_opens_with_setup_and_test_commands():
    main_job, tests = _commands()
    assert main_job.startswith("python3 -m venv .venv && . .venv/bin/activate && pip install -e .")
    assert tests.endswith("python -m pytest -q")


def test_ci_runs_the_readme_test_command():
    ci = ROOT.joinpath(".ci", "run").read_text().splitlines()
    assert ci[-1].strip() == _commands()[1]
