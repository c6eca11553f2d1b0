"""Shared fixtures: cases and networks are built once per test session (they are immutable)."""

from __future__ import annotations

import pytest

from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case
from jaxmg.grid.network import build_network


@pytest.fixture(scope="session")
def standard_case():
    return load_case("ieee123")


@pytest.fixture(scope="session")
def islanded_case():
    return load_case(DEFAULT_ISLANDED_CASE)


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
    from jaxmg.env.environment import make

    return make(DEFAULT_ISLANDED_CASE)
