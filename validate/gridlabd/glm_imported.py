"""The GridLAB-D objects of an islanded case on an imported OpenDSS feeder, from the same tables the JAX model
reads (:mod:`jaxmg.grid.imported`), element by element under its OpenDSS name.

Each element's primitive admittance matrix, as the OpenDSS engine gave it, is mapped onto the GridLAB-D object
with the same admittance, and checked to have that object's structure (to 1e-6 relative); an element whose
matrix has another structure is refused in one line naming it:

* a line (or switch) is a pi section: its series impedance matrix and shunt capacitance become a
  ``line_configuration`` (``z11..z33`` in Ohm/mile, ``c11..c33`` in nF/mile) of an ``overhead_line`` one mile
  long, so no line constant is re-derived;
* a two-winding transformer with phases wye-grounded on both sides, the same ratio on every phase and no
  magnetizing branch is a ``WYE_WYE`` ``transformer``: its ratio and its series impedance, referred to the
  secondary, come from the matrix;
* a shunt element (a capacitor bank, a reactor to ground) with a diagonal matrix is a constant-impedance
  ``load``;
* an element other than a line that carries no current in the island (a dead end: a node only it touches,
  holding no load or inverter, behind an element without shunt admittance there, such as the IEEE 13-node
  feeder's regulators once its substation is out) is left out, exactly.

Loads become GridLAB-D ZIP ``load`` objects: OpenDSS models 1 (constant PQ), 2 (constant Z), 3 (P constant, Q
constant Z), 5 (constant current) and 8 (ZIPV) split into their Z, I and PQ parts, each phase's part scaled
from OpenDSS's load voltage base (``kV``) to GridLAB-D's (the node's line-to-neutral voltage, times sqrt 3 on a
delta branch). What GridLAB-D's ZIP load has no form for: the CVR exponents of model 4 (refused), ZIPV's
cutoff voltage, and OpenDSS's load bands (constant impedance above ``vmaxpu`` and below ``vminpu``), which the
JAX model applies and GridLAB-D does not: the two engines agree while every load voltage stays inside its band.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from jaxmg.errors import DataError
from jaxmg.grid.case import Case
from jaxmg.grid.imported import GROUND, Element, ImportedFeeder, Load, node_phase
from jaxmg.grid.imported_network import energized_nodes, in_service_elements, load_branches, load_parts
from jaxmg.grid.tables import PHASES
from validate.gridlabd.glm_format import bus_objects, glm_complex, glm_object, node_name

# Relative: how closely a matrix must have the structure of the object it becomes. The engine's transformer
# matrices hold their ratios to about 1e-8 (single-precision arithmetic inside OpenDSS).
STRUCTURE_TOLERANCE = 1e-6
LINE_LENGTH_MILES = 1.0  # a line's whole impedance on one mile of its own configuration
# GridLAB-D's delta-load phase letters: the branch AB is _A, BC is _B, CA is _C.
DELTA_PHASE = {frozenset("AB"): "A", frozenset("BC"): "B", frozenset("CA"): "C"}


@dataclass(frozen=True)
class GridObjects:
    """The feeder part of a GLM (everything but the header, inverters and deltamode trigger), and what the rest
    of the export and the reader of a run need to know about its buses."""

    objects: list[str]
    bus_phases: dict[str, str]  # bus -> its phases, in ABC order
    bus_base_volts: dict[str, float]  # bus -> its line-to-neutral base voltage


def glm_name(opendss_name: str) -> str:
    """An OpenDSS element name as a GridLAB-D object name (letters, digits and underscores)."""
    return re.sub(r"[^0-9A-Za-z_]", "_", opendss_name)


def imported_grid_objects(case: Case, gfm_terminal_voltage: np.ndarray) -> GridObjects:
    """The buses, lines, transformers, shunts and loads of ``case``'s energized island.

    Args:
        case: an islanded case on an imported feeder.
        gfm_terminal_voltage: (n_gfm, 3) complex per-unit voltages the GFM buses' swing meters start at.

    Raises:
        DataError: naming the feeder table and the element GridLAB-D has no object for.
    """
    feeder = case.feeder
    assert isinstance(feeder, ImportedFeeder)
    elements = in_service_elements(case)
    energized = energized_nodes(case, elements)
    elements = [e for e in elements if any(n in energized for n in e.nodes)]
    loads = [load for load in feeder.loads if load.nodes[0] in energized]
    elements = _without_dead_ends(elements, loads, {inv.node for inv in case.inverters})
    bus_phases = _bus_phases(feeder, elements, loads)
    bases = {
        bus: feeder.node_kv_base_ln[f"{bus}.{_conductor(phases[0])}"] * 1000.0 for bus, phases in bus_phases.items()
    }
    objects = bus_objects(case, bus_phases, bases, gfm_terminal_voltage)
    for element in elements:
        objects += _element(feeder, element, bases, case.base.kva)
    objects += [_load(feeder, load, bases, case.load_scale) for load in loads]
    return GridObjects(objects, bus_phases, bases)


def _conductor(phase: str) -> str:
    return str(PHASES.index(phase) + 1)


def _without_dead_ends(elements: list[Element], loads: list[Load], inverter_buses: set[str]) -> list[Element]:
    """``elements`` less those that carry no current: an element other than a line with a node that nothing else
    touches (no other element, load or inverter) whose matrix, with that node left floating, leaves no admittance
    at its other nodes (the Schur complement vanishes). Repeated until none is left to drop."""
    held = {n for load in loads for n in load.nodes} | {f"{bus}.{k}" for bus in inverter_buses for k in (1, 2, 3)}
    kept = list(elements)
    changed = True
    while changed:
        changed = False
        touches: dict[str, int] = {}
        for element in kept:
            for node in set(element.nodes) - {GROUND}:
                touches[node] = touches.get(node, 0) + 1
        for element in kept:
            if element.cls == "line":
                continue  # a line is always exported, with its charging
            live = [k for k, n in enumerate(element.nodes) if n != GROUND]
            dead = [k for k in live if touches[element.nodes[k]] == 1 and element.nodes[k] not in held]
            rest = [k for k in live if k not in dead]
            if not dead or not rest:
                continue
            y = element.admittance
            y_dd = y[np.ix_(dead, dead)]
            if abs(np.linalg.det(y_dd)) == 0.0:
                continue
            schur = y[np.ix_(rest, rest)] - y[np.ix_(rest, dead)] @ np.linalg.solve(y_dd, y[np.ix_(dead, rest)])
            if np.abs(schur).max() <= STRUCTURE_TOLERANCE * np.abs(y).max():
                kept.remove(element)
                changed = True
                break
    return kept


def _bus_phases(feeder: ImportedFeeder, elements: list[Element], loads: list[Load]) -> dict[str, str]:
    """Each bus's phases: those of its nodes that the kept elements and loads touch; a bus with a conductor
    other than 1, 2, 3 (an ungrounded neutral) is refused."""
    found: dict[str, set[str]] = {}
    for where, name, nodes in [("elements.csv", e.name, e.nodes) for e in elements] + [
        ("loads.csv", load.name, load.nodes) for load in loads
    ]:
        for node in nodes:
            if node == GROUND:
                continue
            bus, phase = node_phase(node)
            if phase not in PHASES:
                raise DataError(
                    feeder.folder / where, None, name, node, "the GLM export takes phase conductors 1-3 and ground"
                )
            found.setdefault(bus, set()).add(phase)
    return {bus: "".join(p for p in PHASES if p in phases) for bus, phases in sorted(found.items())}


def _terminals(element: Element) -> tuple[list[int], list[int], str, str]:
    """A two-bus element's node positions per bus (ground left out) and its two buses, or a refusal."""
    buses: list[str] = []
    positions: dict[str, list[int]] = {}
    for k, node in enumerate(element.nodes):
        if node == GROUND:
            continue
        bus = node_phase(node)[0]
        if bus not in positions:
            buses.append(bus)
        positions.setdefault(bus, []).append(k)
    if len(buses) != 2:
        raise _refuse(element, f"joins {len(buses)} buses; the GLM export maps elements of one or two buses")
    return positions[buses[0]], positions[buses[1]], buses[0], buses[1]


def _refuse(element: Element, why: str) -> ValueError:
    return ValueError(f"{element.name}: {why}")


def _element(feeder: ImportedFeeder, element: Element, bases: dict[str, float], kva_base: float) -> list[str]:
    """The GridLAB-D objects of one element, by the structure of its matrix (module docstring)."""
    try:
        buses = {node_phase(n)[0] for n in element.nodes if n != GROUND}
        if len(buses) == 1:
            return [_shunt(element)]
        if element.cls == "line":
            return _line(element, feeder.frequency_hz)
        if element.cls == "transformer":
            return _transformer(element, bases, kva_base)
        raise _refuse(element, f"class {element.cls!r} has no GridLAB-D object in the GLM export")
    except ValueError as error:
        raise DataError(feeder.folder / "elements.csv", None, "element", element.name, str(error)) from None


def _close(a: np.ndarray, b: np.ndarray, scale: float) -> bool:
    return bool(np.abs(a - b).max(initial=0.0) <= STRUCTURE_TOLERANCE * scale)


def _phases_of(element: Element, positions: list[int]) -> list[str]:
    return [node_phase(element.nodes[k])[1] for k in positions]


def _line(element: Element, frequency_hz: float) -> list[str]:
    """A pi section as a one-mile ``overhead_line`` on a configuration of its own."""
    a, b, bus_a, bus_b = _terminals(element)
    phases = _phases_of(element, a)
    if phases != _phases_of(element, b) or len(set(phases)) != len(phases):
        raise _refuse(element, "its two ends carry different phases")
    y = element.admittance
    scale = float(np.abs(y).max())
    y_series = -y[np.ix_(a, b)]
    half_shunt = y[np.ix_(a, a)] - y_series
    if not (_close(y[np.ix_(a, a)], y[np.ix_(b, b)], scale) and _close(y[np.ix_(b, a)], -y_series, scale)):
        raise _refuse(element, "its matrix is not a symmetric pi section")
    if np.abs(half_shunt.real).max() > STRUCTURE_TOLERANCE * scale:
        raise _refuse(element, "has shunt conductance, which a GridLAB-D line does not take")
    z = np.linalg.inv(y_series) / LINE_LENGTH_MILES
    omega = 2.0 * math.pi * frequency_hz
    c_nf = 2.0 * half_shunt.imag / omega * 1e9 / LINE_LENGTH_MILES
    name = glm_name(element.name)
    config: dict[str, object] = {"name": f"{name}_config"}
    for i, pi in enumerate(phases):
        for j, pj in enumerate(phases):
            row, col = PHASES.index(pi) + 1, PHASES.index(pj) + 1
            config[f"z{row}{col}"] = glm_complex(complex(z[i, j]))
            config[f"c{row}{col}"] = f"{c_nf[i, j]:.12g}"
    line = {
        "name": name,
        "phases": "".join(p for p in PHASES if p in phases),
        "from": node_name(bus_a),
        "to": node_name(bus_b),
        "length": f"{LINE_LENGTH_MILES:g} mile",
        "configuration": f"{name}_config",
    }
    return [glm_object("line_configuration", config), glm_object("overhead_line", line)]


def _transformer(element: Element, bases: dict[str, float], kva_base: float) -> list[str]:
    """A three-phase wye-grounded two-winding transformer as a ``WYE_WYE`` transformer on ``kva_base``."""
    high, low, bus_high, bus_low = _terminals(element)
    phases = _phases_of(element, high)
    if sorted(phases) != list(PHASES) or sorted(_phases_of(element, low)) != list(PHASES):
        raise _refuse(element, "the GLM export maps three-phase transformers only")
    y = element.admittance
    scale = float(np.abs(y).max())
    order_low = [low[_phases_of(element, low).index(p)] for p in phases]
    y_hh, y_hl, y_ll = y[np.ix_(high, high)], y[np.ix_(high, order_low)], y[np.ix_(order_low, order_low)]
    if not all(_close(m - np.diag(np.diag(m)), np.zeros_like(m), scale) for m in (y_hh, y_hl, y_ll)):
        raise _refuse(element, "its phases are coupled (not wye-grounded on both sides)")
    ratio = -np.diag(y_ll) / np.diag(y_hl)
    if not (
        _close(ratio, np.full(3, ratio[0]), abs(ratio[0])) and abs(ratio[0].imag) <= STRUCTURE_TOLERANCE * abs(ratio[0])
    ):
        raise _refuse(element, "its phases have different or complex ratios")
    a = float(ratio[0].real)
    if not _close(np.diag(y_hh) * a**2, np.diag(y_ll), scale * a**2):
        raise _refuse(element, "has a magnetizing branch, which the GLM export does not map")
    v_secondary = bases[bus_low] * math.sqrt(3.0)
    z_pu = (1.0 / complex(np.diag(y_ll)[0])) / (v_secondary**2 / (kva_base * 1000.0))
    name = glm_name(element.name)
    config = {
        "name": f"{name}_config",
        "connect_type": "WYE_WYE",
        "install_type": "PADMOUNT",
        "power_rating": f"{kva_base:g} kVA",
        "primary_voltage": f"{a * v_secondary:.12g} V",
        "secondary_voltage": f"{v_secondary:.12g} V",
        "resistance": f"{z_pu.real:.12g}",
        "reactance": f"{z_pu.imag:.12g}",
    }
    transformer = {
        "name": name,
        "phases": "ABC",
        "from": node_name(bus_high),
        "to": node_name(bus_low),
        "configuration": f"{name}_config",
    }
    return [glm_object("transformer_configuration", config), glm_object("transformer", transformer)]


def _shunt(element: Element) -> str:
    """A shunt element with a diagonal matrix as a constant-impedance ``load`` on its bus."""
    live = [k for k, n in enumerate(element.nodes) if n != GROUND]
    y = element.admittance[np.ix_(live, live)]
    if not _close(y - np.diag(np.diag(y)), np.zeros_like(y), float(np.abs(y).max())):
        raise _refuse(element, "a shunt with coupled phases (delta), which the GLM export does not map")
    phases = _phases_of(element, live)
    props: dict[str, object] = {
        "name": glm_name(element.name),
        "parent": node_name(node_phase(element.nodes[live[0]])[0]),
        "phases": "".join(p for p in PHASES if p in phases) + "N",
    }
    for phase, admittance in zip(phases, np.diag(y), strict=True):
        if admittance != 0:
            props[f"constant_impedance_{phase}"] = glm_complex(1.0 / complex(admittance))
    return glm_object("load", props)


def _load(feeder: ImportedFeeder, load: Load, bases: dict[str, float], load_scale: float) -> str:
    """An OpenDSS load as a GridLAB-D ZIP ``load``: per branch its Z, I and PQ parts (module docstring)."""
    delta = load.connection == "delta"
    bus = node_phase(load.nodes[0])[0]
    per_phase = complex(load.kw, load.kvar) * 1000.0 * feeder.load_multiplier * load_scale / load.phases
    (z_p, z_q), parts = load_parts(load)
    kinds = {"Z": complex(per_phase.real * z_p, per_phase.imag * z_q), "I": 0j, "PQ": 0j}
    for p_share, q_share, p_exp, q_exp, is_current in parts:
        s = complex(per_phase.real * p_share, per_phase.imag * q_share)
        if is_current and (p_exp, q_exp) == (1.0, 1.0):
            kinds["I"] += s
        elif (p_exp, q_exp) == (0.0, 0.0):
            kinds["PQ"] += s
        elif (p_exp, q_exp) == (0.0, 2.0):
            kinds["PQ"] += s.real
            kinds["Z"] += 1j * s.imag
        else:
            raise DataError(
                feeder.folder / "loads.csv", None, "model", f"{load.name}: {load.model}",
                "voltage exponents that GridLAB-D's ZIP load has no form for",
            )  # fmt: skip
    v_gridlabd = bases[bus] * (math.sqrt(3.0) if delta else 1.0)
    ratio = v_gridlabd / load.v_base_volts
    scaled = {"Z": kinds["Z"] * ratio**2, "I": kinds["I"] * ratio, "PQ": kinds["PQ"]}
    props: dict[str, object] = {"name": glm_name(load.name), "parent": node_name(bus)}
    phases: list[str] = []
    for a, b in load_branches(load):
        if not delta and b != GROUND:
            raise DataError(
                feeder.folder / "loads.csv", None, "nodes", load.name, "a wye load's neutral must be ground"
            )
        ends = node_phase(a)[1] + ("" if b == GROUND else node_phase(b)[1])
        phases += list(ends)
        props |= _zip_phase(DELTA_PHASE[frozenset(ends)] if delta else ends, scaled)
    props["phases"] = "".join(p for p in PHASES if p in phases) + ("D" if delta else "N")
    props["nominal_voltage"] = f"{bases[bus]:.12g}"
    return glm_object("load", props)


ZIP_FRACTION = {"PQ": "power", "I": "current", "Z": "impedance"}


def _zip_phase(phase: str, parts: dict[str, complex]) -> dict[str, object]:
    """One phase of a ZIP load: its base power and each part's fraction and power factor (negative: leading)."""
    base = sum(abs(s) for s in parts.values())
    out: dict[str, object] = {f"base_power_{phase}": f"{base:.12g}"}
    for kind, s in parts.items():
        fraction = abs(s) / base if base else 0.0
        pf = math.copysign(max(abs(s.real) / abs(s), 1e-15), s.imag if s.imag else 1.0) if s else 1.0
        out[f"{ZIP_FRACTION[kind]}_fraction_{phase}"] = f"{fraction:.12g}"
        out[f"{ZIP_FRACTION[kind]}_pf_{phase}"] = f"{pf:.12g}"
    return out


__all__ = ["GridObjects", "glm_name", "imported_grid_objects"]
