"""Import an OpenDSS feeder into a jaxmg feeder folder, with the OpenDSS engine itself (``dss-python``).

    python -m jaxmg.grid.opendss PATH/Master.dss --out network_data/<name> [--kva 1000] [--overwrite]

The engine compiles the file and solves it once with its own controls (regulator taps, capacitor switching),
then once more with the controls frozen at that state and the tolerance tightened; that solution is the
reference the folder records. Everything linear is taken from the engine as it solved it: each power
delivery element's primitive admittance matrix (lines and switches of any phasing, triplex, transformers of
any winding count and connection, regulators at their solved taps, capacitors in their solved state,
reactors), each source's series admittance and EMFs, the buses' voltage bases. Loads are recorded with their
OpenDSS model and parameters; :mod:`jaxmg.grid.imported_network` turns them into the power flow's non-linear
injections with OpenDSS's own voltage bands.

Refused, in one line naming the file or element: a file that does not compile, a circuit with no source or
with a source not tied to ground, a bus without a voltage base, and power conversion elements the power
flow cannot represent (generators, PV systems, storage, current sources). Control and protection elements
(RegControl, CapControl, fuses, reclosers, relays, meters, monitors) do not act in a snapshot: their settings
are recorded where the power flow's state came from them (regulators, capacitors) and the rest is listed in
``feeder.toml`` with a one-line warning each.

The folder (read by :func:`jaxmg.grid.imported.load_imported_feeder`):

* ``feeder.toml``: where it came from (file name, engine version, the solve), the controls not modelled.
* ``nodes.csv``: every node ``bus.conductor`` with its line-to-neutral voltage base and OpenDSS's solved
  voltage (the reference).
* ``elements.csv`` and ``admittances.csv``: each power delivery element and source with its OpenDSS class
  and the nodes of its primitive matrix; the matrix entries in siemens. A conductor tied to ground has no
  row: ground is the reference. A source's second terminal (ground) is its EMF node ``<bus>_emf.<k>``.
* ``sources.csv``: each source's EMF per node (kV, degrees).
* ``loads.csv``: each load, its nodes, connection, model and parameters (kW, kvar, kV, voltage band).
* ``regulators.csv``, ``capacitors.csv``: the solved taps and capacitor states, and their controls' settings.
* ``case.toml``: the standard case of the feeder as OpenDSS solved it.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import shutil
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from jaxmg.errors import DataError, InputError
from jaxmg.grid.imported import FORMAT, LOAD_MODELS

TIGHT_TOLERANCE = 1e-10
MAX_ITERATIONS = 500
# Elements that only act between solves (controls, protection, meters): recorded, not modelled.
NOT_ACTING = {"regcontrol", "capcontrol", "fuse", "recloser", "relay", "energymeter", "monitor", "swtcontrol"}
# Power delivery elements: linear, taken whole as the engine's primitive admittance matrix.
POWER_DELIVERY = {"line", "transformer", "capacitor", "reactor", "autotrans"}


class OpenDSSImportWarning(UserWarning):
    """An element imported as the nearest supported model, or recorded but not modelled."""


@dataclass(frozen=True)
class ImportSummary:
    """What an import wrote: counts, and the engine's own solve of the feeder."""

    folder: Path
    n_nodes: int
    n_elements: int
    n_loads: int
    opendss_iterations: int
    warnings: tuple[str, ...]


def _engine():
    from dss import DSS  # only the importer (and the OpenDSS cross-checks) need the engine

    DSS.AllowForms = False
    return DSS


def _command(dss: Any, path: Path, command: str) -> str:
    try:
        dss.Text.Command = command
    except Exception as error:  # the engine's own exception type differs between dss-python releases
        raise DataError(path, None, "(opendss)", command, _one_line(error)) from None
    return str(dss.Text.Result)


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split())


def compile_feeder(path: Path) -> Any:
    """Compile ``path`` with the engine, solve it with its controls, then freeze the controls and solve it again
    to ``TIGHT_TOLERANCE``; returns the engine's active circuit."""
    if not path.is_file():
        raise DataError(path, None, "(file)", str(path), "file not found")
    dss = _engine()
    _command(dss, path, "clear")
    with _cwd(path.parent):
        _command(dss, path, f'compile "{path.resolve()}"')
    circuit = dss.ActiveCircuit
    _command(dss, path, f"set maxiterations={MAX_ITERATIONS}")
    _command(dss, path, f"set maxcontroliter={MAX_ITERATIONS}")
    _command(dss, path, "set mode=snapshot")
    _solve(circuit, path)
    if circuit.NumNodes == 0:
        raise DataError(path, None, "(circuit)", None, "the file defines no circuit")
    if not circuit.Solution.Converged:
        raise DataError(path, None, "(solve)", None, "OpenDSS's own solve (with controls) did not converge")
    _command(dss, path, "set controlmode=off")
    _command(dss, path, f"set tolerance={TIGHT_TOLERANCE}")
    _solve(circuit, path)
    if not circuit.Solution.Converged:
        raise DataError(path, None, "(solve)", None, f"OpenDSS did not converge to {TIGHT_TOLERANCE}")
    return circuit


def _solve(circuit: Any, path: Path) -> None:
    try:
        circuit.Solution.Solve()
    except Exception as error:  # the engine's own exception type differs between dss-python releases
        raise DataError(path, None, "(solve)", None, _one_line(error)) from None


@contextlib.contextmanager
def _cwd(folder: Path) -> Iterator[None]:
    # The engine changes the working directory on compile; every import leaves it as it found it.
    before = os.getcwd()
    try:
        yield
    finally:
        os.chdir(before)


def _node_names(bus_names: list[str], node_order: list[int], n_conductors: int) -> list[str]:
    """``bus.k`` for each row of an element's primitive matrix; ``0`` for a conductor tied to ground."""
    names = []
    for row, node in enumerate(node_order):
        bus = bus_names[row // n_conductors].split(".")[0].lower()
        names.append("0" if node == 0 else f"{bus}.{node}")
    return names


def _written_nodes(bus_name: str, n_conductors: int) -> list[str]:
    """The nodes a bus name as written connects (``'650.1.2'``; a bare ``'650'`` is conductors 1 to n)."""
    bus, *conductors = bus_name.lower().split(".")
    conductors = conductors or [str(k + 1) for k in range(n_conductors)]
    return ["0" if c == "0" else f"{bus}.{c}" for c in conductors]


def _matrix(flat: Any, order: int) -> np.ndarray:
    values = np.asarray(flat, dtype=float)
    return (values[0::2] + 1j * values[1::2]).reshape(order, order)


def _element_rows(
    circuit: Any, path: Path
) -> tuple[list[dict[str, Any]], list[tuple[str, str, str, complex]], list[str]]:
    """The elements table, the admittance entries and the warnings."""
    elements: list[dict[str, Any]] = []
    entries: list[tuple[str, str, str, complex]] = []
    notes: list[str] = []
    for full_name in circuit.AllElementNames:
        cls = full_name.split(".")[0].lower()
        circuit.SetActiveElement(full_name)
        element = circuit.ActiveCktElement
        if cls in NOT_ACTING or cls == "load":
            continue
        if cls not in POWER_DELIVERY and cls != "vsource":
            if element.Enabled:
                raise DataError(path, None, full_name, cls, "not supported: the power flow models loads and sources")
            continue
        n_cond = element.NumConductors
        if not element.Enabled:
            # An element out of service has no nodes in the solved circuit: its buses are as written.
            disabled = [node for name in element.BusNames for node in _written_nodes(name, n_cond)]
            elements.append(_element_record(circuit, full_name, cls, disabled, enabled=False))
            notes.append(f"{full_name} is disabled in the file: imported open")
            continue
        nodes = _node_names(list(element.BusNames), list(element.NodeOrder), n_cond)
        order = len(nodes)
        if cls == "vsource":
            if any(n != "0" for n in nodes[n_cond:]):
                raise DataError(path, None, full_name, element.BusNames[1], "a source's second terminal must be ground")
            bus = nodes[0].split(".")[0]
            nodes = nodes[:n_cond] + [f"{bus}_emf.{k + 1}" for k in range(n_cond)]
        y = _matrix(element.Yprim, order)
        if not np.allclose(y, y.T, rtol=1e-9, atol=1e-9 * max(1.0, float(np.abs(y).max()))):
            raise DataError(path, None, full_name, cls, "its primitive admittance matrix is not symmetric")
        elements.append(_element_record(circuit, full_name, cls, nodes, enabled=True))
        for i in range(order):
            for j in range(order):
                if nodes[i] != "0" and nodes[j] != "0" and y[i, j] != 0:
                    entries.append((full_name, nodes[i], nodes[j], complex(y[i, j])))
    return elements, entries, notes


def _element_record(circuit: Any, full_name: str, cls: str, nodes: list[str], *, enabled: bool) -> dict[str, Any]:
    is_switch = False
    if cls == "line":
        circuit.Lines.Name = full_name.split(".", 1)[1]
        is_switch = bool(circuit.Lines.IsSwitch)
    return {
        "element": full_name,
        "class": cls,
        "nodes": " ".join(nodes),
        "is_switch": str(is_switch).lower(),
        "enabled": str(enabled).lower(),
    }


def _load_rows(dss: Any, circuit: Any, path: Path) -> list[dict[str, Any]]:
    """The loads table: each enabled load with its nodes, connection, OpenDSS model and parameters."""
    rows = []
    loads = circuit.Loads
    index = loads.First
    while index:
        name = loads.Name
        circuit.SetActiveElement(f"Load.{name}")
        element = circuit.ActiveCktElement
        if element.Enabled:
            model = int(loads.Model)
            if model not in LOAD_MODELS:
                raise DataError(
                    path, None, f"Load.{name}", f"model={model}", f"not supported (models {sorted(LOAD_MODELS)})"
                )
            zipv = [float(v) for v in loads.ZIPV] if model == 8 else [0.0] * 7
            if model == 8 and zipv[6] > 0:
                warnings.warn(
                    f"Load.{name}: ZIPV cut-off voltage {zipv[6]} pu not modelled (the load never drops out)",
                    OpenDSSImportWarning,
                    stacklevel=2,
                )
            nodes = _node_names(list(element.BusNames), list(element.NodeOrder), element.NumConductors)
            rows.append(
                {
                    "load": f"Load.{name}",
                    "nodes": " ".join(nodes),
                    "connection": "delta" if loads.IsDelta else "wye",
                    "phases": element.NumPhases,
                    "model": model,
                    "kw": repr(float(loads.kW)),
                    "kvar": repr(float(loads.kvar)),
                    "kv": repr(float(loads.kV)),
                    "vminpu": repr(float(loads.Vminpu)),
                    "vmaxpu": repr(float(loads.Vmaxpu)),
                    "vlowpu": repr(float(_command(dss, path, f"? Load.{name}.vlowpu"))),
                    "cvr_watts": repr(float(loads.CVRwatts)),
                    "cvr_vars": repr(float(loads.CVRvars)),
                    "zipv": " ".join(repr(v) for v in zipv),
                    "rneut_ohm": repr(float(loads.Rneut)),
                    "xneut_ohm": repr(float(loads.Xneut)),
                }
            )
        index = loads.Next
    return rows


def _source_rows(circuit: Any, elements: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each source's EMF per phase node: its per-unit magnitude on its base kV, phase k at angle - 120 k."""
    rows = []
    sources = circuit.Vsources
    index = sources.First
    while index:
        name = f"Vsource.{sources.Name}"
        record = next(e for e in elements if e["element"].lower() == name.lower())
        nodes = record["nodes"].split()
        emf_nodes = nodes[len(nodes) // 2 :]
        phases = sources.Phases
        kv_ln = sources.pu * sources.BasekV / (math.sqrt(3.0) if phases > 1 else 1.0)
        for k, node in enumerate(emf_nodes):
            rows.append(
                {
                    "source": record["element"],
                    "node": node,
                    "kv_ln": repr(kv_ln),
                    "angle_deg": repr(float(sources.AngleDeg) - 360.0 * k / phases),
                }
            )
        index = sources.Next
    return rows


def _node_rows(circuit: Any, path: Path, source_rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every node with its line-to-neutral voltage base and OpenDSS's solved voltage; a source's EMF nodes
    take the base of the bus they feed."""
    rows = []
    base_of_bus: dict[str, float] = {}
    voltages = np.asarray(circuit.AllBusVolts, dtype=float)
    solved = voltages[0::2] + 1j * voltages[1::2]
    for k, name in enumerate(circuit.AllNodeNames):
        bus = name.split(".")[0].lower()
        if bus not in base_of_bus:
            circuit.SetActiveBus(bus)
            base_of_bus[bus] = float(circuit.ActiveBus.kVBase)
            if base_of_bus[bus] <= 0:
                raise DataError(path, None, f"bus {bus}", 0.0, "no voltage base (set voltagebases=[...] and calcv)")
        rows.append(_node_row(name.lower(), base_of_bus[bus], solved[k]))
    for source in source_rows:
        bus = source["node"].split(".")[0].removesuffix("_emf")
        emf = float(source["kv_ln"]) * np.exp(1j * np.deg2rad(float(source["angle_deg"]))) * 1000.0
        rows.append(_node_row(source["node"], base_of_bus[bus], emf))
    return rows


def _node_row(name: str, kv_base_ln: float, voltage: complex) -> dict[str, Any]:
    bus, conductor = name.split(".")
    return {
        "node": name,
        "bus": bus,
        "conductor": conductor,
        "kv_base_ln": repr(kv_base_ln),
        "opendss_v_re_volts": repr(float(voltage.real)),
        "opendss_v_im_volts": repr(float(voltage.imag)),
    }


def _regulator_rows(circuit: Any) -> list[dict[str, Any]]:
    """Each regulator control: its transformer's solved tap and the control's settings."""
    rows = []
    controls = circuit.RegControls
    index = controls.First
    while index:
        circuit.Transformers.Name = controls.Transformer
        circuit.Transformers.Wdg = controls.Winding
        rows.append(
            {
                "regcontrol": f"RegControl.{controls.Name}",
                "transformer": f"Transformer.{controls.Transformer}",
                "winding": controls.Winding,
                "solved_tap_pu": repr(float(circuit.Transformers.Tap)),
                "vreg_volts": repr(float(controls.ForwardVreg)),
                "band_volts": repr(float(controls.ForwardBand)),
                "pt_ratio": repr(float(controls.PTratio)),
                "ct_primary_amps": repr(float(controls.CTPrimary)),
                "r_volts": repr(float(controls.ForwardR)),
                "x_volts": repr(float(controls.ForwardX)),
            }
        )
        index = controls.Next
    return rows


def _capacitor_rows(circuit: Any) -> list[dict[str, Any]]:
    """Each capacitor with the states its control left it in (1 = step in service) and that control's name."""
    controlled: dict[str, str] = {}
    controls = circuit.CapControls
    index = controls.First
    while index:
        controlled[controls.Capacitor.lower()] = f"CapControl.{controls.Name}"
        index = controls.Next
    rows = []
    capacitors = circuit.Capacitors
    index = capacitors.First
    while index:
        rows.append(
            {
                "capacitor": f"Capacitor.{capacitors.Name}",
                "kvar": repr(float(capacitors.kvar)),
                "kv": repr(float(capacitors.kV)),
                "solved_states": " ".join(str(int(s)) for s in capacitors.States),
                "control": controlled.get(capacitors.Name.lower(), ""),
            }
        )
        index = capacitors.Next
    return rows


def _not_acting(circuit: Any) -> list[str]:
    """Elements that act only between solves and that the folder does not otherwise record (regulator and
    capacitor controls are: their solved state and settings are in regulators.csv and capacitors.csv)."""
    recorded = {"regcontrol", "capcontrol"}
    return [name for name in circuit.AllElementNames if name.split(".")[0].lower() in NOT_ACTING - recorded]


def _write_csv(path: Path, rows: list[dict[str, Any]], columns: list[str]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)


def _feeder_toml(source: Path, circuit: Any, dss: Any, iterations: int, not_acting: list[str]) -> str:
    listed = ",\n".join(f'    "{name}"' for name in not_acting)
    return (
        "# Imported by `python -m jaxmg.grid.opendss`: every table of this folder comes from the OpenDSS engine's\n"
        "# compile and solve of the file below (see jaxmg/grid/opendss/__init__.py for what each holds).\n"
        "[feeder]\n"
        f'format = "{FORMAT}"\n'
        f'name = "{circuit.Name}"\n'
        f'opendss_file = "{source.name}"\n'
        f'engine = "{" ".join(str(dss.Version).split()[:5])}"\n'
        f"frequency_hz = {float(circuit.Solution.Frequency)!r}\n"
        f"load_multiplier = {float(circuit.Solution.LoadMult)!r}\n"
        f"opendss_tolerance = {TIGHT_TOLERANCE!r}\n"
        f"opendss_iterations = {iterations}\n"
        "# Protection and metering do not act in a snapshot power flow: recorded here, not modelled (regulator\n"
        "# and capacitor controls are in regulators.csv and capacitors.csv, at the state they solved to).\n"
        f"not_modelled = [\n{listed}\n]\n"
    )


def _case_toml(name: str, kva: float, source_bus: str, kv_ll: float, frequency: float) -> str:
    return (
        "# The feeder as OpenDSS solved it: its own source, regulators and capacitors as solved, every switch as\n"
        "# in the file. This case checks the imported model against OpenDSS (validate.opendss.imported).\n"
        "[case]\n"
        f'name = "{name}"\n'
        f'description = "{name}: the standard case of the imported OpenDSS feeder"\n'
        f'feeder = "{name}"\n\n'
        "[base]\n"
        f"kv_ll = {kv_ll!r}          # the source bus's line-to-line base (node bases come from nodes.csv)\n"
        f"kva = {kva!r}          # three-phase power base; each phase is on a third of it\n"
        f"frequency_hz = {frequency!r}\n\n"
        "[loads]\n"
        "scale = 1.0\n\n"
        "[source]\n"
        f"opendss = true       # the feeder's own source (sources.csv), at bus {source_bus}\n"
    )


TABLES: dict[str, list[str]] = {
    "nodes.csv": ["node", "bus", "conductor", "kv_base_ln", "opendss_v_re_volts", "opendss_v_im_volts"],
    "elements.csv": ["element", "class", "nodes", "is_switch", "enabled"],
    "admittances.csv": ["element", "row_node", "column_node", "g_siemens", "b_siemens"],
    "sources.csv": ["source", "node", "kv_ln", "angle_deg"],
    "loads.csv": [
        "load", "nodes", "connection", "phases", "model", "kw", "kvar", "kv", "vminpu", "vmaxpu", "vlowpu",
        "cvr_watts", "cvr_vars", "zipv", "rneut_ohm", "xneut_ohm",
    ],
    "regulators.csv": [
        "regcontrol", "transformer", "winding", "solved_tap_pu", "vreg_volts", "band_volts", "pt_ratio",
        "ct_primary_amps", "r_volts", "x_volts",
    ],
    "capacitors.csv": ["capacitor", "kvar", "kv", "solved_states", "control"],
}  # fmt: skip


def import_feeder(
    source: str | Path, out: str | Path, *, kva: float = 1000.0, overwrite: bool = False
) -> ImportSummary:
    """Compile ``source`` with OpenDSS and write its feeder folder to ``out`` (whole or not at all).

    Args:
        source: the OpenDSS entry file (e.g. ``Master.dss``); its redirects are resolved from its folder.
        out: the feeder folder to write; its name is the feeder's and the standard case's name.
        kva: the three-phase power base of the standard case.
        overwrite: replace an existing folder at ``out`` (otherwise it is refused).

    Returns:
        What was written, with the warnings issued.
    """
    source, out = Path(source), Path(out)
    if out.exists() and not overwrite:
        raise InputError(f"--out: {out} exists (pass --overwrite to replace it)")
    dss = _engine()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", OpenDSSImportWarning)
        circuit = compile_feeder(source)
        iterations = int(circuit.Solution.Iterations)
        elements, entries, notes = _element_rows(circuit, source)
        sources = _source_rows(circuit, elements)
        if not sources:
            raise DataError(source, None, "Vsource", None, "the circuit has no source")
        tables = {
            "nodes.csv": _node_rows(circuit, source, sources),
            "elements.csv": elements,
            "admittances.csv": [
                {"element": e, "row_node": r, "column_node": c, "g_siemens": repr(y.real), "b_siemens": repr(y.imag)}
                for e, r, c, y in entries
            ],
            "sources.csv": sources,
            "loads.csv": _load_rows(dss, circuit, source),
            "regulators.csv": _regulator_rows(circuit),
            "capacitors.csv": _capacitor_rows(circuit),
        }
        not_acting = _not_acting(circuit)
        by_class: dict[str, int] = {}
        for name in not_acting:
            by_class[name.split(".")[0]] = by_class.get(name.split(".")[0], 0) + 1
        for cls, count in sorted(by_class.items()):
            warnings.warn(
                f"{count} {cls} element(s): protection or metering, not modelled", OpenDSSImportWarning, stacklevel=2
            )
        for note in notes:
            warnings.warn(note, OpenDSSImportWarning, stacklevel=2)
        first_source = sources[0]["node"].split(".")[0].removesuffix("_emf")
        circuit.SetActiveBus(first_source)
        kv_ll = round(float(circuit.ActiveBus.kVBase) * math.sqrt(3.0), 6)
        staging = out.with_name(f".{out.name}.{os.getpid()}.partial")
        shutil.rmtree(staging, ignore_errors=True)
        try:
            staging.mkdir(parents=True)
            for file, rows in tables.items():
                _write_csv(staging / file, rows, TABLES[file])
            (staging / "feeder.toml").write_text(_feeder_toml(source, circuit, dss, iterations, not_acting))
            (staging / "case.toml").write_text(
                _case_toml(out.name, kva, first_source, kv_ll, float(circuit.Solution.Frequency))
            )
            if out.exists():
                shutil.rmtree(out)
            os.replace(staging, out)
        except OSError as error:
            raise InputError(f"--out: cannot write {out} ({error.strerror}); nothing of it was written") from None
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    messages = tuple(str(w.message) for w in caught if issubclass(w.category, OpenDSSImportWarning))
    return ImportSummary(
        folder=out,
        n_nodes=len(tables["nodes.csv"]),
        n_elements=len(elements),
        n_loads=len(tables["loads.csv"]),
        opendss_iterations=iterations,
        warnings=messages,
    )
