"""The GLM export of a case on an imported OpenDSS feeder: each element's primitive matrix mapped onto the
GridLAB-D object with the same admittance, checked against the IEEE 13-node feeder's published data
(Kersting's line configurations and XFM-1), its refusals in one line, and GridLAB-D's steady state of the
export beside the JAX model's at every node-phase."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxmg.errors import DataError
from jaxmg.grid.case import load_case, network_data_root
from validate.gridlabd.glm_export import export_glm
from validate.gridlabd.grid import parse_complex

FEET_PER_MILE = 5280.0
_BLOCK = re.compile(r"object (\w+) \{\n(.*?)\}\n", re.S)


def _objects(glm: str) -> dict[str, tuple[str, dict[str, str]]]:
    """Every named object of a GLM: name -> (kind, properties)."""
    found = {}
    for kind, body in _BLOCK.findall(glm):
        props = dict(line.strip().rstrip(";").split(" ", 1) for line in body.splitlines() if line.strip())
        if "name" in props:
            found[props["name"]] = (kind, props)
    return found


@pytest.fixture(scope="module")
def ieee13_glm() -> dict[str, tuple[str, dict[str, str]]]:
    case = load_case("ieee13_2mg")
    return _objects(export_glm(case, np.ones((2, 3)) * np.exp(-2j * np.pi / 3 * np.arange(3)), stop_s=1.0))


def test_lines_carry_the_ieee_13_node_feeders_published_impedances_and_charging(ieee13_glm):
    # Kersting's configuration 601 (overhead, 3 phases) on 632-670, 667 ft; 607 (underground, phase A) on
    # 684-652, 800 ft: Ohm/mile and nF/mile as published, on lines exported one mile long.
    for name, length_ft, entries in [
        ("Line_632670", 667.0, {"z11": 0.3465 + 1.0179j, "z12": 0.1560 + 0.5017j, "z33": 0.3414 + 1.0348j}),
        ("Line_684652", 800.0, {"z11": 1.3425 + 0.5124j}),
    ]:
        kind, line = ieee13_glm[name]
        assert kind == "overhead_line" and line["length"] == "1 mile"
        config = ieee13_glm[line["configuration"]][1]
        for key, published in entries.items():
            exported = parse_complex(config[key])
            assert abs(exported - published * length_ft / FEET_PER_MILE) < 1e-6, (name, key)
    c607 = float(ieee13_glm[ieee13_glm["Line_684652"][1]["configuration"]][1]["c11"])
    assert c607 == pytest.approx(236.0 * 800.0 / FEET_PER_MILE, rel=1e-6)


def test_xfm1_loads_and_the_capacitor_keep_their_ratings_and_models(ieee13_glm):
    # XFM-1: 500 kVA, 4.16/0.48 kV, R 1.1 %, X 2 % on its rating, here on the case's 1000 kVA base.
    config = ieee13_glm["Transformer_xfm1_config"][1]
    assert config["connect_type"] == "WYE_WYE"
    primary = float(config["primary_voltage"].split()[0])
    secondary = float(config["secondary_voltage"].split()[0])
    assert primary / secondary == pytest.approx(4.16 / 0.48, rel=1e-6)
    assert float(config["resistance"]) == pytest.approx(0.011 * 2, rel=1e-4)
    assert float(config["reactance"]) == pytest.approx(0.02 * 2, rel=1e-4)
    # Load 646: delta B-C, constant impedance, 230 + j132 kVA at half load, on its bus's phases.
    load646 = ieee13_glm["Load_646"][1]
    assert load646["phases"] == "BCD" and float(load646["impedance_fraction_B"]) == 1.0
    assert float(load646["base_power_B"]) == pytest.approx(abs(230 + 132j) * 500.0, rel=1e-9)
    # Load 611: constant current on phase C, scaled from OpenDSS's 2.4 kV base to the node's 4.16/sqrt 3.
    load611 = ieee13_glm["Load_611"][1]
    assert float(load611["current_fraction_C"]) == 1.0
    assert float(load611["base_power_C"]) == pytest.approx(abs(170 + 80j) * 500.0 * 4160 / np.sqrt(3) / 2400)
    # Capacitor 1: 600 kvar at 4.16 kV, wye: 200 kvar per phase at 4.16 / sqrt 3 kV, as a constant impedance.
    cap = ieee13_glm["Capacitor_cap1"][1]
    assert parse_complex(cap["constant_impedance_A"]) == pytest.approx(-1j * 4160.0**2 / 3 / 200e3, rel=1e-6)


def test_only_the_dead_end_regulators_are_left_out_and_the_tie_stays_in(ieee13_glm):
    case = load_case("ieee13_2mg")
    names = {e.name.replace(".", "_") for e in case.feeder.elements}
    exported = names & set(ieee13_glm)
    # Out with the substation: its source and transformer; the regulators then carry no current.
    assert names - exported == {
        "Vsource_source", "Transformer_sub", "Transformer_reg1", "Transformer_reg2", "Transformer_reg3"
    }  # fmt: skip
    assert "Line_671692" in exported  # the tie between the two microgrids
    assert "n650" not in ieee13_glm and "nrg60" in ieee13_glm  # the regulators' far side, charging line 650-632


def _case_copy(tmp_path: Path) -> Path:
    for name in ("ieee13_dss", "ieee13_2mg"):
        shutil.copytree(network_data_root() / name, tmp_path / name)
    return tmp_path / "ieee13_2mg"


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_what_gridlabd_has_no_object_for_is_refused_in_one_line(tmp_path):
    folder = _case_copy(tmp_path)
    v = np.ones((2, 3), complex)
    _edit(
        tmp_path / "ieee13_dss" / "loads.csv",
        "Load.671,671.1 671.2 671.3,delta,3,1,",
        "Load.671,671.1 671.2 671.3,delta,3,4,",
    )
    with pytest.raises(DataError, match=r"loads\.csv, field 'model', value 'Load\.671: 4': voltage exponents"):
        export_glm(load_case(folder), v, stop_s=1.0)
    _edit(tmp_path / "ieee13_dss" / "loads.csv", "delta,3,4,", "delta,3,1,")
    # A magnetizing branch on XFM-1: its primary self-admittance no longer matches the ratio.
    table = tmp_path / "ieee13_dss" / "admittances.csv"
    rows = table.read_text().splitlines()
    k = next(i for i, r in enumerate(rows) if r.startswith("Transformer.xfm1,633.1,633.1,"))
    element, a, b, g, bs = rows[k].split(",")
    rows[k] = ",".join([element, a, b, str(float(g) * 1.01), bs])
    table.write_text("\n".join(rows) + "\n")
    with pytest.raises(DataError, match=r"value 'Transformer\.xfm1': .*magnetizing branch"):
        export_glm(load_case(folder), v, stop_s=1.0)


@pytest.mark.slow
@pytest.mark.cosim
def test_gridlabds_steady_state_of_the_export_matches_the_jax_model_at_every_node_phase(tmp_path):
    # DirectGridLabD holds one model per process: GridLAB-D runs in a process of its own, as in a replay.
    script = f"""
import numpy as np
from jaxmg.grid.case import load_case
from validate.gridlabd.grid import GridLabDGrid
from validate.gridlabd.jax_reference import gfm_terminal_phasors
case = load_case("ieee13_2mg")
grid = GridLabDGrid(case, gfm_terminal_phasors(case), {str(tmp_path)!r}, duration_s=1.5)
grid.start(1.0)
pairs = [(bus, p) for bus, phases in sorted(grid.bus_phases.items()) for p in phases]
np.savez({str(tmp_path / "v.npz")!r}, v=grid.all_node_voltages(pairs), pairs=np.array(pairs))
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    from jaxmg.grid.network import build_network
    from validate.gridlabd.jax_reference import steady_node_voltages

    case = load_case("ieee13_2mg")
    network = build_network(case)
    jax_voltage, _ = steady_node_voltages(case, network)
    saved = np.load(tmp_path / "v.npz")
    pairs = [tuple(p) for p in saved["pairs"]]
    assert len(pairs) == 35  # every node-phase of the island but the dead-end bus 650's
    rows = [network.info.node_phase_index[p] for p in pairs]
    # GridLAB-D settles to its own droop equilibrium from the JAX one (validate.gridlabd.grid): within 0.1 %.
    assert np.abs(np.abs(saved["v"]) - np.abs(jax_voltage[rows])).max() < 1e-3
