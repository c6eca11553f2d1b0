"""The evaluation suite's families in environment.toml: own seeds, inherited ranges, one-line refusals."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from jaxmg.env.attacks import parse_test_distribution, parse_test_families
from jaxmg.errors import DataError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, network_data_root

pytestmark = pytest.mark.unit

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


def test_the_shape_coordination_and_criterion_families_draw_what_their_tables_say():
    data = _data()
    families = {f.name: f for f in parse_test_families(data, GFM_NUMBERS, PATH)}
    ramp, oscillating = families["ramp"].attacks, families["oscillating"].attacks
    assert (ramp.shape, ramp.ramp_s, ramp.dv_magnitude) == ("ramp", (1.0, 3.0), (0.02, 0.06))
    assert (oscillating.shape, oscillating.period_s, oscillating.dv_magnitude) == (
        "oscillating",
        (0.4, 1.5),
        (0.02, 0.05),
    )
    assert families["coordinated_2"].attacks.attacked_gfms == 2 and families["coordinated_3"].attacks.attacked_gfms == 3
    pset = families["pset"]
    assert pset.attacks.dv_magnitude == (0.0, 0.0) and pset.attacks.dp_magnitude == (0.1, 0.3)
    assert pset.criterion == "voltage_and_frequency"
    assert all(f.criterion == "voltage" for name, f in families.items() if name != "pset")
    new = ("ramp", "oscillating", "coordinated_2", "coordinated_3", "pset")
    assert [families[n].attacks.seed for n in new] == list(range(20261228, 20261233))
    assert all(families[n].cases == 200 for n in new)
    drawn = families["coordinated_3"].attacks.sample(families["coordinated_3"].cases)
    assert np.asarray(drawn.attacked).all() and len(drawn) == 200
    pset_drawn = pset.attacks.sample(50)
    assert not np.any(np.asarray(pset_drawn.dv))
    dp = np.abs(np.asarray(pset_drawn.dp)[np.asarray(pset_drawn.attacked)])
    assert dp.min() >= 0.1 and dp.max() <= 0.3


@pytest.mark.parametrize(
    ("table", "field", "value"),
    [
        ({"shape": "sawtooth"}, "test_families.a.shape", "sawtooth"),
        ({"shape": "ramp"}, "test_families.a.ramp_s", None),
        ({"shape": "ramp", "ramp_s": [0.0, 1.0]}, "test_families.a.ramp_s", [0.0, 1.0]),
        ({"shape": "ramp", "ramp_s": [2.0, 1.0]}, "test_families.a.ramp_s", [2.0, 1.0]),
        ({"shape": "oscillating", "period_s": "fast"}, "test_families.a.period_s", "fast"),
        ({"period_s": [0.4, 1.5]}, "test_families.a.period_s", [0.4, 1.5]),  # a step has no period
        ({"shape": "ramp", "ramp_s": [1, 2], "period_s": [1, 2]}, "test_families.a.period_s", [1, 2]),
        ({"attacked_gfms": 4}, "test_families.a.attacked_gfms", 4),
        ({"attacked_gfms": 0}, "test_families.a.attacked_gfms", 0),
        ({"attacked_gfms": 2.0}, "test_families.a.attacked_gfms", 2.0),
        ({"attacked_gfms": 2, "gfms": [1, 1]}, "test_families.a.attacked_gfms", 2),  # two distinct GFMs needed
        ({"criterion": "frequency"}, "test_families.a.criterion", "frequency"),
    ],
)
def test_a_bad_shape_coordination_or_criterion_is_refused_naming_file_field_and_value(table, field, value):
    data = {**_data(), "test_families": {"a": {"seed": 1, "cases": 4, **table}}}
    with pytest.raises(DataError) as error:
        parse_test_families(data, GFM_NUMBERS, Path("environment.toml"))
    assert (error.value.field, error.value.value) == (field, value)
    message = str(error.value)
    assert "\n" not in message and message.startswith("environment.toml, field") and field in message


def test_a_frequency_criterion_without_a_frequency_band_is_refused(tmp_path):
    from jaxmg.env.environment import load_env_config
    from jaxmg.grid.case import load_case

    text = PATH.read_text()
    case = load_case(DEFAULT_ISLANDED_CASE)
    assert load_env_config(case)[0].frequency_band_hz == 0.015
    folder = tmp_path / "case"
    shutil.copytree(case.folder, folder)
    shutil.copytree(case.folder.parent / "ieee123", tmp_path / "ieee123")
    start = text.index("[evaluation]")
    (folder / "environment.toml").write_text(text[:start])
    with pytest.raises(DataError) as error:
        load_env_config(load_case(folder))
    assert error.value.field == "test_families.pset.criterion" and "frequency_band_hz" in str(error.value)
    (folder / "environment.toml").write_text(text.replace("frequency_band_hz = 0.015", "frequency_band_hz = -1"))
    with pytest.raises(DataError) as error:
        load_env_config(load_case(folder))
    assert (error.value.field, error.value.value) == ("evaluation.frequency_band_hz", -1)
