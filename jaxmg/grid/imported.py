"""A feeder folder written by the OpenDSS importer (:mod:`jaxmg.grid.opendss`), read back for the network model.

Nodes are OpenDSS's ``bus.conductor``; conductors 1, 2, 3 are phases A, B, C (OpenDSS's convention), so a
three-phase bus carries the node-phases ``(bus, 'A')``, ``(bus, 'B')``, ``(bus, 'C')`` that inverters and
meters address; any other conductor (a neutral, a fourth wire) keeps its number as its phase label.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxmg.errors import DataError
from jaxmg.grid.tables import parse_number, parse_one_of, parse_positive, parse_positive_int, parse_text, read_table

FEEDER_FILE = "feeder.toml"
FORMAT = "opendss-primitive/1"
# OpenDSS load models the power flow represents: constant PQ, constant Z, motor (P, Z for Q), CVR, constant
# |I|, ZIPV.
LOAD_MODELS = frozenset({1, 2, 3, 4, 5, 8})
CONDUCTOR_PHASE = {"1": "A", "2": "B", "3": "C"}
GROUND = "0"


def phase_label(conductor: str) -> str:
    """The phase label of an OpenDSS conductor number: A, B, C for 1, 2, 3, the number itself otherwise."""
    return CONDUCTOR_PHASE.get(conductor, conductor)


def node_phase(node: str) -> tuple[str, str]:
    """``'671.2'`` -> ``('671', 'B')``."""
    bus, conductor = node.rsplit(".", 1)
    return bus, phase_label(conductor)


@dataclass(frozen=True)
class Element:
    """A power delivery element or source: its OpenDSS name and class, the nodes of its primitive matrix
    (``'0'`` for ground), and the matrix in siemens (zero where the file has no entry)."""

    name: str
    cls: str
    nodes: tuple[str, ...]
    is_switch: bool
    enabled: bool
    admittance: np.ndarray  # complex (n, n), siemens


@dataclass(frozen=True)
class Load:
    name: str
    nodes: tuple[str, ...]
    connection: str
    phases: int
    model: int
    kw: float
    kvar: float
    kv: float
    vminpu: float
    vmaxpu: float
    vlowpu: float
    cvr_watts: float
    cvr_vars: float
    zipv: tuple[float, ...]
    rneut_ohm: float
    xneut_ohm: float

    @property
    def v_base_volts(self) -> float:
        """The voltage across one of its phases at nominal: OpenDSS's load voltage base."""
        if self.connection == "delta" or self.phases == 1:
            return self.kv * 1000.0
        return self.kv * 1000.0 / np.sqrt(3.0)


@dataclass(frozen=True)
class ImportedFeeder:
    """An imported feeder: its nodes with bases and OpenDSS's solution, elements, sources and loads."""

    folder: Path
    name: str
    frequency_hz: float
    load_multiplier: float
    node_kv_base_ln: dict[str, float]
    opendss_voltage: dict[str, complex]  # volts, the reference solution the import recorded
    elements: tuple[Element, ...]
    source_emf: dict[str, complex]  # EMF node -> volts
    loads: tuple[Load, ...]

    @property
    def source_bus(self) -> str:
        """The bus the (first) source feeds."""
        return next(iter(self.source_emf)).split(".")[0].removesuffix("_emf")

    def element(self, name: str) -> Element | None:
        lowered = name.lower()
        return next((e for e in self.elements if e.name.lower() == lowered), None)


def is_imported_feeder(folder: Path) -> bool:
    return (folder / FEEDER_FILE).is_file()


def _parse_bool(value: str) -> bool:
    return parse_one_of("true", "false")(value) == "true"


def _parse_nodes(value: str) -> tuple[str, ...]:
    nodes = tuple(value.split())
    if not nodes:
        raise ValueError("no nodes")
    for node in nodes:
        if node != GROUND and "." not in node:
            raise ValueError(f"node {node!r} is not bus.conductor")
    return nodes


def load_imported_feeder(folder: str | Path) -> ImportedFeeder:
    """Read an imported feeder folder; every table is checked, a bad value refused in one line."""
    folder = Path(folder)
    meta_path = folder / FEEDER_FILE
    try:
        meta = tomllib.loads(meta_path.read_text())["feeder"]
    except (tomllib.TOMLDecodeError, KeyError) as error:
        raise DataError(meta_path, None, "[feeder]", None, f"not an imported feeder's header ({error})") from None
    if meta.get("format") != FORMAT:
        raise DataError(meta_path, None, "feeder.format", meta.get("format"), f"expected {FORMAT!r}")
    nodes = read_table(
        folder / "nodes.csv",
        {"node": parse_text, "kv_base_ln": parse_positive, "opendss_v_re_volts": parse_number,
         "opendss_v_im_volts": parse_number},
    )  # fmt: skip
    kv_base = {r["node"]: r["kv_base_ln"] for _, r in nodes}
    voltage = {r["node"]: complex(r["opendss_v_re_volts"], r["opendss_v_im_volts"]) for _, r in nodes}
    elements = _read_elements(folder, kv_base)
    emf = {}
    for line, row in read_table(
        folder / "sources.csv",
        {"source": parse_text, "node": parse_text, "kv_ln": parse_positive, "angle_deg": parse_number},
    ):
        if row["node"] not in kv_base:
            raise DataError(folder / "sources.csv", line, "node", row["node"], "not in nodes.csv")
        emf[row["node"]] = row["kv_ln"] * 1000.0 * np.exp(1j * np.deg2rad(row["angle_deg"]))
    return ImportedFeeder(
        folder=folder,
        name=str(meta.get("name", folder.name)),
        frequency_hz=float(meta.get("frequency_hz", 60.0)),
        load_multiplier=float(meta.get("load_multiplier", 1.0)),
        node_kv_base_ln=kv_base,
        opendss_voltage=voltage,
        elements=elements,
        source_emf=emf,
        loads=_read_loads(folder, kv_base),
    )


def _read_elements(folder: Path, kv_base: dict[str, float]) -> tuple[Element, ...]:
    path = folder / "elements.csv"
    rows = read_table(
        path,
        {"element": parse_text, "class": parse_text, "nodes": _parse_nodes, "is_switch": _parse_bool,
         "enabled": _parse_bool},
    )  # fmt: skip
    position: dict[str, dict[str, int]] = {}
    for line, row in rows:
        for node in row["nodes"]:
            if row["enabled"] and node != GROUND and node not in kv_base:
                raise DataError(path, line, "nodes", node, "not in nodes.csv")
        key = row["element"].lower()
        if key in position:
            raise DataError(path, line, "element", row["element"], "listed twice")
        position[key] = {}
        for k, node in enumerate(row["nodes"]):
            position[key].setdefault(node, k)
    matrices = {r["element"].lower(): np.zeros((len(r["nodes"]),) * 2, complex) for _, r in rows}
    entries_path = folder / "admittances.csv"
    for line, entry in read_table(
        entries_path,
        {"element": parse_text, "row_node": parse_text, "column_node": parse_text, "g_siemens": parse_number,
         "b_siemens": parse_number},
    ):  # fmt: skip
        key = entry["element"].lower()
        if key not in position:
            raise DataError(entries_path, line, "element", entry["element"], "not in elements.csv")
        where = position[key]
        for column in ("row_node", "column_node"):
            if entry[column] not in where:
                raise DataError(entries_path, line, column, entry[column], f"not a node of {entry['element']}")
        matrices[key][where[entry["row_node"]], where[entry["column_node"]]] = complex(
            entry["g_siemens"], entry["b_siemens"]
        )
    return tuple(
        Element(r["element"], r["class"], r["nodes"], r["is_switch"], r["enabled"], matrices[r["element"].lower()])
        for _, r in rows
    )


def _parse_zipv(value: str) -> tuple[float, ...]:
    numbers = tuple(parse_number(v) for v in value.split())
    if len(numbers) != 7:
        raise ValueError(f"needs 7 numbers, got {len(numbers)}")
    return numbers


def _read_loads(folder: Path, kv_base: dict[str, float]) -> tuple[Load, ...]:
    path = folder / "loads.csv"
    rows = read_table(
        path,
        {"load": parse_text, "nodes": _parse_nodes, "connection": parse_one_of("wye", "delta"),
         "phases": parse_positive_int, "model": parse_positive_int, "kw": parse_number, "kvar": parse_number,
         "kv": parse_positive, "vminpu": parse_number, "vmaxpu": parse_number, "vlowpu": parse_number,
         "cvr_watts": parse_number, "cvr_vars": parse_number, "zipv": _parse_zipv, "rneut_ohm": parse_number,
         "xneut_ohm": parse_number},
    )  # fmt: skip
    loads = []
    for line, row in rows:
        if row["model"] not in LOAD_MODELS:
            raise DataError(path, line, "model", row["model"], f"OpenDSS load models {sorted(LOAD_MODELS)} only")
        for node in row["nodes"]:
            if node != GROUND and node not in kv_base:
                raise DataError(path, line, "nodes", node, "not in nodes.csv")
        if row["nodes"][0] == GROUND:
            raise DataError(path, line, "nodes", " ".join(row["nodes"]), "its first phase is tied to ground")
        loads.append(Load(name=row["load"], **{k: v for k, v in row.items() if k != "load"}))
    return tuple(loads)
