"""The transcribed IEEE 123-node data against the figures published in the IEEE PES document."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

pytestmark = pytest.mark.unit


def test_table_sizes(standard_case):
    feeder = standard_case.feeder
    assert len(feeder.lines) == 118  # the document's 117 plus segment 51-151 from its diagram
    assert [seg.note != "" for seg in feeder.lines].count(True) == 1
    assert (feeder.lines[-1].node_a, feeder.lines[-1].node_b) == ("51", "151")
    assert len(feeder.configurations) == 12
    assert len(feeder.loads) == 85
    assert len(feeder.capacitors) == 4
    assert len(feeder.switches) == 11
    assert [r.phases for r in feeder.regulators] == ["ABC", "A", "AC", "ABC"]
    assert [t.name for t in feeder.transformers] == ["XFM-1"]


def test_published_totals(standard_case):
    feeder = standard_case.feeder
    # The document's table: 38,750 ft of line in 117 segments (51-151 adds 500 ft).
    assert sum(seg.length_ft for seg in feeder.lines) == 38750 + 500
    assert Counter(seg.config for seg in feeder.lines) == Counter(
        {"9": 22, "11": 21, "3": 14, "1": 13, "6": 13, "10": 12, "2": 8, "4": 6, "12": 5, "7": 2, "8": 1, "5": 1}
    )
    assert Counter(load.model for load in feeder.loads) == Counter(
        {"Y-PQ": 56, "Y-I": 12, "Y-Z": 14, "D-PQ": 1, "D-Z": 1, "D-I": 1}
    )
    kw = np.sum([load.kw for load in feeder.loads], axis=0)
    kvar = np.sum([load.kvar for load in feeder.loads], axis=0)
    np.testing.assert_allclose(kw, [1420, 915, 1155])
    np.testing.assert_allclose(kvar, [775, 515, 630])  # 49c at 20 kvar, as in the IEEE spreadsheet
    assert sum(sum(c.kvar) for c in feeder.capacitors) == 750


def test_configuration_one_matrix(standard_case):
    cfg = standard_case.feeder.configurations["1"]
    z = np.array(cfg.z_ohm_per_mile)
    np.testing.assert_allclose(z[0, 0], 0.4576 + 1.0780j)
    np.testing.assert_allclose(z[1, 2], 0.1580 + 0.4236j)
    np.testing.assert_allclose(z, z.T)
    np.testing.assert_allclose(np.array(cfg.b_us_per_mile)[0], [5.6765, -1.8319, -0.6982])


@pytest.mark.parametrize("config, phases", [("7", "AC"), ("8", "AB"), ("10", "B"), ("12", "ABC")])
def test_configuration_phases(standard_case, config, phases):
    assert standard_case.feeder.configurations[config].phases == phases


def test_microgrid_partition(islanded_case, islanded_network):
    """The three islands left by opening the ties are the areas of DESIGN.md / the partition notes."""
    mg = islanded_network.info.microgrid_of_node
    expected = {
        1: {"149", "152", "250", "610", *map(str, range(1, 35)), *map(str, range(52, 67))},
        2: {"135", "151", "300", "197", *map(str, range(35, 52)), *map(str, range(101, 115))},
        3: {"160", "450", *map(str, range(67, 101))},
    }
    for number, nodes in expected.items():
        got = {node for node, m in mg.items() if m == number and node.isdigit()}
        assert got == nodes, number
    peak_kw = Counter()
    for load in islanded_case.feeder.loads:
        peak_kw[mg[load.node]] += sum(load.kw)
    assert peak_kw == Counter({1: 1310, 2: 1075, 3: 1105})
