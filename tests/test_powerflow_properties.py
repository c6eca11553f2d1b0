"""Properties of the power flow: its solution does not depend on the order in which the feeder's files list
the line segments and the loads."""

from __future__ import annotations

import csv
import shutil
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxmg.grid import powerflow as pf
from jaxmg.grid.case import load_case, network_data_root
from jaxmg.grid.network import build_network
from jaxmg.grid.network_model import unsplit

pytestmark = pytest.mark.unit

FEEDER = network_data_root() / "ieee123"
SEGMENTS = len((FEEDER / "line_segments.csv").read_text().splitlines()) - 1
LOADS = len((FEEDER / "spot_loads.csv").read_text().splitlines()) - 1


def _rewrite_rows(path: Path, order: list[int]) -> None:
    with path.open(newline="") as file:
        rows = list(csv.reader(file))
    header, body = rows[0], rows[1:]
    with path.open("w", newline="") as file:
        csv.writer(file, lineterminator="\n").writerows([header, *(body[k] for k in order)])


def _voltages_by_node_phase(case) -> dict[str, complex]:
    network = build_network(case)
    inputs = pf.nominal_inputs(network)
    solution = jax.jit(pf.solve)(network, inputs)
    assert bool(solution.converged)
    voltages = unsplit(np.asarray(pf.node_voltages(network, inputs, solution)))
    return dict(zip(network.info.node_phases, voltages, strict=True))


@pytest.fixture(scope="module")
def reference(standard_case) -> dict[str, complex]:
    return _voltages_by_node_phase(standard_case)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(segments=st.permutations(range(SEGMENTS)), loads=st.permutations(range(LOADS)))
def test_the_solution_does_not_depend_on_the_order_of_the_feeders_rows(reference, segments, loads):
    with tempfile.TemporaryDirectory() as folder:
        copy = Path(folder) / "ieee123"
        shutil.copytree(FEEDER, copy)
        _rewrite_rows(copy / "line_segments.csv", list(segments))
        _rewrite_rows(copy / "spot_loads.csv", list(loads))
        permuted = _voltages_by_node_phase(load_case(copy))
    assert permuted.keys() == reference.keys()
    worst = max(abs(permuted[k] - reference[k]) for k in reference)
    # float32: a different stamping order of the admittance matrix changes only the rounding of its sums.
    assert worst < 1e-5, worst
