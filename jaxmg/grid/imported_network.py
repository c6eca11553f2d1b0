"""The network model of a case on an imported OpenDSS feeder, assembled sparse and reduced to its injections.

The same :class:`~jaxmg.grid.network_model.Network` as a hand-built case, built another way so that it scales to
feeders of thousands of nodes:

* **Admittances.** Each element's primitive matrix (siemens, from OpenDSS) is stamped into a sparse
  node admittance matrix in per unit: ``Y_pu[i, j] = Y[i, j] V_i V_j / S`` with ``V`` each node's
  line-to-neutral base and ``S`` the per-phase power base. Elements a case opens are left out; nodes no
  source reaches are de-energized and dropped.
* **Reduction.** The power flow iterates only on the non-linear injections (loads that are not constant
  impedance, grid-following inverters). A sparse LU factorisation of the free nodes' admittance block
  (SuperLU, through SciPy) gives the columns of its inverse that the injections and sources need; the
  full inverse is never formed. The maps are dense in the injections, sparse structure is spent once.
* **Sources.** The feeder's source is its EMF behind its series admittance (OpenDSS's Vsource, the EMF
  nodes are the slack); an islanded case opens it (``[switches] "Vsource.source" = "open"``) and each
  grid-forming inverter is an EMF behind its filter, as in a hand-built case.
* **Loads.** OpenDSS's models, per phase of each load, with OpenDSS's voltage bands (:class:`LoadBands`):
  constant impedance (model 2, and the Z part of a ZIPV load) goes into the admittance matrix; constant
  PQ (1), motor (3: P constant, Q as impedance), CVR (4) and the P part of ZIPV are power branches with
  voltage exponents for P and Q; constant current (5) and the I part of ZIPV are current branches. Each
  keeps its nominal model between ``vminpu`` and ``vmaxpu``, becomes constant impedance above ``vmaxpu`` and
  below ``vlowpu``, and in between follows OpenDSS's linear current interpolation.
"""

from __future__ import annotations

from collections import deque

import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from jaxmg.errors import DataError
from jaxmg.grid.case import Case
from jaxmg.grid.imported import GROUND, ImportedFeeder, Load, node_phase
from jaxmg.grid.network_model import (
    LoadBands,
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

# Above this, a band limit is "none": its square stays finite in float32.
NO_LIMIT = 1e6
SOLIDLY_GROUNDED_NEUTRAL_SIEMENS = 1e6
# A large feeder's loads contract the plain fixed point slowly; Anderson acceleration over this many iterates
# (jaxmg.grid.fixed_point) cuts the iterations. On a small network its own m x m solve per iteration costs
# more than the iterations it saves, so it starts at this many injections.
ANDERSON_DEPTH = 5
ANDERSON_MIN_BRANCHES = 500


def _feeder(case: Case) -> ImportedFeeder:
    assert isinstance(case.feeder, ImportedFeeder)
    return case.feeder


def in_service_elements(case: Case) -> list:
    """The enabled elements the case does not open (the source too, unless the case islands it)."""
    feeder = _feeder(case)
    opened = {name.lower() for name, state in case.switch_states.items() if state == "open"}
    return [e for e in feeder.elements if e.enabled and e.name.lower() not in opened]


def _connected(elements: list, roots: set[str]) -> set[str]:
    """Nodes connected to a root node through the elements in service (an element joins all its nodes)."""
    neighbours: dict[str, set[str]] = {}
    for element in elements:
        nodes = [n for n in element.nodes if n != GROUND]
        for node in nodes:
            neighbours.setdefault(node, set()).update(nodes)
    seen = set(roots)
    queue = deque(roots)
    while queue:
        node = queue.popleft()
        for other in neighbours.get(node, ()):
            if other not in seen:
                seen.add(other)
                queue.append(other)
    return seen


def energized_nodes(case: Case, elements: list) -> set[str]:
    """The energized nodes: those the source's EMF nodes or the GFMs' buses reach through ``elements``
    (:func:`in_service_elements`)."""
    feeder = _feeder(case)
    roots = {n for e in elements if e.cls == "vsource" for n in e.nodes if n in feeder.source_emf}
    roots |= {f"{inv.node}.{k}" for inv in case.gfms for k in (1, 2, 3)}
    return _connected(elements, roots)


def load_branches(load: Load) -> list[tuple[str, str]]:
    """The (from, to) node pair of each phase of a load: wye to its neutral (ground if none), delta around."""
    nodes = load.nodes
    n_cond = len(nodes)
    if load.connection == "wye":
        neutral = nodes[load.phases] if n_cond > load.phases else GROUND
        return [(nodes[k], neutral) for k in range(load.phases)]
    return [(nodes[k], nodes[(k + 1) % n_cond]) for k in range(load.phases)]


def load_parts(load: Load) -> tuple[tuple[float, float], list[tuple[float, float, float, float, bool]]]:
    """A load model split into its constant-impedance share of (P, Q) and its non-linear parts, each
    ``(P share, Q share, P exponent, Q exponent, is a current branch)``."""
    if load.model == 2:
        return (1.0, 1.0), []
    if load.model == 1:
        return (0.0, 0.0), [(1.0, 1.0, 0.0, 0.0, False)]
    if load.model == 3:
        return (0.0, 0.0), [(1.0, 1.0, 0.0, 2.0, False)]
    if load.model == 4:
        return (0.0, 0.0), [(1.0, 1.0, load.cvr_watts, load.cvr_vars, False)]
    if load.model == 5:
        return (0.0, 0.0), [(1.0, 1.0, 1.0, 1.0, True)]
    z_p, i_p, p_p, z_q, i_q, p_q, _ = load.zipv
    return (z_p, z_q), [(i_p, i_q, 1.0, 1.0, True), (p_p, p_q, 0.0, 0.0, False)]


def _stamp(rows: list, cols: list, values: list, a: int | None, b: int | None, y: complex) -> None:
    """Stamp admittance ``y`` between nodes ``a`` and ``b`` (``None`` is ground)."""
    for i, j, v in ((a, a, y), (b, b, y), (a, b, -y), (b, a, -y)):
        if i is not None and j is not None:
            rows.append(i)
            cols.append(j)
            values.append(v)


def build_imported_network(case: Case, dtype: np.dtype | type = np.float32) -> Network:
    """Assemble the network model of ``case``, whose feeder is an imported OpenDSS feeder.

    Args:
        case: a case on an imported feeder.
        dtype: of the arrays; the maps are computed in float64 and cast once (float64 needs ``jax_enable_x64``).
    """
    feeder = _feeder(case)
    elements = in_service_elements(case)
    source_open = not any(e.cls == "vsource" for e in elements)
    if source_open != case.islanded:
        raise DataError(
            case.folder / "case.toml", None, "switches", "Vsource", "an islanded case opens the feeder's source"
        )
    energized = energized_nodes(case, elements)
    for inv in case.inverters:
        for k in (1, 2, 3):
            if f"{inv.node}.{k}" not in energized:
                raise DataError(case.folder / "inverters.csv", None, "node", inv.node, "needs an energized 3-phase bus")
    nodes, index, v_base, y_full, injections, bands = _assemble(case, feeder, elements, energized)
    n_load_injections = len(injections)
    for inv in case.gfls:
        for p in PHASES:
            injections.append(NonlinearInjection(inv.node, p, "PQ", 0j, 1.0))
            bands.append((0.0, 0.0, 0.0, 0.0, NO_LIMIT, 0.0))
    node_phases = tuple(node_phase(n) for n in nodes)
    terminals = _terminal_pairs(injections, {np_: k for k, np_ in enumerate(node_phases)})
    incidence = sp.csr_matrix(_incidence(terminals, len(nodes)))
    if case.islanded:
        sources = [SourceTerminal(inv.node, p) for inv in case.gfms for p in PHASES]
        maps, nominal_source = _grid_forming_maps(case, y_full, incidence, index)
    else:
        emf_nodes = [n for n in nodes if n in feeder.source_emf]
        sources = [SourceTerminal(*node_phase(n)) for n in emf_nodes]
        nominal_source = np.array([feeder.source_emf[n] / v_base[index[n]] for n in emf_nodes])
        maps = _stiff_source_maps(case, y_full, incidence, [index[n] for n in emf_nodes])
    info = NetworkInfo(
        case_name=case.name,
        islanded=case.islanded,
        node_phases=node_phases,
        node_phase_index={np_: k for k, np_ in enumerate(node_phases)},
        base_kv={bus: feeder.node_kv_base_ln[n] * np.sqrt(3.0) for n, (bus, _) in zip(nodes, node_phases, strict=True)},
        injections=tuple(injections),
        sources=tuple(sources),
        gfl_numbers=tuple(inv.number for inv in case.gfls),
        deenergized_nodes=tuple(
            sorted({n.split(".")[0] for n in feeder.node_kv_base_ln} - {b for b, _ in node_phases})
        ),
        microgrid_of_node=_microgrids(case, elements, energized),
        fixed_point_acceleration=ANDERSON_DEPTH if len(injections) >= ANDERSON_MIN_BRANCHES else 0,
    )
    return as_network(
        case,
        maps,
        incidence.toarray(),
        n_load_injections,
        nominal_source,
        info,
        dtype=dtype,
        load_bands=_load_bands(bands, dtype),
    )


def _assemble(case: Case, feeder: ImportedFeeder, elements: list, energized: set[str]):
    """The energized nodes in order (the source's EMF nodes last), their index and bases (volts), the sparse
    per-unit admittance matrix with the loads' constant-impedance parts, and the loads' non-linear branches."""
    nodes = sorted(energized, key=lambda n: (n in feeder.source_emf, n))
    index = {n: k for k, n in enumerate(nodes)}
    v_base = np.array([feeder.node_kv_base_ln[n] * 1000.0 for n in nodes])
    s_base = case.base.kva * 1000.0 / 3.0
    rows: list[int] = []
    cols: list[int] = []
    values: list[complex] = []
    for element in elements:
        kept = [(k, index[n]) for k, n in enumerate(element.nodes) if n in index]
        for ka, ia in kept:
            for kb, ib in kept:
                y = element.admittance[ka, kb]
                if y != 0:
                    rows.append(ia)
                    cols.append(ib)
                    values.append(y * v_base[ia] * v_base[ib] / s_base)
    injections, bands, shunts = _load_injections(case, feeder, index, v_base, s_base)
    for a, b, y in shunts:
        _stamp(rows, cols, values, a, b, y)
    y_full = sp.csc_matrix((values, (rows, cols)), shape=(len(nodes), len(nodes)), dtype=complex)
    return nodes, index, v_base, y_full, injections, bands


def admittance_matrix(case: Case) -> tuple[sp.csc_matrix, np.ndarray]:
    """The per-unit admittance matrix of ``case``'s energized nodes and the indices of its free (non-slack)
    nodes: what the reduction factorises, for comparisons with other solution methods."""
    feeder = _feeder(case)
    elements = in_service_elements(case)
    nodes, _, _, y_full, _, _ = _assemble(case, feeder, elements, energized_nodes(case, elements))
    return y_full, np.array([k for k, n in enumerate(nodes) if n not in feeder.source_emf])


def _load_injections(case: Case, feeder: ImportedFeeder, index: dict[str, int], v_base: np.ndarray, s_base: float):
    """The loads' non-linear branches with their band parameters, and their constant-impedance shunts."""
    injections: list[NonlinearInjection] = []
    bands: list[tuple[float, float, float, float, float, float]] = []
    shunts: list[tuple[int | None, int | None, complex]] = []
    scale = feeder.load_multiplier * case.load_scale
    for load in feeder.loads:
        if load.nodes[0] not in index:
            continue
        per_phase = complex(load.kw, load.kvar) * 1000.0 * scale / load.phases / s_base
        (z_p, z_q), parts = load_parts(load)
        for a, b in load_branches(load):
            v_nominal = load.v_base_volts / v_base[index[a]]
            ia, ib = index[a], (index[b] if b != GROUND else None)
            if z_p or z_q:
                shunts.append((ia, ib, np.conj(complex(per_phase.real * z_p, per_phase.imag * z_q)) / v_nominal**2))
            for p_share, q_share, p_exp, q_exp, is_current in parts:
                s = complex(per_phase.real * p_share, per_phase.imag * q_share)
                if s == 0:
                    continue
                injections.append(_injection(load, a, b, "I" if is_current else "PQ", s, v_nominal, feeder))
                v_max = load.vmaxpu if load.vmaxpu > 0 else NO_LIMIT
                bands.append((p_exp, q_exp, load.vlowpu, load.vminpu, v_max, 1.0 if is_current else 0.0))
        if load.connection == "wye" and len(load.nodes) > load.phases and load.rneut_ohm >= 0:
            neutral = load.nodes[load.phases]
            if neutral != GROUND and neutral in index:
                z = complex(load.rneut_ohm, load.xneut_ohm)
                y = SOLIDLY_GROUNDED_NEUTRAL_SIEMENS if z == 0 else 1.0 / z
                k = index[neutral]
                shunts.append((k, None, y * v_base[k] ** 2 / s_base))
    return injections, bands, shunts


def _injection(load: Load, a: str, b: str, kind: str, s: complex, v_nominal: float, feeder: ImportedFeeder):
    """One phase of a load as a branch from node ``a`` to node ``b`` of its bus (or to ground)."""
    bus, from_phase = node_phase(a)
    to_phase = "" if b == GROUND else node_phase(b)[1]
    if len(from_phase) > 1 or len(to_phase) > 1:
        raise DataError(feeder.folder / "loads.csv", None, load.name, f"{a} {b}", "conductor numbers above 9")
    return NonlinearInjection(bus, from_phase + to_phase, kind, s, v_nominal, element=load.name)


def _terminal_pairs(injections: list[NonlinearInjection], index: dict[NodePhase, int]):
    """Each injection's (from, to) node-phase indices (``None`` for ground)."""
    pairs = []
    for injection in injections:
        to = index[(injection.node, injection.phases[1])] if len(injection.phases) == 2 else None
        pairs.append((index[(injection.node, injection.phases[0])], to))
    return pairs


def _incidence(pairs: list[tuple[int, int | None]], n: int) -> np.ndarray:
    incidence = np.zeros((len(pairs), n))
    for k, (a, b) in enumerate(pairs):
        incidence[k, a] = 1.0
        if b is not None:
            incidence[k, b] = -1.0
    return incidence


def _solve_columns(matrix: sp.csc_matrix, rhs: np.ndarray, what: str, case: Case) -> np.ndarray:
    """``matrix^-1 rhs`` by one sparse LU factorisation (SuperLU); a singular network is refused in one line."""
    try:
        factor = spla.splu(matrix)
    except RuntimeError as error:  # SuperLU: "Factor is exactly singular"
        raise DataError(case.folder / "case.toml", None, what, None, f"the network is singular ({error})") from None
    return factor.solve(np.asarray(rhs, dtype=complex))


def _stiff_source_maps(case: Case, y_full: sp.csc_matrix, incidence: sp.csr_matrix, slack: list[int]):
    """The linear maps of a network fed by its source's EMF nodes (the slack)."""
    n = y_full.shape[0]
    free = np.setdiff1d(np.arange(n), slack)
    y_ff = y_full[free][:, free].tocsc()
    y_fs = y_full[free][:, slack].toarray()
    y_sf = y_full[slack][:, free].toarray()
    y_ss = y_full[slack][:, slack].toarray()
    m_f = incidence[:, free].toarray()
    m_s = incidence[:, slack].toarray()
    columns = _solve_columns(y_ff, np.hstack([m_f.T, -y_fs]), "source", case)
    z_m, z_s = columns[:, : m_f.shape[0]], columns[:, m_f.shape[0] :]
    node_from_branch = np.zeros((n, m_f.shape[0]), complex)
    node_from_branch[free] = z_m
    node_from_source = np.zeros((n, len(slack)), complex)
    node_from_source[free] = z_s
    node_from_source[slack] = np.eye(len(slack))
    current_from_source = y_sf @ z_s + y_ss
    current_from_branch = y_sf @ z_m - m_s.T
    return node_from_source, node_from_branch, current_from_source, current_from_branch


def _grid_forming_maps(case: Case, y_full: sp.csc_matrix, incidence: sp.csr_matrix, index: dict[str, int]):
    """The linear maps of an islanded network: each GFM's EMF behind its filter, a Norton shunt at its bus."""
    n = y_full.shape[0]
    n_src = 3 * len(case.gfms)
    terminal = np.zeros((n, n_src))
    y_filter = np.zeros(n_src, dtype=complex)
    for g, inv in enumerate(case.gfms):
        z_filter = filter_impedance_pu(case, inv)
        for k in range(3):
            terminal[index[f"{inv.node}.{k + 1}"], 3 * g + k] = 1.0
            y_filter[3 * g + k] = 1.0 / z_filter
    terminal_sparse = sp.csc_matrix(terminal)
    y = (y_full + terminal_sparse @ sp.diags(y_filter) @ terminal_sparse.T).tocsc()
    m = incidence.toarray()
    columns = _solve_columns(y, np.hstack([m.T, terminal * y_filter]), "grid-forming inverters", case)
    node_from_branch, node_from_source = columns[:, : m.shape[0]], columns[:, m.shape[0] :]
    rows = [index[f"{inv.node}.{k + 1}"] for inv in case.gfms for k in range(3)]
    y_f = np.diag(y_filter)
    current_from_source = y_f @ (np.eye(n_src) - node_from_source[rows])
    current_from_branch = -y_f @ node_from_branch[rows]
    maps = (node_from_source, node_from_branch, current_from_source, current_from_branch)
    return maps, np.concatenate([balanced(1.0) for _ in case.gfms])


def _microgrids(case: Case, elements: list, energized: set[str]) -> dict[str, int]:
    """Each energized bus's microgrid (:func:`assign_microgrids`), the tie switches open."""
    if not case.tie_switches:
        return {}
    ties = {t.lower() for t in case.tie_switches}
    inside = [e for e in elements if e.name.lower() not in ties]

    def reach(bus: str) -> set[str]:
        return {n.split(".")[0] for n in _connected(inside, {f"{bus}.{k}" for k in (1, 2, 3)})}

    return assign_microgrids(case, reach, {n.split(".")[0] for n in energized})


def _load_bands(bands: list[tuple[float, float, float, float, float, float]], dtype) -> LoadBands:
    """The branches' OpenDSS voltage bands from their ``(p exponent, q exponent, v_low, v_min, v_max, is a current
    branch)`` rows."""
    band = np.array(bands, dtype=float).reshape(-1, 6)
    p_exp, q_exp, v_low, v_min, v_max, is_current = band.T
    # The current interpolation below vminpu ends at the nominal current of a current branch and at
    # 1 / vminpu of it for a power branch (OpenDSS's I95); the slope is per unit of x.
    end = np.where(is_current > 0, 1.0, 1.0 / np.where(v_min > 0, v_min, 1.0))
    width = v_min - v_low
    slope = np.where(width > 0, (end - v_low) / np.where(width > 0, width, 1.0), 0.0)
    return LoadBands(
        p_exponent=jnp.asarray(p_exp, dtype),
        q_exponent=jnp.asarray(q_exp, dtype),
        v_low=jnp.asarray(v_low, dtype),
        v_min=jnp.asarray(v_min, dtype),
        v_max=jnp.asarray(v_max, dtype),
        low_slope=jnp.asarray(slope, dtype),
    )
