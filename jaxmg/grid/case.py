"""A study case: a feeder plus its operating choices (source or inverters, switch states, taps, loading).

A case lives in ``network_data/<case>/case.toml``; an islanded case also holds ``inverters.csv``,
``gfm.csv`` and ``gfl.csv`` in the same folder. Paths are resolved against the network-data root
(``$JAXMG_NETWORK_DATA`` or the repository's ``network_data/``).
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from jaxmg.errors import DataError
from jaxmg.grid.feeder import Feeder, load_feeder
from jaxmg.grid.imported import ImportedFeeder, is_imported_feeder, load_imported_feeder
from jaxmg.grid.tables import (
    PHASES,
    parse_number,
    parse_one_of,
    parse_positive,
    parse_positive_int,
    parse_text,
    read_table,
)

TAP_STEP_PU = 0.00625
MAX_TAP = 16
# The paper's three networked microgrids: what every command and ``jaxmg.env.environment.make`` use by default.
DEFAULT_ISLANDED_CASE = "ieee123_3mg"


def network_data_root() -> Path:
    """Where the ``network_data`` folder is.

    ``$JAXMG_NETWORK_DATA`` if set; else the copy a wheel ships inside the package (``jaxmg/network_data``);
    else the source checkout's ``network_data/`` (an editable install or a run from the repository).
    """
    override = os.environ.get("JAXMG_NETWORK_DATA")
    if override:
        if not Path(override).is_dir():
            raise DataError(override, None, "JAXMG_NETWORK_DATA", override, "no such folder")
        return Path(override)
    package = Path(__file__).resolve().parents[1]
    shipped = package / "network_data"
    return shipped if shipped.is_dir() else package.parent / "network_data"


@dataclass(frozen=True)
class Base:
    kv_ll: float
    kva: float
    frequency_hz: float

    @property
    def kva_per_phase(self) -> float:
        return self.kva / 3.0


@dataclass(frozen=True)
class StiffSource:
    node: str
    v_pu: float
    angle_deg: float


@dataclass(frozen=True)
class GridFormingControls:
    """inverter_dyn GRID_FORMING settings; per-unit values on the inverter's own rating."""

    v_set_pu: float
    r_filter_pu: float
    x_filter_pu: float
    freq_droop_pct: float
    volt_droop_pct: float
    kpv: float
    kiv: float
    tp_s: float
    tq_s: float
    tv_s: float
    # Gain of the voltage measurement about the operating point (1: the controller reads its terminal). A
    # reference engine's GFM may regulate a reading that moves less than its bus (GridLAB-D's inverter_dyn
    # does); calibration fits it, a physical case keeps 1.
    v_sensor_gain: float
    e_max_pu: float
    e_min_pu: float
    v_set_min_pu: float  # set-point limiter on the total Vset (nominal + correction + attack)
    v_set_max_pu: float
    p_set_min_pu: float  # set-point limiter on the total Pset, per unit of the rating
    p_set_max_pu: float


@dataclass(frozen=True)
class GridFollowingControls:
    t_current_s: float


@dataclass(frozen=True)
class Inverter:
    number: int
    microgrid: int
    kind: str  # "gfm" or "gfl"
    node: str
    rating_kva: float
    p_set_kw: float
    q_set_kvar: float
    gfm: GridFormingControls | None
    gfl: GridFollowingControls | None

    @property
    def forming(self) -> GridFormingControls:
        """The grid-forming controls of a GFM (a ``TypeError`` for a grid-following inverter)."""
        if self.gfm is None:
            raise TypeError(f"inverter {self.number} is grid-following: it has no grid-forming controls")
        return self.gfm

    @property
    def following(self) -> GridFollowingControls:
        """The grid-following controls of a GFL (a ``TypeError`` for a grid-forming inverter)."""
        if self.gfl is None:
            raise TypeError(f"inverter {self.number} is grid-forming: it has no grid-following controls")
        return self.gfl


@dataclass(frozen=True)
class Case:
    name: str
    description: str
    folder: Path
    feeder: Feeder | ImportedFeeder
    base: Base
    load_scale: float
    source: StiffSource | None
    regulator_taps: dict[str, dict[str, int]]
    switch_states: dict[str, str]  # "a-b" -> "open" / "closed", for every switch of the feeder
    tie_switches: tuple[str, ...]
    microgrid_names: dict[int, str]
    inverters: tuple[Inverter, ...]

    @property
    def islanded(self) -> bool:
        return self.source is None

    @property
    def imported(self) -> bool:
        """Whether the feeder is an imported OpenDSS feeder (:mod:`jaxmg.grid.imported`)."""
        return isinstance(self.feeder, ImportedFeeder)

    @property
    def tie_ends(self) -> tuple[tuple[str, str], ...]:
        """The two nodes (buses) each tie switch joins: ``"a-b"`` on a hand-built feeder, the buses of the
        element's two terminals on an imported one."""
        if isinstance(self.feeder, ImportedFeeder):
            ends = []
            for tie in self.tie_switches:
                element = self.feeder.element(tie)
                assert element is not None  # load_case checked every tie
                half = len(element.nodes) // 2
                ends.append((element.nodes[0].split(".")[0], element.nodes[half].split(".")[0]))
            return tuple(ends)
        return tuple((a, b) for a, b in (tie.split("-") for tie in self.tie_switches))

    def hand_built_feeder(self, what: str) -> Feeder:
        """The hand-built feeder, for ``what`` that needs its tables; an imported one is refused in one line."""
        if not isinstance(self.feeder, Feeder):
            raise DataError(
                self.folder / "case.toml", None, "case.feeder", self.feeder.name, f"{what} needs a hand-built feeder"
            )
        return self.feeder

    @property
    def gfms(self) -> tuple[Inverter, ...]:
        return tuple(inv for inv in self.inverters if inv.kind == "gfm")

    @property
    def gfls(self) -> tuple[Inverter, ...]:
        return tuple(inv for inv in self.inverters if inv.kind == "gfl")


def _get(table: dict[str, Any], key: str, path: Path, section: str) -> Any:
    if key not in table:
        raise DataError(path, None, f"{section}.{key}", None, "missing")
    return table[key]


def _toml_number(table: dict[str, Any], key: str, path: Path, section: str, *, positive: bool = False) -> float:
    value = _get(table, key, path, section)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise DataError(path, None, f"{section}.{key}", value, "must be a number")
    if positive and value <= 0:
        raise DataError(path, None, f"{section}.{key}", value, "must be positive")
    return float(value)


def load_case(name_or_path: str | Path) -> Case:
    """Read a case by name (a folder of the network-data root) or by path to its folder."""
    folder = Path(name_or_path)
    if not folder.is_dir():
        folder = network_data_root() / str(name_or_path)
    path = folder / "case.toml"
    if not path.is_file():
        known = sorted(p.name for p in network_data_root().iterdir() if (p / "case.toml").is_file())
        raise DataError(path, None, "(file)", str(name_or_path), f"no such case; known cases: {known}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise DataError(path, None, "(toml)", None, str(error)) from None

    meta = _get(data, "case", path, "")
    feeder_name = _get(meta, "feeder", path, "case")
    feeder_folder = folder.parent / feeder_name
    if is_imported_feeder(feeder_folder):
        return _imported_case(folder, path, data, load_imported_feeder(feeder_folder))
    feeder = load_feeder(feeder_folder)
    base, load_scale = _base(data, path)

    source = None
    if "source" in data:
        table = data["source"]
        source = StiffSource(
            node=str(_get(table, "node", path, "source")),
            v_pu=_toml_number(table, "v_pu", path, "source", positive=True),
            angle_deg=_toml_number(table, "angle_deg", path, "source"),
        )

    switch_states = {s.key: s.normal_state for s in feeder.switches}
    for key, state in data.get("switches", {}).items():
        if key not in switch_states:
            reverse = "-".join(reversed(key.split("-")))
            if reverse not in switch_states:
                raise DataError(path, None, f"switches.{key}", state, "no such switch in switches.csv")
            key = reverse
        if state not in ("open", "closed"):
            raise DataError(path, None, f"switches.{key}", state, "must be 'open' or 'closed'")
        switch_states[key] = state

    taps = _read_taps(data.get("regulator_taps", {}), feeder, path)

    micro = data.get("microgrids", {})
    ties = tuple(micro.get("tie_switches", ()))
    for tie in ties:
        if tie not in switch_states:
            raise DataError(path, None, "microgrids.tie_switches", tie, "no such switch in switches.csv")
    names, inverters = _names_and_inverters(folder, path, micro, source)

    return Case(
        name=str(meta.get("name", folder.name)),
        description=str(meta.get("description", "")),
        folder=folder,
        feeder=feeder,
        base=base,
        load_scale=load_scale,
        source=source,
        regulator_taps=taps,
        switch_states=switch_states,
        tie_switches=ties,
        microgrid_names=names,
        inverters=inverters,
    )


def _names_and_inverters(
    folder: Path, path: Path, micro: dict[str, Any], source: StiffSource | None
) -> tuple[dict[int, str], tuple[Inverter, ...]]:
    """The microgrids' names and the case's inverters (``inverters.csv`` if the case has one); an islanded case
    without a grid-forming inverter is refused."""
    names = {int(k): str(v) for k, v in micro.get("names", {}).items()}
    inverters = _read_inverters(folder, names) if (folder / "inverters.csv").exists() else ()
    if source is None and not any(inv.kind == "gfm" for inv in inverters):
        raise DataError(path, None, "source", None, "an islanded case (no [source]) needs grid-forming inverters")
    return names, inverters


def _base(data: dict[str, Any], path: Path) -> tuple[Base, float]:
    base_table = _get(data, "base", path, "")
    base = Base(
        kv_ll=_toml_number(base_table, "kv_ll", path, "base", positive=True),
        kva=_toml_number(base_table, "kva", path, "base", positive=True),
        frequency_hz=_toml_number(base_table, "frequency_hz", path, "base", positive=True),
    )
    load_scale = _toml_number(_get(data, "loads", path, ""), "scale", path, "loads")
    if load_scale < 0:
        raise DataError(path, None, "loads.scale", load_scale, "must not be negative")
    return base, load_scale


def _imported_case(folder: Path, path: Path, data: dict[str, Any], feeder: ImportedFeeder) -> Case:
    """A case on an imported feeder: its switches are OpenDSS element names (``"Line.671692" = "open"``), any
    element in service may be opened, and ``[source] opendss = true`` keeps the feeder's own source."""
    base, load_scale = _base(data, path)
    meta = data["case"]
    if data.get("regulator_taps"):
        raise DataError(path, None, "regulator_taps", None, "an imported feeder's taps are the ones OpenDSS solved")
    switch_states = {e.name: ("closed" if e.enabled else "open") for e in feeder.elements if e.is_switch}
    for key, state in data.get("switches", {}).items():
        element = feeder.element(key)
        if element is None:
            raise DataError(path, None, f"switches.{key}", state, "no such element in elements.csv")
        if state not in ("open", "closed"):
            raise DataError(path, None, f"switches.{key}", state, "must be 'open' or 'closed'")
        if state == "closed" and not element.enabled:
            raise DataError(path, None, f"switches.{key}", state, "disabled in the OpenDSS file: it has no admittance")
        switch_states[element.name] = state
    source = None
    table = data.get("source", {})
    source_open = any(switch_states.get(e.name) == "open" for e in feeder.elements if e.cls == "vsource")
    if table.get("opendss") is True and not source_open:
        emf = next(iter(feeder.source_emf.values()))
        v_base = feeder.node_kv_base_ln[next(iter(feeder.source_emf))] * 1000.0
        source = StiffSource(node=feeder.source_bus, v_pu=abs(emf) / v_base, angle_deg=float(np.degrees(np.angle(emf))))
    elif table:
        raise DataError(path, None, "source", table, "a case on an imported feeder has [source] opendss = true or none")
    micro = data.get("microgrids", {})
    ties = tuple(str(t) for t in micro.get("tie_switches", ()))
    for tie in ties:
        if feeder.element(tie) is None:
            raise DataError(path, None, "microgrids.tie_switches", tie, "no such element in elements.csv")
    names, inverters = _names_and_inverters(folder, path, micro, source)
    return Case(
        name=str(meta.get("name", folder.name)),
        description=str(meta.get("description", "")),
        folder=folder,
        feeder=feeder,
        base=base,
        load_scale=load_scale,
        source=source,
        regulator_taps={},
        switch_states=switch_states,
        tie_switches=ties,
        microgrid_names=names,
        inverters=inverters,
    )


def _read_taps(table: dict[str, Any], feeder: Feeder, path: Path) -> dict[str, dict[str, int]]:
    by_id = {r.regulator: r for r in feeder.regulators}
    taps: dict[str, dict[str, int]] = {}
    for reg_id, per_phase in table.items():
        field = f"regulator_taps.{reg_id}"
        if reg_id not in by_id:
            raise DataError(path, None, field, reg_id, "no such regulator in regulators.csv")
        if not isinstance(per_phase, dict):
            raise DataError(path, None, field, per_phase, "must be a table such as { A = 7 }")
        for phase, tap in per_phase.items():
            if phase not in by_id[reg_id].phases:
                raise DataError(
                    path,
                    None,
                    f"{field}.{phase}",
                    tap,
                    f"regulator {reg_id} regulates {by_id[reg_id].phases}",
                )
            if isinstance(tap, bool) or not isinstance(tap, int) or abs(tap) > MAX_TAP:
                raise DataError(
                    path, None, f"{field}.{phase}", tap, f"must be an integer step in [-{MAX_TAP}, {MAX_TAP}]"
                )
        taps[reg_id] = {p: int(t) for p, t in per_phase.items()}
    return taps


def _read_inverters(folder: Path, microgrid_names: dict[int, str]) -> tuple[Inverter, ...]:
    """The inverters of ``inverters.csv`` in number order, each with its controls from ``gfm.csv`` or
    ``gfl.csv`` (one row there per inverter of that kind, none for another)."""
    path = folder / "inverters.csv"
    rows = read_table(
        path,
        {
            "inverter": parse_positive_int,
            "microgrid": parse_positive_int,
            "kind": parse_one_of("gfm", "gfl"),
            "node": parse_text,
            "rating_kva": parse_positive,
            "p_set_kw": parse_number,
            "q_set_kvar": parse_number,
        },
    )
    controls = _read_controls(folder)
    inverters = []
    numbers = set()
    for row, r in rows:
        number = r["inverter"]
        if number in numbers:
            raise DataError(path, row, "inverter", number, "duplicate inverter number")
        numbers.add(number)
        if microgrid_names and r["microgrid"] not in microgrid_names:
            raise DataError(path, row, "microgrid", r["microgrid"], f"not among {sorted(microgrid_names)}")
        if abs(complex(r["p_set_kw"], r["q_set_kvar"])) > r["rating_kva"]:
            raise DataError(path, row, "p_set_kw", r["p_set_kw"], "set-point exceeds the rating")
        gfm, gfl = _controls_of(path, row, r, controls)
        inverters.append(
            Inverter(
                number,
                r["microgrid"],
                r["kind"],
                r["node"],
                r["rating_kva"],
                r["p_set_kw"],
                r["q_set_kvar"],
                gfm,
                gfl,
            )
        )
    for table_path, table in controls.values():
        for number, (row, _) in table.items():
            if number not in numbers:
                raise DataError(table_path, row, "inverter", number, "not in inverters.csv")
    return tuple(sorted(inverters, key=lambda inv: inv.number))


ControlRows = dict[int, tuple[int, dict[str, Any]]]
"""One controls table's rows by inverter number: (line number, parsed row)."""


def _read_controls(folder: Path) -> dict[str, tuple[Path, ControlRows]]:
    """The ``gfm.csv`` and ``gfl.csv`` tables by inverter kind, each with its path."""
    gfm_path, gfl_path = folder / "gfm.csv", folder / "gfl.csv"
    gfm_rows = {
        r["inverter"]: (row, r)
        for row, r in read_table(
            gfm_path,
            {
                "inverter": parse_positive_int,
                "v_set_pu": parse_positive,
                "r_filter_pu": parse_positive,
                "x_filter_pu": parse_positive,
                "freq_droop_pct": parse_positive,
                "volt_droop_pct": parse_positive,
                "kpv": parse_number,
                "kiv": parse_positive,
                "tp_s": parse_positive,
                "tq_s": parse_positive,
                "tv_s": parse_positive,
                "v_sensor_gain": parse_positive,
                "e_max_pu": parse_positive,
                "e_min_pu": parse_number,
                "v_set_min_pu": parse_positive,
                "v_set_max_pu": parse_positive,
                "p_set_min_pu": parse_number,
                "p_set_max_pu": parse_positive,
            },
        )
    }
    gfl_rows = {
        r["inverter"]: (row, r)
        for row, r in read_table(gfl_path, {"inverter": parse_positive_int, "t_current_s": parse_positive})
    }
    return {"gfm": (gfm_path, gfm_rows), "gfl": (gfl_path, gfl_rows)}


def _controls_of(
    path: Path, row: int, r: dict[str, Any], controls: dict[str, tuple[Path, ControlRows]]
) -> tuple[GridFormingControls | None, GridFollowingControls | None]:
    """The controls of the inverter on ``row`` of ``inverters.csv``: from its own kind's table, where it must
    have a row, and not in the other kind's; a GFM's limits must hold its own set-points."""
    number, kind = r["inverter"], r["kind"]
    own_path, own = controls[kind]
    other_path, other = controls["gfl" if kind == "gfm" else "gfm"]
    if number not in own:
        raise DataError(own_path, None, "inverter", number, f"{kind} inverter {number} has no row here")
    if number in other:
        raise DataError(other_path, other[number][0], "inverter", number, f"inverter {number} is a {kind}")
    params = {k: v for k, v in own[number][1].items() if k != "inverter"}
    if kind == "gfl":
        return None, GridFollowingControls(**params)
    gfm = GridFormingControls(**params)
    if gfm.e_min_pu >= gfm.e_max_pu:
        raise DataError(own_path, own[number][0], "e_min_pu", gfm.e_min_pu, "must be below e_max_pu")
    if not gfm.v_set_min_pu <= gfm.v_set_pu <= gfm.v_set_max_pu:
        raise DataError(own_path, own[number][0], "v_set_pu", gfm.v_set_pu, "outside its limiter band")
    p_set_pu = r["p_set_kw"] / r["rating_kva"]
    if not gfm.p_set_min_pu <= p_set_pu <= gfm.p_set_max_pu:
        raise DataError(path, row, "p_set_kw", r["p_set_kw"], "outside the GFM's limiter band")
    return gfm, None


__all__ = [
    "DEFAULT_ISLANDED_CASE",
    "PHASES",
    "TAP_STEP_PU",
    "Base",
    "Case",
    "Inverter",
    "load_case",
    "network_data_root",
]
