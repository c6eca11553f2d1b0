"""The evaluation suite's families in environment.toml: own seeds, inherited ranges, one-line refusals."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from jaxmg.env.attacks import parse_test_distribution, parse_test_families
from jaxmg.errors import DataError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, network_data_root

PATH = network_data_root() / DEFAULT_ISLANDED_CASE / "environment.toml"
GFM_NUMBERS = (1, 4, 7)


def _data() -> dict:
    return tomllib.loads(PATH.read_text())


def test_the_shipped_families_draw_from_seeds_of_their_own():
    data = _data()
    families = parse_test_families(data, GFM_NUMBERS, PATH)
    test = parse_test_distribution(data, GFM_NUMBERS, PATH)
    names = [f.name for f in families]
    assert names[0] == "shipped" and families[0].attacks == test  # the paper's test, unchanged
    assert len({f.attacks.seed for f in families}) == len(families)
    pool_free = [f for f in families if f.name != "shipped"]
    assert all(f.attacks.seed != test.seed for f in pool_free)
    withdrawn = families[names.index("withdrawn")]
    assert withdrawn.attacks.duration_s == (0.5, 2.0)
    assert withdrawn.attacks.dv_magnitude == test.dv_magnitude  # a key left out keeps [test_attacks]'s value


@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"a": {"cases": 4}}, "test_families.a.seed"),
        ({"a": {"seed": 1, "cases": 0}}, "test_families.a.cases"),
        ({"a": {"seed": 1, "cases": 4, "faults": 3}}, "test_families.a.faults"),
        ({"a": {"seed": 1, "cases": 4, "faults": {"noise": "high"}}}, "test_families.a.faults.noise"),
        ({"a": {"seed": 1, "cases": 4}, "b": {"seed": 1, "cases": 4}}, "test_families.b.seed"),
        ({"a": {"seed": 1, "cases": 4, "dv_magnitude": [0.1]}}, "test_families.a.dv_magnitude"),
    ],
)
def test_a_bad_family_is_refused_naming_its_field(table, field):
    data = {**_data(), "test_families": table}
    with pytest.raises(DataError) as error:
        parse_test_families(data, GFM_NUMBERS, Path("environment.toml"))
    assert error.value.field == field
    assert "\n" not in str(error.value)
