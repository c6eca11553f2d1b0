"""Write an islanded case from ``network_data/`` as a GridLAB-D model: the same grid the JAX model solves.

A case on an imported OpenDSS feeder gets its feeder's objects from :mod:`validate.gridlabd.glm_imported`
(each element's primitive matrix mapped onto a GridLAB-D object); the header, the inverters and the deltamode
trigger below are the same for both. A hand-built feeder, element by element (GridLAB-D 6 powerflow/generators
semantics):

* lines: ``overhead_line`` / ``underground_line`` on a ``line_configuration`` that gives the phase impedance
  matrix directly (``z11..z33`` in Ohm/mile, ``c11..c33`` in nF/mile, ``line_capacitance true``), so no
  conductor or spacing data is re-derived;
* loads: one ``load`` per spot load in GridLAB-D's ZIP form (``base_power``, a fraction of 1 on the load's own
  model, ``pf``), whose constant-current part keeps its power-factor angle relative to the voltage, as the IEEE
  model and the JAX model do; delta loads use phases ``ABCD`` (``_A/_B/_C`` are AB/BC/CA, referred to the
  line-to-line voltage);
* capacitors: fixed banks (``control MANUAL``, switches closed), constant admittances;
* switches and regulators: closed ``switch`` objects and ``regulator`` objects under ``Control MANUAL`` at the
  case's taps (GridLAB-D adds its 1e-4 Ohm default series resistance to both);
* XFM-1: a ``transformer`` on its own kVA base;
* inverters: ``inverter_dyn`` objects in deltamode, GFMs ``GRID_FORMING`` in ``PSET_MODE`` on meters (GFM 1's
  ``bustype SWING``, the others ``SWING_PQ``: an islanded feeder has no other source), GFLs
  ``GFL_CURRENT_SOURCE`` with their P/Q set-points and current-loop time constant.

Initialization. At its first deltamode step ``inverter_dyn`` overwrites a GFM's ``Vset`` and ``Pset`` with the
values that make the power-flow operating point an equilibrium (``Vset = V_avg + mq Q``, ``Pset = P``). The
export therefore starts the swing meters at given terminal voltages (the JAX droop steady state), so that
the initial power flow lands on the case's operating point; the replay then writes the case's own ``Vset``,
and GridLAB-D settles to its own equilibrium from there (see :mod:`validate.gridlabd.grid`).

Deltamode starts 1 ms after the start, triggered by a player on an unloaded probe load. Stepping (measured
with the wheel, ``validate/README.md``): one API ``step()`` runs one deltamode *episode*, which GridLAB-D
continues until every ``inverter_dyn`` reports convergence. With the default criteria that is one step while
the grid is steady, but after a set-point write it is tens of steps (and 0.4 s of wall time) reported as one
millisecond: transients come out compressed. The export therefore gives every inverter convergence criteria
it always meets (``TIME_ACCURATE_CRITERIA``): each ``step()`` is then one 1 ms step, and the voltage loop
follows the JAX trajectory (GFM EMF within 1e-3 pu over 0.5 s after a -5 % Vset step). What remains off the
clock in that mode: GridLAB-D re-initializes the inverters at every deltamode entry, so their measurement
filters carry no lag, and the GFM angles only take up the P-f droop's drift at each whole second
(:mod:`validate.gridlabd.grid` handles that step). ``deltamode_forced_always`` is not used: with it one
``step()`` ran the whole simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jaxmg.grid.case import Case, Inverter
from jaxmg.grid.network import topology
from jaxmg.grid.tables import PHASES
from validate.gridlabd.glm_format import bus_objects, glm_complex, glm_module, glm_object, inverter_name, node_name
from validate.gridlabd.glm_imported import imported_grid_objects

START_TIME = "2026-01-01 00:00:00"
TIMEZONE = "UTC0"
TRIGGER_OBJECT = "deltamode_trigger"
ZIP_FRACTION = {"PQ": "power_fraction", "I": "current_fraction", "Z": "impedance_fraction"}
GFL_MODE = "GFL_CURRENT_SOURCE"
# Limits an inverter_dyn always meets, so every deltamode episode ends after its step (module docstring).
TIME_ACCURATE_CRITERIA = {
    "voltage_convergence_criterion": "1e9",
    "frequency_convergence_criterion": "1e9",
    "current_convergence_criterion": "1e9",
}


def _clock(stop_s: float) -> str:
    whole = math.ceil(stop_s) + 1
    stop = f"2026-01-01 00:{whole // 60:02d}:{whole % 60:02d}"
    return f"clock {{\n    timezone {TIMEZONE};\n    starttime '{START_TIME}';\n    stoptime '{stop}';\n}}\n"


@dataclass(frozen=True)
class ExportedModel:
    """A GLM and what a reader of its run needs: each exported bus's phases and line-to-neutral base (V)."""

    text: str
    bus_phases: dict[str, str]
    bus_base_volts: dict[str, float]


def export_glm(case: Case, gfm_terminal_voltage: np.ndarray, **options) -> str:
    """The GLM text of :func:`export_model` (same arguments)."""
    return export_model(case, gfm_terminal_voltage, **options).text


def export_model(
    case: Case,
    gfm_terminal_voltage: np.ndarray,
    *,
    stop_s: float,
    dt_s: float = 1e-3,
    trigger_file: str = "deltamode_trigger.player",
    time_accurate: bool = True,
) -> ExportedModel:
    """The GLM of the islanded ``case``, on a hand-built or an imported feeder (:mod:`validate.gridlabd.glm_imported`).

    Args:
        case: an islanded case (no stiff source).
        gfm_terminal_voltage: (n_gfm, 3) complex per-unit phase voltages at the GFM terminals that the initial
            power flow holds (e.g. the JAX droop steady state).
        stop_s: simulated seconds the run must cover.
        dt_s: the deltamode step.
        trigger_file: where GridLAB-D finds :func:`trigger_player`'s text.
        time_accurate: give every ``inverter_dyn`` convergence criteria it always meets (see the module
            docstring); ``False`` keeps GridLAB-D's defaults, whose API steps compress transients.

    Returns:
        The model (header and clock, the feeder's objects, inverters and the deltamode trigger, in that order)
        with its buses' phases and bases.

    Raises:
        ValueError: for a case with a stiff source, terminal voltages of another shape, or a regulator off
            its neutral tap.
    """
    if case.source is not None:
        raise ValueError(f"case {case.name} has a stiff source; the GridLAB-D export is for islanded cases")
    gfm_terminal_voltage = np.asarray(gfm_terminal_voltage, complex)
    if gfm_terminal_voltage.shape != (len(case.gfms), 3):
        raise ValueError(f"gfm_terminal_voltage must be ({len(case.gfms)}, 3), got {gfm_terminal_voltage.shape}")
    if case.imported:
        grid = imported_grid_objects(case, gfm_terminal_voltage)
        feeder_objects, bus_phases, bases = grid.objects, grid.bus_phases, grid.bus_base_volts
    else:
        feeder_objects, bus_phases, bases = _hand_built_objects(case, gfm_terminal_voltage)
    probe = min(bus_phases, key=_node_key)
    text = "".join(
        [
            _header(case, stop_s, round(dt_s * 1e9)),
            *feeder_objects,
            *_inverters(case, TIME_ACCURATE_CRITERIA if time_accurate else {}),
            *_deltamode_trigger(probe, bus_phases[probe], bases[probe], trigger_file),
        ]
    )
    return ExportedModel(text, bus_phases, bases)


def exported_node_phases(case: Case, node_phases) -> list[tuple[str, str]]:
    """Those of ``node_phases`` (e.g. the JAX network's) that the export of ``case`` holds: all but a left-out
    dead end's (:mod:`validate.gridlabd.glm_imported`)."""
    buses = export_model(case, np.ones((len(case.gfms), 3), complex), stop_s=1.0).bus_phases
    return [(bus, phase) for bus, phase in node_phases if phase in buses.get(bus, "")]


def _hand_built_objects(case: Case, gfm_terminal_voltage: np.ndarray) -> tuple[list[str], dict[str, str], dict]:
    """The objects of a hand-built feeder's energized island in the module docstring's order, each energized
    node's phases and its line-to-neutral base voltage."""
    v_ln = case.base.kv_ll * 1000.0 / math.sqrt(3.0)
    topo = topology(case)
    phases = _node_phases(topo)
    bus_phases = {node: phases[node] for node in sorted(topo.energized, key=_node_key)}
    bases = dict.fromkeys(topo.energized, v_ln)  # every energized node at the feeder's base, ...
    for x in topo.transformers:
        bases[x.node_low] = x.kv_low * 1000.0 / math.sqrt(3.0)  # ... a transformer's secondary at its own
    objects = [
        *_line_configurations(case, topo),
        *bus_objects(case, bus_phases, bases, gfm_terminal_voltage),
        *_lines(case, topo),
        *_links(topo, phases, v_ln),
        *_transformers(topo),
        *_capacitors(case, topo, phases, v_ln),
        *_loads(case, topo, v_ln),
    ]
    return objects, bus_phases, bases


def _header(case: Case, stop_s: float, dt_ns: int) -> str:
    """The provenance comment, the clock, the global settings and the powerflow, generators and tape modules."""
    return "".join(
        [
            f"// {case.name}: {case.description}. Written by validate.gridlabd.glm_export from "
            f"network_data/{case.name}.\n",
            _clock(stop_s),
            "#set double_format=%+.12lg\n#set complex_format=%+.12lg%+.12lg%c\n",
            "#set relax_naming_rules=1\n",
            f"#set deltamode_timestep={dt_ns}\n",
            "#set deltamode_iteration_limit=10\n",
            "module tape;\n",
            glm_module(
                "powerflow",
                {
                    "solver_method": "NR",
                    "line_capacitance": "true",
                    "enable_subsecond_models": "true",
                    "all_powerflow_delta": "true",
                    "deltamode_timestep": f"{dt_ns}",
                    "NR_iteration_limit": 100,
                },
            ),
            glm_module("generators", {"enable_subsecond_models": "true", "deltamode_timestep": f"{dt_ns}"}),
        ]
    )


def _line_configurations(case: Case, topo) -> list[str]:
    """One ``line_configuration`` per line configuration in use: the phase impedance matrix (Ohm/mile) and the
    shunt capacitances (nF/mile) of the phases it has."""
    out = []
    for config in sorted({ln.segment.config for ln in topo.lines}, key=int):
        cfg = case.feeder.configurations[config]
        props: dict[str, object] = {"name": f"cfg{config}"}
        for i, pi in enumerate(PHASES):
            for j, pj in enumerate(PHASES):
                if pi in cfg.phases and pj in cfg.phases:
                    props[f"z{i + 1}{j + 1}"] = glm_complex(complex(cfg.z_ohm_per_mile[i][j]))
                    c_nf = cfg.b_us_per_mile[i][j] * 1e3 / (2.0 * math.pi * case.base.frequency_hz)
                    props[f"c{i + 1}{j + 1}"] = f"{c_nf:.12g}"
        out.append(glm_object("line_configuration", props))
    return out


def _lines(case: Case, topo) -> list[str]:
    """Each line segment as an ``overhead_line`` or ``underground_line`` on its configuration."""
    out = []
    for ln in topo.lines:
        underground = case.feeder.configurations[ln.segment.config].construction.startswith("u")
        out.append(
            glm_object(
                "underground_line" if underground else "overhead_line",
                {
                    "name": f"line_{ln.node_a}_{ln.node_b}",
                    "phases": ln.phases,
                    "from": node_name(ln.node_a),
                    "to": node_name(ln.node_b),
                    "length": f"{ln.segment.length_ft:.12g} ft",
                    "configuration": f"cfg{ln.segment.config}",
                },
            )
        )
    return out


def _links(topo, phases: dict[str, str], v_ln: float) -> list[str]:
    """Each switch as a closed ``switch``, each regulator as a ``regulator`` under manual control at its neutral
    tap (the only one the export maps; any other is refused)."""
    out = []
    for link in topo.links:
        name = link.name.replace(" ", "_")
        if link.name.startswith("switch"):
            link_phases = "".join(p for p in PHASES if p in phases[link.parent] and p in phases[link.child])
            out.append(
                glm_object(
                    "switch",
                    {
                        "name": name,
                        "phases": link_phases,
                        "from": node_name(link.parent),
                        "to": node_name(link.child),
                        "status": "CLOSED",
                    },
                )
            )
            continue
        if any(abs(ratio - 1.0) > 1e-12 for ratio in link.ratios.values()):
            # GridLAB-D's type-B tap sign convention is not mapped onto the case's; refuse, don't guess.
            raise ValueError(f"{link.name}: the GLM export supports regulators at neutral (tap 0) only")
        out += _regulator(link, name, v_ln)
    return out


def _regulator(link, name: str, v_ln: float) -> list[str]:
    """A regulator at its neutral tap: its ``regulator_configuration`` and the ``regulator`` itself."""
    config = {
        "name": f"{name}_config",
        "connect_type": "WYE_WYE",
        "Control": "MANUAL",
        "raise_taps": 16,
        "lower_taps": 16,
        "regulation": 0.1,
        "band_center": f"{v_ln:.12g}",
        "band_width": 2.0,
    }
    config.update({f"tap_pos_{p}": 0 for p in PHASES})
    regulator = {
        "name": name,
        "phases": "".join(sorted(link.ratios)),
        "from": node_name(link.parent),
        "to": node_name(link.child),
        "configuration": f"{name}_config",
    }
    return [glm_object("regulator_configuration", config), glm_object("regulator", regulator)]


def _transformers(topo) -> list[str]:
    """Each transformer (XFM-1) on its own kVA base: its ``transformer_configuration`` and the ``transformer``."""
    out = []
    for x in topo.transformers:
        config = {
            "name": f"{x.name}_config",
            "connect_type": f"{x.conn_high.upper()}_{x.conn_low.upper()}",
            "install_type": "PADMOUNT",
            "power_rating": f"{x.kva:g} kVA",
            "primary_voltage": f"{x.kv_high * 1000:g} V",
            "secondary_voltage": f"{x.kv_low * 1000:g} V",
            "resistance": f"{x.r_pct / 100:.12g}",
            "reactance": f"{x.x_pct / 100:.12g}",
        }
        transformer = {
            "name": x.name,
            "phases": "ABC",
            "from": node_name(x.node_high),
            "to": node_name(x.node_low),
            "configuration": f"{x.name}_config",
        }
        out += [glm_object("transformer_configuration", config), glm_object("transformer", transformer)]
    return out


def _capacitors(case: Case, topo, phases: dict[str, str], v_ln: float) -> list[str]:
    """Each energized capacitor bank as a fixed ``capacitor`` (manual control, its phases' switches closed)."""
    out = []
    for cap in case.feeder.capacitors:
        if cap.node not in topo.energized:
            continue
        connected = "".join(p for p, kvar in zip(PHASES, cap.kvar, strict=True) if kvar)
        props = {
            "name": f"cap_{cap.node}",
            "parent": node_name(cap.node),
            "phases": phases[cap.node] + "N",
            "phases_connected": connected + "N",
            "control": "MANUAL",
            "cap_nominal_voltage": f"{v_ln:.12g}",
            "nominal_voltage": f"{v_ln:.12g}",
        }
        for p, kvar in zip(PHASES, cap.kvar, strict=True):
            if kvar:
                props[f"capacitor_{p}"] = f"{kvar * 1000:.12g}"
                props[f"switch{p}"] = "CLOSED"
        out.append(glm_object("capacitor", props))
    return out


def _loads(case: Case, topo, v_ln: float) -> list[str]:
    """Each energized spot load as a ``load`` in GridLAB-D's ZIP form: per loaded phase its apparent power
    (scaled by the case's load scale), the whole of it in the load's own model, and its power factor."""
    out = []
    for load in case.feeder.loads:
        if load.node not in topo.energized:
            continue
        delta = load.connection == "delta"
        props = {
            "name": f"load_{load.node}",
            "parent": node_name(load.node),
            "phases": "ABCD"
            if delta
            else "".join(p for p, kw, kvar in zip(PHASES, load.kw, load.kvar, strict=True) if kw or kvar) + "N",
            "nominal_voltage": f"{v_ln:.12g}",
        }
        for p, kw, kvar in zip(PHASES, load.kw, load.kvar, strict=True):
            s = complex(kw, kvar) * case.load_scale * 1000.0
            if not s:
                continue
            pf = s.real / abs(s)
            props[f"base_power_{p}"] = f"{abs(s):.12g}"
            for fraction in ZIP_FRACTION.values():
                props[f"{fraction}_{p}"] = "1" if fraction == ZIP_FRACTION[load.kind] else "0"
            for pf_name in ("power_pf", "current_pf", "impedance_pf"):
                props[f"{pf_name}_{p}"] = f"{pf if s.imag >= 0 else -pf:.12g}"
        out.append(glm_object("load", props))
    return out


def _inverters(case: Case, criteria: dict[str, str]) -> list[str]:
    """The GFMs as grid-forming ``inverter_dyn`` objects (P-f and Q-V droops, voltage loop, filters, EMF
    limits), then the GFLs as current sources; each with the convergence ``criteria``."""
    frequency = case.base.frequency_hz
    out = []
    for inv in case.gfms:
        g = inv.gfm
        gfm = {
            **_inverter(inv),
            "control_mode": "GRID_FORMING",
            "grid_forming_mode": "CONSTANT_DC_BUS",
            "P_f_droop_setting_mode": "PSET_MODE",
            "Rfilter": f"{g.r_filter_pu:.12g}",
            "Xfilter": f"{g.x_filter_pu:.12g}",
            "mp": f"{g.freq_droop_pct / 100 * 2 * math.pi * frequency:.12g}",
            "mq": f"{g.volt_droop_pct / 100:.12g}",
            "kpv": f"{g.kpv:.12g}",
            "kiv": f"{g.kiv:.12g}",
            "Tp": f"{g.tp_s:.12g}",
            "Tq": f"{g.tq_s:.12g}",
            "Tv": f"{g.tv_s:.12g}",
            "E_max": f"{g.e_max_pu:.12g}",
            "E_min": f"{g.e_min_pu:.12g}",
            **criteria,
        }
        out.append(glm_object("inverter_dyn", gfm))
    for inv in case.gfls:
        gfl = {**_inverter(inv), "control_mode": GFL_MODE, "Tif": f"{inv.gfl.t_current_s:.12g}", **criteria}
        out.append(glm_object("inverter_dyn", gfl))
    return out


def _deltamode_trigger(probe: str, phases: str, v_ln: float, trigger_file: str) -> list[str]:
    """An unloaded probe load on the node ``probe`` and the player that writes it from ``trigger_file``
    (:func:`trigger_player`), which puts GridLAB-D into deltamode."""
    load = {
        "name": TRIGGER_OBJECT,
        "parent": node_name(probe),
        "phases": phases + "N",
        "nominal_voltage": f"{v_ln:.12g}",
    }
    player = (
        "object player {\n"
        f"    parent {TRIGGER_OBJECT};\n    property constant_power_{phases[0]};\n    flags DELTAMODE;\n"
        f"    file {trigger_file};\n}}\n"
    )
    return [glm_object("load", load), player]


def _inverter(inv: Inverter) -> dict[str, object]:
    """The properties every inverter_dyn of the export shares (a GFM's Pref/Qref seed only its first power flow)."""
    return {
        "name": inverter_name(inv.number),
        "parent": node_name(inv.node),
        "flags": "DELTAMODE",
        "rated_power": f"{inv.rating_kva * 1000:.12g}",
        "rated_DC_Voltage": 850,
        "Pref": f"{inv.p_set_kw * 1000:.12g}",
        "Qref": f"{inv.q_set_kvar * 1000:.12g}",
    }


def trigger_player() -> str:
    """The player file that puts GridLAB-D into deltamode 1 ms after the start (a zero load, written twice)."""
    return f"{START_TIME} UTC,0+0j\n+0.001s,0+0j\n"


def _node_key(node: str) -> tuple[int, str]:
    digits = "".join(ch for ch in node if ch.isdigit())
    return (int(digits) if digits else 0, node)


def _node_phases(topo) -> dict[str, str]:
    found: dict[str, set[str]] = {}
    for ln in topo.lines:
        for node in (ln.node_a, ln.node_b):
            found.setdefault(node, set()).update(ln.phases)
    for x in topo.transformers:
        for node in (x.node_high, x.node_low):
            found.setdefault(node, set()).update(PHASES)
    changed = True
    while changed:  # links carry their parent's phases to nodes that no line reaches (e.g. 9r, 135)
        changed = False
        for link in topo.links:
            phases = set(link.ratios) or found.get(link.parent, set()) | found.get(link.child, set())
            for node in (link.parent, link.child):
                if not phases <= found.setdefault(node, set()):
                    found[node] |= phases
                    changed = True
    return {node: "".join(p for p in PHASES if p in found[node]) for node in found}


__all__ = ["ExportedModel", "export_glm", "export_model", "exported_node_phases", "trigger_player"]
