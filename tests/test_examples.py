"""The examples run as a user runs them (small sizes), and the suite scores a third-party policy beside the
baselines (``evaluate.benchmark --external``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from jaxmg.errors import UsageError
from jaxmg.runs.external import check_spec

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _run(args: list[str], cwd: Path) -> str:
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=600, cwd=cwd)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_every_example_fits_in_60_lines():
    for example in sorted(EXAMPLES.glob("*.py")):
        assert len(example.read_text().splitlines()) <= 60, example.name


def test_an_external_policy_spec_is_checked_in_one_line(tmp_path):
    with pytest.raises(UsageError, match=r"--external nothing: expected MODULE:FACTORY or PATH\.py:FACTORY"):
        check_spec("nothing", "--external")
    with pytest.raises(UsageError, match=r"--external missing\.py:policy: no such file missing\.py"):
        check_spec("missing.py:policy", "--external")


@pytest.mark.slow
@pytest.mark.long  # CI's rejax training is test_ecosystem's; this one runs the example as a user does
def test_the_rejax_example_trains_scores_and_saves(tmp_path):
    out = _run([str(EXAMPLES / "rejax_sac.py"), "--total-steps", "4096", "--cases", "8"], tmp_path)
    assert "rejax SAC:" in out and "none:" in out and (tmp_path / "rejax_sac.msgpack").is_file()


@pytest.mark.slow
@pytest.mark.long  # out of CI's slow tier to keep the CI script in budget; `pytest -m long` runs it
def test_the_jaxmarl_and_gymnasium_examples_run(tmp_path):
    out = _run([str(EXAMPLES / "jaxmarl_independent.py"), "--generations", "2", "--population", "8"], tmp_path)
    assert "generation 2:" in out and "independent ES:" in out
    out = _run([str(EXAMPLES / "gymnasium_vector.py"), "--copies", "8", "--episodes", "1"], tmp_path)
    assert "env-steps/s" in out and "mean return" in out


@pytest.mark.slow
def test_the_suite_scores_an_external_policy_beside_the_baselines(tmp_path):
    (tmp_path / "zero_policy.py").write_text(
        "import jax.numpy as jnp\n\n\ndef policy(env, params):\n    return lambda obs: jnp.zeros(obs.shape[0])\n"
    )
    args = ["-m", "evaluate.benchmark", "--external", f"{tmp_path / 'zero_policy.py'}:policy", "--cases", "4"]
    args += ["--families", "noise_0p2", "--oracle-steps", "0", "--out", str(tmp_path / "suite")]
    _run(args, Path(__file__).resolve().parents[1])
    table = (tmp_path / "suite" / "suite.md").read_text()
    assert "external zero_policy:policy" in table and "no control" in table
