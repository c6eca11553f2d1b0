"""The IEEE 123-node feeder tables of ``network_data/<feeder>/``, read and validated.

Each CSV is read against a schema (column name -> parser). A parser raises ``ValueError`` with a
reason; the reader turns it into a :class:`~jaxmg.errors.DataError` naming file, row and field.
Cross-table checks (unknown configuration, a load on a phase its node does not have, ...) run in
:func:`load_feeder` once every table is read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from jaxmg.errors import DataError
from jaxmg.grid.tables import (
    PHASES,
    parse_non_negative,
    parse_number,
    parse_one_of,
    parse_optional_text,
    parse_phase,
    parse_phasing,
    parse_positive,
    parse_text,
    read_table,
)

LOAD_MODELS = ("Y-PQ", "Y-I", "Y-Z", "D-PQ", "D-I", "D-Z")


# --- records -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class LineSegment:
    node_a: str
    node_b: str
    length_ft: float
    config: str
    note: str
    row: int


@dataclass(frozen=True)
class LineConfiguration:
    """Series impedance (ohm/mile) and shunt susceptance (uS/mile), 3x3 in A-B-C order."""

    config: str
    construction: str
    phases: str
    z_ohm_per_mile: tuple[tuple[complex, ...], ...]
    b_us_per_mile: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class SpotLoad:
    """A spot load: kW/kvar at nominal voltage per phase (wye) or per phase pair AB/BC/CA (delta)."""

    node: str
    model: str
    kw: tuple[float, float, float]
    kvar: tuple[float, float, float]
    row: int

    @property
    def connection(self) -> str:
        return "delta" if self.model.startswith("D") else "wye"

    @property
    def kind(self) -> str:
        """'PQ' (constant power), 'I' (constant current) or 'Z' (constant impedance)."""
        return self.model.split("-")[1]


@dataclass(frozen=True)
class Capacitor:
    node: str
    kvar: tuple[float, float, float]
    row: int


@dataclass(frozen=True)
class Switch:
    node_a: str
    node_b: str
    normal_state: str
    row: int

    @property
    def key(self) -> str:
        return f"{self.node_a}-{self.node_b}"


@dataclass(frozen=True)
class RegulatorPhase:
    regulator: str
    node_a: str
    node_b: str
    location: str
    phase: str
    row: int


@dataclass(frozen=True)
class Regulator:
    """A wye step-voltage regulator on segment node_a-node_b, sitting at ``location``."""

    regulator: str
    node_a: str
    node_b: str
    location: str
    phases: str


@dataclass(frozen=True)
class Transformer:
    name: str
    node_high: str
    node_low: str
    kva: float
    kv_high: float
    conn_high: str
    kv_low: float
    conn_low: str
    r_pct: float
    x_pct: float
    row: int


@dataclass(frozen=True)
class Feeder:
    """Every table of one feeder folder, validated against each other."""

    folder: Path
    lines: tuple[LineSegment, ...]
    configurations: dict[str, LineConfiguration]
    loads: tuple[SpotLoad, ...]
    capacitors: tuple[Capacitor, ...]
    switches: tuple[Switch, ...]
    regulators: tuple[Regulator, ...]
    transformers: tuple[Transformer, ...]


# --- reading -----------------------------------------------------------------------------------


def _read_configurations(folder: Path) -> dict[str, LineConfiguration]:
    described = read_table(
        folder / "line_configurations.csv",
        {
            "config": parse_text,
            "construction": parse_one_of("overhead", "underground"),
            "phasing": parse_phasing,
        },
    )
    phases_of = {}
    construction_of = {}
    for row, record in described:
        if record["config"] in phases_of:
            raise DataError(folder / "line_configurations.csv", row, "config", record["config"], "duplicate")
        phases_of[record["config"]] = record["phasing"]
        construction_of[record["config"]] = record["construction"]

    impedance_path = folder / "line_impedances.csv"
    entries = read_table(
        impedance_path,
        {
            "config": parse_text,
            "phase_i": parse_phase,
            "phase_j": parse_phase,
            "r_ohm_per_mile": parse_number,
            "x_ohm_per_mile": parse_number,
            "b_us_per_mile": parse_number,
        },
    )
    z = {c: [[0j] * 3 for _ in range(3)] for c in phases_of}
    b = {c: [[0.0] * 3 for _ in range(3)] for c in phases_of}
    seen = set()
    for row, e in entries:
        config = e["config"]
        if config not in phases_of:
            raise DataError(impedance_path, row, "config", config, "not in line_configurations.csv")
        i, j = PHASES.index(e["phase_i"]), PHASES.index(e["phase_j"])
        for field in ("phase_i", "phase_j"):
            if e[field] not in phases_of[config]:
                raise DataError(
                    impedance_path,
                    row,
                    field,
                    e[field],
                    f"configuration {config} has phases {phases_of[config]} only",
                )
        if (config, min(i, j), max(i, j)) in seen:
            raise DataError(impedance_path, row, "phase_j", e["phase_j"], "duplicate matrix entry")
        seen.add((config, min(i, j), max(i, j)))
        if i == j and (e["r_ohm_per_mile"] <= 0 or e["x_ohm_per_mile"] <= 0):
            field = "r_ohm_per_mile" if e["r_ohm_per_mile"] <= 0 else "x_ohm_per_mile"
            raise DataError(impedance_path, row, field, e[field], "self impedance must be positive")
        value = complex(e["r_ohm_per_mile"], e["x_ohm_per_mile"])
        z[config][i][j] = z[config][j][i] = value
        b[config][i][j] = b[config][j][i] = e["b_us_per_mile"]

    configurations = {}
    for config, phases in phases_of.items():
        for p in phases:
            k = PHASES.index(p)
            if z[config][k][k] == 0:
                raise DataError(impedance_path, None, "phase_i", p, f"configuration {config} lacks its {p}-{p} entry")
        configurations[config] = LineConfiguration(
            config=config,
            construction=construction_of[config],
            phases=phases,
            z_ohm_per_mile=tuple(tuple(r) for r in z[config]),
            b_us_per_mile=tuple(tuple(r) for r in b[config]),
        )
    return configurations


def _read_regulators(folder: Path) -> tuple[Regulator, ...]:
    path = folder / "regulators.csv"
    rows = read_table(
        path,
        {
            "regulator": parse_text,
            "node_a": parse_text,
            "node_b": parse_text,
            "location": parse_text,
            "phase": parse_phase,
            "connection": parse_one_of("wye"),
            "bandwidth_v": parse_positive,
            "pt_ratio": parse_positive,
            "ct_primary_a": parse_positive,
            "r_setting_v": parse_number,
            "x_setting_v": parse_number,
            "voltage_level_v": parse_positive,
        },
    )
    grouped: dict[str, list[RegulatorPhase]] = {}
    for row, r in rows:
        if r["location"] not in (r["node_a"], r["node_b"]):
            raise DataError(path, row, "location", r["location"], "must be node_a or node_b of its segment")
        entry = RegulatorPhase(r["regulator"], r["node_a"], r["node_b"], r["location"], r["phase"], row)
        group = grouped.setdefault(r["regulator"], [])
        if group and (group[0].node_a, group[0].node_b, group[0].location) != (
            entry.node_a,
            entry.node_b,
            entry.location,
        ):
            raise DataError(path, row, "node_a", entry.node_a, f"regulator {entry.regulator} changes segment")
        if any(g.phase == entry.phase for g in group):
            raise DataError(path, row, "phase", entry.phase, f"regulator {entry.regulator} lists it twice")
        group.append(entry)
    return tuple(
        Regulator(rid, g[0].node_a, g[0].node_b, g[0].location, "".join(sorted(x.phase for x in g)))
        for rid, g in grouped.items()
    )


def load_feeder(folder: str | Path) -> Feeder:
    """Read and cross-validate every table in ``folder``."""
    folder = Path(folder)
    configurations = _read_configurations(folder)
    lines = _read_lines(folder, configurations)
    switches = _read_switches(folder)
    transformers = _read_transformers(folder)
    regulators = _read_regulators(folder)
    node_phases = _carried_phases(lines, configurations, switches, transformers, regulators)
    return Feeder(
        folder=folder,
        lines=lines,
        configurations=configurations,
        loads=_read_loads(folder, node_phases),
        capacitors=_read_capacitors(folder, node_phases),
        switches=switches,
        regulators=regulators,
        transformers=transformers,
    )


def _read_lines(folder: Path, configurations: dict[str, LineConfiguration]) -> tuple[LineSegment, ...]:
    """The line segments, each of a known configuration between two different nodes, no segment twice."""
    line_path = folder / "line_segments.csv"
    lines = []
    for row, r in read_table(
        line_path,
        {
            "node_a": parse_text,
            "node_b": parse_text,
            "length_ft": parse_positive,
            "config": parse_text,
            "note": parse_optional_text,
        },
    ):
        if r["config"] not in configurations:
            raise DataError(line_path, row, "config", r["config"], "not in line_configurations.csv")
        if r["node_a"] == r["node_b"]:
            raise DataError(line_path, row, "node_b", r["node_b"], "a line must join two different nodes")
        lines.append(LineSegment(r["node_a"], r["node_b"], r["length_ft"], r["config"], r["note"], row))
    _reject_duplicate_segments(line_path, [(seg.node_a, seg.node_b, seg.row) for seg in lines])
    return tuple(lines)


def _read_switches(folder: Path) -> tuple[Switch, ...]:
    """The switches with their normal state, no segment twice."""
    switch_path = folder / "switches.csv"
    switches = tuple(
        Switch(r["node_a"], r["node_b"], r["normal_state"], row)
        for row, r in read_table(
            switch_path,
            {"node_a": parse_text, "node_b": parse_text, "normal_state": parse_one_of("open", "closed")},
        )
    )
    _reject_duplicate_segments(switch_path, [(s.node_a, s.node_b, s.row) for s in switches])
    return switches


def _read_transformers(folder: Path) -> tuple[Transformer, ...]:
    """The transformers with their ratings, connections and impedances."""
    return tuple(
        Transformer(row=row, **r)
        for row, r in read_table(
            folder / "transformers.csv",
            {
                "name": parse_text,
                "node_high": parse_text,
                "node_low": parse_text,
                "kva": parse_positive,
                "kv_high": parse_positive,
                "conn_high": parse_one_of("delta", "wye"),
                "kv_low": parse_positive,
                "conn_low": parse_one_of("delta", "wye"),
                "r_pct": parse_non_negative,
                "x_pct": parse_positive,
            },
        )
    )


def _carried_phases(
    lines: tuple[LineSegment, ...],
    configurations: dict[str, LineConfiguration],
    switches: tuple[Switch, ...],
    transformers: tuple[Transformer, ...],
    regulators: tuple[Regulator, ...],
) -> dict[str, set[str]]:
    """The phases each node has, from the elements that carry conductors to it (switches and transformers
    carry all three)."""
    node_phases: dict[str, set[str]] = {}
    for seg in lines:
        for node in (seg.node_a, seg.node_b):
            node_phases.setdefault(node, set()).update(configurations[seg.config].phases)
    three_phase_ends = [(s.node_a, s.node_b) for s in switches] + [(t.node_high, t.node_low) for t in transformers]
    for ends in three_phase_ends:
        for node in ends:
            node_phases.setdefault(node, set()).update(PHASES)
    for reg in regulators:
        node_phases.setdefault(reg.node_a, set()).update(reg.phases)
        node_phases.setdefault(reg.node_b, set()).update(reg.phases)
    return node_phases


def _read_loads(folder: Path, node_phases: dict[str, set[str]]) -> tuple[SpotLoad, ...]:
    """The spot loads, each on phases its node carries, one row per node."""
    load_path = folder / "spot_loads.csv"
    loads = []
    for row, r in read_table(
        load_path,
        {
            "node": parse_text,
            "model": parse_one_of(*LOAD_MODELS),
            "kw_1": parse_non_negative,
            "kvar_1": parse_number,
            "kw_2": parse_non_negative,
            "kvar_2": parse_number,
            "kw_3": parse_non_negative,
            "kvar_3": parse_number,
        },
    ):
        load = SpotLoad(
            r["node"],
            r["model"],
            (r["kw_1"], r["kw_2"], r["kw_3"]),
            (r["kvar_1"], r["kvar_2"], r["kvar_3"]),
            row,
        )
        _check_node_carries(load_path, row, load.node, node_phases, _load_phases(load))
        loads.append(load)
    _reject_duplicate_nodes(load_path, [(ld.node, ld.row) for ld in loads])
    return tuple(loads)


def _read_capacitors(folder: Path, node_phases: dict[str, set[str]]) -> tuple[Capacitor, ...]:
    """The shunt capacitors, each phase's kvar on a phase its node carries, one row per node."""
    capacitor_path = folder / "capacitors.csv"
    capacitors = []
    for row, r in read_table(
        capacitor_path,
        {
            "node": parse_text,
            "kvar_a": parse_non_negative,
            "kvar_b": parse_non_negative,
            "kvar_c": parse_non_negative,
        },
    ):
        cap = Capacitor(r["node"], (r["kvar_a"], r["kvar_b"], r["kvar_c"]), row)
        needed = {(p, f"kvar_{p.lower()}", q) for p, q in zip(PHASES, cap.kvar, strict=True) if q > 0}
        _check_node_carries(capacitor_path, row, cap.node, node_phases, needed)
        capacitors.append(cap)
    _reject_duplicate_nodes(capacitor_path, [(c.node, c.row) for c in capacitors])
    return tuple(capacitors)


def _load_phases(load: SpotLoad) -> set[tuple[str, str, float]]:
    """(phase, field, value) a load needs: its own phase (wye) or both phases of its pair (delta)."""
    needed = set()
    for k in range(3):
        if load.kw[k] == 0 and load.kvar[k] == 0:
            continue
        field, value = (f"kw_{k + 1}", load.kw[k]) if load.kw[k] else (f"kvar_{k + 1}", load.kvar[k])
        needed.add((PHASES[k], field, value))
        if load.connection == "delta":
            needed.add((PHASES[(k + 1) % 3], field, value))
    return needed


def _check_node_carries(
    path: Path, row: int, node: str, node_phases: dict[str, set[str]], needed: set[tuple[str, str, float]]
) -> None:
    if node not in node_phases:
        raise DataError(path, row, "node", node, "no line, switch or transformer reaches this node")
    for phase, field, value in sorted(needed):
        if phase not in node_phases[node]:
            have = "".join(sorted(node_phases[node]))
            raise DataError(path, row, field, value, f"needs phase {phase}, but node {node} has phases {have} only")


def _reject_duplicate_segments(path: Path, segments: list[tuple[str, str, int]]) -> None:
    seen: dict[frozenset[str], int] = {}
    for a, b, row in segments:
        key = frozenset((a, b))
        if key in seen:
            raise DataError(path, row, "node_b", b, f"segment {a}-{b} already on row {seen[key]}")
        seen[key] = row


def _reject_duplicate_nodes(path: Path, nodes: list[tuple[str, int]]) -> None:
    seen: dict[str, int] = {}
    for node, row in nodes:
        if node in seen:
            raise DataError(path, row, "node", node, f"node already listed on row {seen[node]}")
        seen[node] = row
