"""The network model of a case: node-phase index, admittance matrix, and the linear maps the power flow needs.

Everything here is built once per case, in float64 NumPy, then handed to JAX as a :class:`Network` pytree.

Modelling (per unit, line-to-neutral voltage base ``kv_ll / sqrt(3)``, per-phase power base ``kva / 3``):

* Lines are pi-models from their configuration's phase impedance matrix, shunt susceptance split in half.
* A closed switch merges its two nodes into one (no tiny impedance, so no ill-conditioning); an open switch
  leaves its far side de-energized unless something else feeds it.
* A regulator is an ideal wye step regulator: its regulated node's phase voltages are
  ``(1 + 0.00625 tap)`` times the input side's; it is folded in the same way as a switch, with that ratio.
  On a segment that also carries a line (9-14, 25-26, 160-67) it feeds an internal node ``<location>r``
  from which the line leaves; on a segment that carries a switch (150-149) the switch gates it.
* A transformer (XFM-1, delta-delta) is three single-phase units on the line-to-line voltages with their
  leakage impedance; a switch on the same segment gates it. A delta secondary has no path to ground, so a
  grounding admittance of ``FLOATING_DELTA_SHUNT_PU`` per phase fixes its zero-sequence voltage at zero.
* Capacitors and constant-impedance loads are constant admittances folded into the matrix. Constant-power
  and constant-current loads, and grid-following inverters, are non-linear injections
  (:class:`NonlinearInjection`): a wye one sits on one node-phase, a delta one across a phase pair. The maps
  and the solver call the voltage across an injection's terminals its *branch voltage* (``branch_*``,
  ``n_branches``): a shunt branch to ground or between phases, never a line.
* Sources: a stiff source fixes its node's phase voltages (slack); a grid-forming inverter is an internal
  EMF behind its filter impedance, i.e. a Norton shunt plus an injection linear in the EMF.

With ``Z`` the inverse of the non-slack admittance block, every node voltage is
``V = node_from_source @ s + node_from_branch @ I_b`` where ``s`` are the source phasors and ``I_b`` the
branch injections: the power flow only iterates on the branch voltages.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable
from collections.abc import Set as AbstractSet
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from jaxmg.errors import DataError
from jaxmg.grid.case import TAP_STEP_PU, Case
from jaxmg.grid.feeder import LineSegment, Transformer
from jaxmg.grid.imported_network import build_imported_network
from jaxmg.grid.network_model import (
    LinearMaps,
    Network,
    NetworkInfo,
    NodePhase,
    NonlinearInjection,
    SourceTerminal,
    as_network,
    assign_microgrids,
    balanced,
    filter_impedance_pu,
)
from jaxmg.grid.tables import PHASES

FEET_PER_MILE = 5280.0
FLOATING_DELTA_SHUNT_PU = 1e-6


@dataclass(frozen=True)
class Link:
    """A zero-impedance connection: ``V[child, p] = ratio[p] * V[parent, p]`` for each phase.

    ``name`` is ``"switch a-b"`` (ratios empty: 1 on every phase) or ``"regulator <id>"``.
    """

    name: str
    parent: str
    child: str
    ratios: dict[str, float]


@dataclass(frozen=True)
class Line:
    """A line segment in service, its ends after regulator rewiring (e.g. 9r-14 for segment 9-14)."""

    node_a: str
    node_b: str
    segment: LineSegment
    phases: str
    z_pu: np.ndarray  # (len(phases),)^2
    y_shunt_pu: np.ndarray


@dataclass(frozen=True)
class Topology:
    """The case's in-service elements, with its switch and regulator rules applied."""

    lines: tuple[Line, ...]
    links: tuple[Link, ...]
    transformers: tuple[Transformer, ...]
    energized: frozenset[str]  # every node connected to a source


def _tap_ratios(case: Case, regulator_id: str, phases: str) -> dict[str, float]:
    taps = case.regulator_taps.get(regulator_id)
    path = case.folder / "case.toml"
    if taps is None:
        raise DataError(path, None, f"regulator_taps.{regulator_id}", None, "regulator is in service: taps needed")
    ratios = {}
    for phase in phases:
        if phase not in taps:
            raise DataError(path, None, f"regulator_taps.{regulator_id}.{phase}", None, "missing tap for phase")
        ratios[phase] = 1.0 + TAP_STEP_PU * taps[phase]
    return ratios


def _segment_key(a: str, b: str) -> frozenset[str]:
    return frozenset((a, b))


def _elements(case: Case) -> tuple[list[Line], list[Link], list[Transformer]]:
    """Lines, zero-impedance links and transformers in service, with regulator and switch rules applied."""
    feeder = case.hand_built_feeder("the hand-built network model")
    z_base = case.base.kv_ll**2 * 1000.0 / case.base.kva  # ohm, line-to-line kV^2 / three-phase MVA
    switches = {_segment_key(s.node_a, s.node_b): s for s in feeder.switches}
    lines_by_segment = {_segment_key(seg.node_a, seg.node_b): seg for seg in feeder.lines}
    gating: set[frozenset[str]] = set()
    links: list[Link] = []
    rewired: dict[frozenset[str], tuple[str, str]] = {}

    for reg in feeder.regulators:
        key = _segment_key(reg.node_a, reg.node_b)
        far = reg.node_b if reg.location == reg.node_a else reg.node_a
        if key in lines_by_segment:
            rewired[key] = (f"{reg.location}r", far)
            output = f"{reg.location}r"
        else:
            output = far
            if key in switches:
                gating.add(key)
                if case.switch_states[switches[key].key] == "open":
                    continue
        ratios = _tap_ratios(case, reg.regulator, reg.phases)
        links.append(Link(f"regulator {reg.regulator}", reg.location, output, ratios))

    transformers = []
    for xfm in feeder.transformers:
        key = _segment_key(xfm.node_high, xfm.node_low)
        if key in switches:
            gating.add(key)
            if case.switch_states[switches[key].key] == "open":
                continue
        transformers.append(xfm)

    for key, switch in switches.items():
        if key not in gating and case.switch_states[switch.key] == "closed":
            links.append(Link(f"switch {switch.key}", switch.node_a, switch.node_b, {}))  # phases filled in below

    lines = []
    for seg in feeder.lines:
        config = feeder.configurations[seg.config]
        idx = [PHASES.index(p) for p in config.phases]
        miles = seg.length_ft / FEET_PER_MILE
        z = np.array(config.z_ohm_per_mile)[np.ix_(idx, idx)] * miles / z_base
        b = np.array(config.b_us_per_mile)[np.ix_(idx, idx)] * 1e-6 * miles * z_base
        node_a, node_b = rewired.get(_segment_key(seg.node_a, seg.node_b), (seg.node_a, seg.node_b))
        lines.append(Line(node_a, node_b, seg, config.phases, z, 1j * b))
    return lines, links, transformers


def _node_phases(case: Case, lines: list[Line], links: list[Link], transformers) -> dict[str, str]:
    phases: dict[str, set[str]] = {}
    for line in lines:
        for node in (line.node_a, line.node_b):
            phases.setdefault(node, set()).update(line.phases)
    for xfm in transformers:
        for node in (xfm.node_high, xfm.node_low):
            phases.setdefault(node, set()).update(PHASES)
    for link in links:
        if link.ratios:
            phases.setdefault(link.parent, set()).update(link.ratios)
            phases.setdefault(link.child, set()).update(link.ratios)
    for link in links:
        if not link.ratios:
            a, b = phases.get(link.parent, set()), phases.get(link.child, set())
            if a and b and a != b:
                raise DataError(
                    case.feeder.folder / "switches.csv",
                    None,
                    "node_b",
                    link.child,
                    f"switch joins phases {a} and {b}",
                )
            phases.setdefault(link.parent, set()).update(a | b)
            phases.setdefault(link.child, set()).update(a | b)
    return {node: "".join(sorted(p)) for node, p in phases.items()}


Vertex = TypeVar("Vertex", bound=Hashable)
Graph = dict[Vertex, list[tuple[Vertex, float]]]


def _graph(edges: list[tuple[Vertex, Vertex, float]]) -> Graph[Vertex]:
    """Undirected graph whose edge a->b carries ``ratio`` and b->a its inverse."""
    graph: Graph[Vertex] = {}
    for a, b, ratio in edges:
        graph.setdefault(a, []).append((b, ratio))
        graph.setdefault(b, []).append((a, 1.0 / ratio))
    return graph


def _flood(graph: Graph[Vertex], start: Vertex) -> dict[Vertex, float]:
    """Everything reachable from ``start``, with the product of edge ratios along the way (start: 1)."""
    reached = {start: 1.0}
    queue = deque([start])
    while queue:
        here = queue.popleft()
        for there, ratio in graph.get(here, ()):
            if there not in reached:
                reached[there] = reached[here] * ratio
                queue.append(there)
    return reached


def _node_pairs(
    lines, links, transformers, *, skip: AbstractSet[frozenset[str]] = frozenset()
) -> list[tuple[str, str, float]]:
    """(a, b, 1.0) for every element joining two nodes, except the segments in ``skip``."""
    pairs = [(ln.node_a, ln.node_b) for ln in lines] + [(lk.parent, lk.child) for lk in links]
    pairs += [(x.node_high, x.node_low) for x in transformers]
    return [(a, b, 1.0) for a, b in pairs if _segment_key(a, b) not in skip]


def _energized(case: Case, lines, links, transformers, source_nodes: set[str], node_phases) -> set[str]:
    """Nodes connected to a source; an island that has loads but no source is an error."""
    feeder = case.hand_built_feeder("the hand-built network model")
    loaded = {ld.node for ld in feeder.loads} | {c.node for c in feeder.capacitors}
    graph = _graph(_node_pairs(lines, links, transformers))
    seen: set[str] = set()
    energized: set[str] = set()
    for start in sorted(set(node_phases) | loaded):
        if start in seen:
            continue
        island = set(_flood(graph, start))
        seen |= island
        if island & source_nodes:
            energized |= island
        elif island & loaded:
            raise DataError(
                case.folder / "case.toml",
                None,
                "switches",
                sorted(island & loaded)[:5],
                f"an island of {len(island)} nodes with loads has no source",
            )
    return energized


def _merge_factors(links: list[Link], node_phases: dict[str, str], prefer: set[str]):
    """Map each node-phase to (root node-phase, factor) such that V = factor * V_root."""
    edges = []
    for link in links:
        ratios = link.ratios or {p: 1.0 for p in node_phases[link.parent]}
        edges += [((link.parent, p), (link.child, p), ratio) for p, ratio in ratios.items()]
    graph = _graph(edges)
    root_of: dict[NodePhase, tuple[NodePhase, float]] = {}
    # Visit preferred (source) nodes first so that they become the roots of their groups.
    for start in sorted(graph, key=lambda np_: (np_[0] not in prefer, np_)):
        if start not in root_of:
            root_of.update({member: (start, factor) for member, factor in _flood(graph, start).items()})
    return root_of


def _voltage_bases(case: Case, lines, links, transformers, energized: set[str]) -> dict[str, float]:
    """Line-to-line kV base per node: the case base, stepped at transformers by their nominal ratio."""
    edges = _node_pairs(lines, links, ())
    edges += [(x.node_high, x.node_low, x.kv_low / x.kv_high) for x in transformers]
    graph = _graph(edges)
    bases: dict[str, float] = {}
    for start in sorted(energized):
        if start not in bases:
            bases.update({node: case.base.kv_ll * ratio for node, ratio in _flood(graph, start).items()})
    return bases


def _microgrids(case: Case, lines, links, transformers, energized: set[str]) -> dict[str, int]:
    """Microgrid of each node: the islands left when the tie switches open, named by their GFM."""
    if not case.tie_switches:
        return {}
    ties = {_segment_key(*t.split("-")) for t in case.tie_switches}
    graph = _graph(_node_pairs(lines, links, transformers, skip=ties))
    return assign_microgrids(case, lambda node: _flood(graph, node), energized)


# --- assembly ----------------------------------------------------------------------------------


def topology(case: Case) -> Topology:
    """The energized elements of ``case`` (what :func:`build_network` assembles, for exporters)."""
    lines, links, transformers, _, energized = _energized_elements(case)
    return Topology(tuple(lines), tuple(links), tuple(transformers), frozenset(energized))


def _energized_elements(case: Case):
    lines, links, transformers = _elements(case)
    node_phases = _node_phases(case, lines, links, transformers)
    inverter_path = case.folder / "inverters.csv"
    for inv in case.inverters:
        if node_phases.get(inv.node) != "ABC":
            raise DataError(inverter_path, None, "node", inv.node, "inverters need a three-phase node")
    source_nodes = {case.source.node} if case.source else {inv.node for inv in case.gfms}
    feeder = case.hand_built_feeder("the hand-built network model")
    feeder_nodes = set(node_phases) | {n for s in feeder.switches for n in (s.node_a, s.node_b)}
    feeder_nodes |= {n for r in feeder.regulators for n in (r.node_a, r.node_b)}
    if case.source and case.source.node not in feeder_nodes:
        raise DataError(case.folder / "case.toml", None, "source.node", case.source.node, "not a feeder node")
    energized = _energized(case, lines, links, transformers, source_nodes, node_phases)
    lines = [ln for ln in lines if ln.node_a in energized]
    links = [lk for lk in links if lk.parent in energized]
    transformers = [x for x in transformers if x.node_high in energized]
    return lines, links, transformers, node_phases, energized


def build_network(case: Case) -> Network:
    """Assemble the network model of ``case`` (float32 arrays; see :meth:`Network.astype`)."""
    if case.imported:
        return build_imported_network(case)
    lines, links, transformers, node_phases, energized = _energized_elements(case)
    source_nodes = {case.source.node} if case.source else {inv.node for inv in case.gfms}
    full = tuple((node, p) for node in _sorted_nodes(energized) for p in node_phases[node])
    index = {np_: k for k, np_ in enumerate(full)}
    y_full = _admittance_matrix(case, lines, transformers, energized, index)
    injections, n_load_injections = _injections(case, energized)
    t_other, t_slack = _merge_maps(case, links, node_phases, source_nodes, index)
    incidence = _incidence(injections, index)
    if case.source:
        sources = [SourceTerminal(case.source.node, p) for p in PHASES]
        nominal_source = balanced(case.source.v_pu, np.deg2rad(case.source.angle_deg))
        maps = _stiff_source_maps(y_full, t_other, t_slack, incidence)
    else:
        sources = [SourceTerminal(inv.node, p) for inv in case.gfms for p in PHASES]
        nominal_source = np.concatenate([balanced(1.0) for _ in case.gfms])
        maps = _grid_forming_maps(case, y_full, t_other, incidence, index, sources)
    info = NetworkInfo(
        case_name=case.name,
        islanded=case.islanded,
        node_phases=full,
        node_phase_index=index,
        base_kv=_voltage_bases(case, lines, links, transformers, energized),
        injections=tuple(injections),
        sources=tuple(sources),
        gfl_numbers=tuple(inv.number for inv in case.gfls),
        deenergized_nodes=tuple(sorted(set(node_phases) - energized)),
        microgrid_of_node=_microgrids(case, lines, links, transformers, energized),
    )
    return as_network(case, maps, incidence, n_load_injections, nominal_source, info)


def _admittance_matrix(
    case: Case, lines: list[Line], transformers: list[Transformer], energized: set[str], index: dict[NodePhase, int]
) -> np.ndarray:
    """The full node-phase admittance matrix of the constant admittances: lines, transformers, capacitors,
    constant-impedance loads and the grounding of floating delta secondaries (without source filters)."""
    n_full = len(index)
    y_full = np.zeros((n_full, n_full), dtype=complex)
    for line in lines:
        ia = [index[(line.node_a, p)] for p in line.phases]
        ib = [index[(line.node_b, p)] for p in line.phases]
        y_series = np.linalg.inv(line.z_pu)
        y_full[np.ix_(ia, ia)] += y_series + line.y_shunt_pu / 2
        y_full[np.ix_(ib, ib)] += y_series + line.y_shunt_pu / 2
        y_full[np.ix_(ia, ib)] -= y_series
        y_full[np.ix_(ib, ia)] -= y_series
    for xfm in transformers:
        _stamp_delta_delta(y_full, index, xfm, case.base.kva)
    for cap in case.hand_built_feeder("the hand-built network model").capacitors:
        if cap.node not in energized:
            continue
        for p, kvar in zip(PHASES, cap.kvar, strict=True):
            if kvar:
                k = index[(cap.node, p)]
                y_full[k, k] += 1j * kvar / case.base.kva_per_phase
    for node, phases, kind, s, v_nominal in _load_terms(case, energized):
        if kind == "Z":
            _stamp_load_admittance(y_full, index, node, phases, np.conj(s) / v_nominal**2)
    # A delta secondary floats: ground it weakly so its zero-sequence voltage is defined (zero).
    for xfm in transformers:
        for p in PHASES:
            k = index[(xfm.node_low, p)]
            y_full[k, k] += FLOATING_DELTA_SHUNT_PU
    return y_full


def _load_terms(case: Case, energized: set[str]) -> list[tuple[str, str, str, complex, float]]:
    """Every non-zero per-phase term of the energized loads: node, phases (one for wye, a pair for delta),
    kind, scaled per-unit power and nominal terminal voltage."""
    terms = []
    for load in case.hand_built_feeder("the hand-built network model").loads:
        if load.node not in energized:
            continue
        for k in range(3):
            s = complex(load.kw[k], load.kvar[k]) * case.load_scale / case.base.kva_per_phase
            if s == 0:
                continue
            phases = PHASES[k] if load.connection == "wye" else PHASES[k] + PHASES[(k + 1) % 3]
            v_nominal = 1.0 if load.connection == "wye" else np.sqrt(3.0)
            terms.append((load.node, phases, load.kind, s, v_nominal))
    return terms


def _injections(case: Case, energized: set[str]) -> tuple[list[NonlinearInjection], int]:
    """The non-linear injections, the constant-power and constant-current loads first and then three per GFL,
    with the number of load injections."""
    injections = [
        NonlinearInjection(node, phases, kind, s, v_nominal)
        for node, phases, kind, s, v_nominal in _load_terms(case, energized)
        if kind != "Z"
    ]
    n_load_injections = len(injections)
    for inv in case.gfls:
        for p in PHASES:
            injections.append(NonlinearInjection(inv.node, p, "PQ", 0j, 1.0))
    return injections, n_load_injections


def _merge_maps(
    case: Case, links: list[Link], node_phases: dict[str, str], source_nodes: set[str], index: dict[NodePhase, int]
) -> tuple[np.ndarray, np.ndarray]:
    """The maps from the reduced voltages (switch- and regulator-joined node-phases merged) to the full ones:
    ``t_other`` from the non-slack roots and ``t_slack`` from the stiff source's phases (none when islanded)."""
    root_of = _merge_factors(links, node_phases, source_nodes)
    roots = sorted({root_of.get(np_, (np_, 1.0))[0] for np_ in index}, key=index.__getitem__)
    slack_roots = []
    if case.source:
        slack_roots = [root_of.get((case.source.node, p), ((case.source.node, p), 1.0))[0] for p in PHASES]
    other_roots = [r for r in roots if r not in slack_roots]
    t_other = np.zeros((len(index), len(other_roots)))
    t_slack = np.zeros((len(index), len(slack_roots)))
    other_col = {r: k for k, r in enumerate(other_roots)}
    slack_col = {r: k for k, r in enumerate(slack_roots)}
    for np_, row in index.items():
        root, factor = root_of.get(np_, (np_, 1.0))
        if root in slack_col:
            t_slack[row, slack_col[root]] = factor
        else:
            t_other[row, other_col[root]] = factor
    return t_other, t_slack


def _incidence(injections: list[NonlinearInjection], index: dict[NodePhase, int]) -> np.ndarray:
    """The injection-by-node-phase incidence: +1 on an injection's first phase, -1 on a delta one's second."""
    incidence = np.zeros((len(injections), len(index)))
    for k, injection in enumerate(injections):
        incidence[k, index[(injection.node, injection.phases[0])]] = 1.0
        if len(injection.phases) == 2:
            incidence[k, index[(injection.node, injection.phases[1])]] = -1.0
    return incidence


def _stiff_source_maps(
    y_full: np.ndarray, t_other: np.ndarray, t_slack: np.ndarray, incidence: np.ndarray
) -> LinearMaps:
    """The linear maps of a network fed by a stiff source, whose phase voltages are the slack."""
    z = np.linalg.inv(t_other.T @ y_full @ t_other)
    node_from_branch = t_other @ z @ (incidence @ t_other).T
    y_os = t_other.T @ y_full @ t_slack
    y_so = t_slack.T @ y_full @ t_other
    node_from_source = t_other @ z @ (-y_os) + t_slack
    current_from_source = y_so @ z @ (-y_os) + t_slack.T @ y_full @ t_slack
    current_from_branch = y_so @ z @ (incidence @ t_other).T - (incidence @ t_slack).T
    return node_from_source, node_from_branch, current_from_source, current_from_branch


def _grid_forming_maps(
    case: Case,
    y_full: np.ndarray,
    t_other: np.ndarray,
    incidence: np.ndarray,
    index: dict[NodePhase, int],
    sources: list[SourceTerminal],
) -> LinearMaps:
    """The linear maps of an islanded network: each GFM's EMF behind its filter, folded in as a Norton shunt."""
    terminal = np.zeros((len(index), 3 * len(case.gfms)))
    y_filter = np.zeros(3 * len(case.gfms), dtype=complex)
    for g, inv in enumerate(case.gfms):
        z_filter = filter_impedance_pu(case, inv)
        for k, p in enumerate(PHASES):
            terminal[index[(inv.node, p)], 3 * g + k] = 1.0
            y_filter[3 * g + k] = 1.0 / z_filter
    y_full = y_full + terminal @ np.diag(y_filter) @ terminal.T
    z = np.linalg.inv(t_other.T @ y_full @ t_other)
    node_from_branch = t_other @ z @ (incidence @ t_other).T
    y_f = np.diag(y_filter)
    node_from_source = t_other @ z @ (t_other.T @ terminal @ y_f)
    rows = [index[(s.node, s.phase)] for s in sources]
    current_from_source = y_f @ (np.eye(len(sources)) - node_from_source[rows])
    current_from_branch = -y_f @ node_from_branch[rows]
    return node_from_source, node_from_branch, current_from_source, current_from_branch


def _sorted_nodes(nodes: set[str]) -> list[str]:
    """Numeric node names in numeric order, then the rest (internal nodes such as '9r') alphabetically."""
    return sorted(nodes, key=lambda n: (not n.isdigit(), int(n) if n.isdigit() else 0, n))


def _stamp_load_admittance(y: np.ndarray, index, node: str, phases: str, admittance: complex) -> None:
    a = index[(node, phases[0])]
    y[a, a] += admittance
    if len(phases) == 2:
        b = index[(node, phases[1])]
        y[b, b] += admittance
        y[a, b] -= admittance
        y[b, a] -= admittance


def _stamp_delta_delta(y: np.ndarray, index, xfm, kva_base: float) -> None:
    """Three single-phase units on the line-to-line voltages; per unit, the nominal ratio is 1:1."""
    if (xfm.conn_high, xfm.conn_low) != ("delta", "delta"):
        raise DataError("transformers.csv", xfm.row, "conn_low", xfm.conn_low, "only delta-delta is modelled")
    z_winding = complex(xfm.r_pct, xfm.x_pct) / 100.0
    y_unit = xfm.kva / (3.0 * kva_base * z_winding)
    rows = [index[(xfm.node_high, p)] for p in PHASES] + [index[(xfm.node_low, p)] for p in PHASES]
    windings = np.zeros((3, 6))
    for k in range(3):
        j = (k + 1) % 3
        windings[k, k], windings[k, j] = 1.0, -1.0
        windings[k, 3 + k], windings[k, 3 + j] = -1.0, 1.0
    y[np.ix_(rows, rows)] += y_unit * windings.T @ windings
