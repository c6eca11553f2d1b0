"""The case fingerprint a run records: it follows the case's values, not its files' comments or layout."""

from __future__ import annotations

import shutil

import pytest

from jaxmg.grid.case import load_case, network_data_root
from jaxmg.provenance import case_fingerprint

pytestmark = pytest.mark.unit


def _copy(tmp_path):
    shutil.copytree(network_data_root() / "ieee123", tmp_path / "ieee123")
    shutil.copytree(network_data_root() / "ieee123_3mg", tmp_path / "ieee123_3mg")
    return tmp_path / "ieee123_3mg"


def test_a_comment_or_reformatting_of_a_toml_file_keeps_the_fingerprint(tmp_path):
    folder = _copy(tmp_path)
    before = case_fingerprint(load_case(folder))
    path = folder / "environment.toml"
    path.write_text("# a note a user added\n" + path.read_text().replace(" = ", "   =   "))
    assert case_fingerprint(load_case(folder)) == before


def test_a_changed_value_or_table_row_changes_the_fingerprint(tmp_path):
    folder = _copy(tmp_path)
    before = case_fingerprint(load_case(folder))
    toml = folder / "case.toml"
    toml.write_text(toml.read_text().replace("scale = 0.8", "scale = 0.79", 1))
    changed_toml = case_fingerprint(load_case(folder))
    assert changed_toml != before
    loads = tmp_path / "ieee123" / "spot_loads.csv"
    loads.write_text(loads.read_text().replace("1,Y-PQ,40,20", "1,Y-PQ,41,20", 1))
    assert case_fingerprint(load_case(folder)) not in {before, changed_toml}
