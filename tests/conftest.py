"""Shared fixtures: cases and networks are built once per test session (they are immutable).

The tests share one persistent JAX compilation cache (``.jax_cache`` in the checkout, or
``$JAX_COMPILATION_CACHE_DIR``): the commands that tests start as subprocesses, and the test workers, compile
the same programs, and a program compiled once is read back by the others (every program, however quickly it
compiled: the subprocesses compile many small ones). It is set before JAX is imported, in the environment, so
that subprocesses inherit it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")  # the many small programs too

import pytest

from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case
from jaxmg.grid.network import build_network


@pytest.fixture(scope="session")
def standard_case():
    return load_case("ieee123")


@pytest.fixture(scope="session")
def islanded_case():
    return load_case(DEFAULT_ISLANDED_CASE)


@pytest.fixture
def edited_case(tmp_path, islanded_case):
    """``edit(old, new, count=-1)``: a copy of the islanded case (and its feeder) in ``tmp_path`` whose
    ``environment.toml`` has ``old`` (which must be there) replaced by ``new``, loaded."""

    def edit(old: str, new: str, count: int = -1):
        folder = tmp_path / "case"
        shutil.copytree(islanded_case.folder, folder)
        shutil.copytree(islanded_case.folder.parent / "ieee123", tmp_path / "ieee123")
        path = folder / "environment.toml"
        text = path.read_text()
        assert old in text
        path.write_text(text.replace(old, new, count))
        return load_case(folder)

    return edit


@pytest.fixture(scope="session")
def standard_network(standard_case):
    return build_network(standard_case)


@pytest.fixture(scope="session")
def islanded_network(islanded_case):
    return build_network(islanded_case)


@pytest.fixture(scope="session")
def islanded_steady(islanded_case, islanded_network):
    from jaxmg.grid.steady_state import solve_islanded

    return solve_islanded(islanded_case, islanded_network)


# train.fedsac flags of a short run shared by the CLI tests: 8 envs, 400 iterations, a checkpoint every 100.
TRAIN_ARGS = (
    "--n-envs",
    "8",
    "--total-steps",
    "3200",
    "--chunk",
    "25",
    "--checkpoint-every",
    "100",
    "--random-steps",
    "320",
    "--batch-size",
    "64",
    "--buffer-size",
    "4000",
    "--quiet",
)


@pytest.fixture(scope="session")
def train_args() -> list[str]:
    return list(TRAIN_ARGS)


@pytest.fixture(scope="session")
def env_and_params():
    """The default case's environment with its owners always armed (``arming_level`` 0, the paper's), so that
    a test of the physics, the reward or a controller sees every correction it sends; tests/test_arming.py
    tests the alarm itself."""
    from jaxmg.env.environment import make

    return make(DEFAULT_ISLANDED_CASE, arming_level=0.0)
