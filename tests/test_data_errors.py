"""Bad data fails loudly: every corruption raises a DataError that names the file, row, field and value."""

from __future__ import annotations

import csv
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxmg.errors import DataError
from jaxmg.grid.case import load_case, network_data_root
from jaxmg.grid.network import build_network

pytestmark = pytest.mark.unit

NOT_A_NUMBER = st.sampled_from(["", "abc", "nan", "inf", "1,5", "--2"])
NEGATIVE = st.floats(min_value=-1e4, max_value=-1e-3, allow_nan=False).map(lambda x: f"{x:.4g}")
NON_POSITIVE = st.one_of(NEGATIVE, st.just("0"))

# (file, column, strategy of bad cell values): each must be refused on the row it is written to.
CELL_CORRUPTIONS = [
    ("ieee123/line_segments.csv", "length_ft", st.one_of(NOT_A_NUMBER, NON_POSITIVE)),
    ("ieee123/line_segments.csv", "config", st.sampled_from(["13", "0", "x", "-1"])),
    ("ieee123/line_segments.csv", "node_a", st.just("")),
    ("ieee123/line_impedances.csv", "r_ohm_per_mile", NOT_A_NUMBER),
    ("ieee123/line_impedances.csv", "phase_i", st.sampled_from(["D", "N", "AB", ""])),
    ("ieee123/line_impedances.csv", "config", st.sampled_from(["13", "99"])),
    ("ieee123/line_configurations.csv", "phasing", st.sampled_from(["A A N", "X N", "N", ""])),
    ("ieee123/line_configurations.csv", "construction", st.sampled_from(["buried", ""])),
    ("ieee123/spot_loads.csv", "model", st.sampled_from(["Y-PR", "PQ", "D-X", ""])),
    ("ieee123/spot_loads.csv", "kw_1", st.one_of(NOT_A_NUMBER, NEGATIVE)),
    ("ieee123/spot_loads.csv", "kvar_3", NOT_A_NUMBER),
    ("ieee123/spot_loads.csv", "node", st.sampled_from(["9999", "x1", "1000"])),
    ("ieee123/capacitors.csv", "kvar_a", st.one_of(NOT_A_NUMBER, NEGATIVE)),
    ("ieee123/switches.csv", "normal_state", st.sampled_from(["half", "OPEN", "", "1"])),
    ("ieee123/regulators.csv", "phase", st.sampled_from(["D", "", "AB"])),
    ("ieee123/regulators.csv", "location", st.sampled_from(["7", "1"])),
    ("ieee123/regulators.csv", "pt_ratio", NON_POSITIVE),
    ("ieee123/transformers.csv", "kva", st.one_of(NOT_A_NUMBER, NON_POSITIVE)),
    ("ieee123/transformers.csv", "conn_low", st.sampled_from(["zigzag", ""])),
    ("ieee123_3mg/inverters.csv", "rating_kva", st.one_of(NOT_A_NUMBER, NON_POSITIVE)),
    ("ieee123_3mg/inverters.csv", "kind", st.sampled_from(["gfx", "GFM", ""])),
    ("ieee123_3mg/inverters.csv", "inverter", st.sampled_from(["0", "-1", "x"])),
    ("ieee123_3mg/gfm.csv", "x_filter_pu", st.one_of(NOT_A_NUMBER, NON_POSITIVE)),
    ("ieee123_3mg/gfm.csv", "kiv", NON_POSITIVE),
    ("ieee123_3mg/gfl.csv", "t_current_s", NON_POSITIVE),
]


def _copy_data(into: Path) -> Path:
    root = into / "network_data"
    shutil.copytree(network_data_root(), root)
    return root


def _rewrite_cell(path: Path, row_index: int, column: str, value: str) -> int:
    """Set one cell; returns the file line number of that row (header is line 1)."""
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
        header = list(rows[0].keys())
    rows[row_index][column] = value
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=header, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    return row_index + 2


def _load_everything(root: Path, case: str) -> None:
    build_network(load_case(root / case))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_cell_corruption_is_reported_with_its_location(data):
    relative, column, bad_values = data.draw(st.sampled_from(CELL_CORRUPTIONS), label="target")
    value = data.draw(bad_values, label="value")
    with tempfile.TemporaryDirectory() as tmp:
        root = _copy_data(Path(tmp))
        path = root / relative
        n_rows = sum(1 for _ in path.open()) - 1
        row_index = data.draw(st.integers(0, n_rows - 1), label="row")
        line = _rewrite_cell(path, row_index, column, value)
        case = "ieee123_3mg" if relative.startswith("ieee123_3mg") else "ieee123"
        with pytest.raises(DataError) as caught:
            _load_everything(root, case)
    error = caught.value
    assert (Path(error.file).name, error.row, error.field) == (path.name, line, column)
    assert path.name in str(error) and f"row {line}" in str(error) and repr(value) in str(error)


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize(
    "relative, old, new, field, value",
    [
        # a load on phase B of node 10, which carries phase A only
        ("ieee123/spot_loads.csv", "10,Y-I,20,10,0,0,0,0", "10,Y-I,20,10,5,0,0,0", "kw_2", 5.0),
        # a capacitor on phase B of node 88 (phase A only)
        ("ieee123/capacitors.csv", "88,50,0,0", "88,50,7,0", "kvar_b", 7.0),
        # a line whose configuration lacks a phase its neighbours need is caught through the load on it
        ("ieee123/line_segments.csv", "1,2,175,10,", "1,2,175,9,", "kw_2", 20.0),
        # a GFM on a single-phase node
        ("ieee123_3mg/inverters.csv", "1,1,gfm,13,", "1,1,gfm,10,", "node", "10"),
        # inverter set-point beyond its rating
        ("ieee123_3mg/inverters.csv", "2,1,gfl,28,350,280,80", "2,1,gfl,28,350,380,80", "p_set_kw", 380.0),
        # a GFM whose gfm.csv row was renumbered: the GFM without controls is named
        ("ieee123_3mg/gfm.csv", "\n4,", "\n44,", "inverter", 4),
    ],
)
def test_cross_table_errors(tmp_path, relative, old, new, field, value):
    root = _copy_data(tmp_path)
    _edit(root / relative, old, new)
    case = "ieee123_3mg" if relative.startswith("ieee123_3mg") else "ieee123"
    with pytest.raises(DataError) as caught:
        _load_everything(root, case)
    assert caught.value.field == field
    assert caught.value.value == value


@pytest.mark.parametrize(
    "case, old, new, field",
    [
        ("ieee123_3mg", '"151-300" = "closed"', '"151-301" = "closed"', "switches.151-301"),
        ("ieee123_3mg", "4 = { A = 0, B = 0, C = 0 }", "4 = { A = 0, B = 0, C = 40 }", "regulator_taps.4.C"),
        ("ieee123_3mg", "4 = { A = 0, B = 0, C = 0 }", "4 = { A = 0, B = 0 }", "regulator_taps.4.C"),
        ("ieee123_3mg", "scale = 0.8", "scale = -1", "loads.scale"),
        ("ieee123_3mg", "scale = 0.8", 'scale = "high"', "loads.scale"),
        ("ieee123_3mg", 'tie_switches = ["18-135",', 'tie_switches = ["18-136",', "microgrids.tie_switches"),
        # without the substation the standard case's loads have no source at all
        ("ieee123", "[switches]", '[switches]\n"150-149" = "open"', "switches"),
        # the 150-149 regulator in service needs its taps
        ("ieee123", "1 = { A = 7, B = 7, C = 7 }", "", "regulator_taps.1"),
    ],
)
def test_case_errors(tmp_path, case, old, new, field):
    root = _copy_data(tmp_path)
    _edit(root / case / "case.toml", old, new)
    with pytest.raises(DataError) as caught:
        _load_everything(root, case)
    assert caught.value.field == field
    assert "case.toml" in str(caught.value)


def test_load_behind_an_open_switch_is_an_island_without_source(tmp_path):
    root = _copy_data(tmp_path)
    _edit(root / "ieee123" / "spot_loads.csv", "\n1,Y-PQ,40,20,", "\n251,Y-PQ,40,20,")
    with pytest.raises(DataError, match="no source"):
        _load_everything(root, "ieee123")


def test_unknown_case_lists_the_known_ones():
    with pytest.raises(DataError, match="ieee123_3mg"):
        load_case("ieee999")


def test_a_dead_lateral_without_loads_is_dropped_and_reported(tmp_path, capsys, monkeypatch):
    from jaxmg.grid.powerflow.__main__ import main

    root = _copy_data(tmp_path)
    with (root / "ieee123" / "line_segments.csv").open("a") as handle:
        handle.write("998,999,100,1,a segment joined to nothing\n")
    network = build_network(load_case(root / "ieee123"))
    assert network.info.deenergized_nodes == ("998", "999")
    assert ("998", "A") not in network.info.node_phase_index
    monkeypatch.setenv("JAXMG_NETWORK_DATA", str(root))
    assert main(["--case", "ieee123"]) == 0
    assert "de-energized (no path to a source, no load): 998, 999" in capsys.readouterr().out
