"""Check the power flow of imported OpenDSS feeders against OpenDSS's own solution of the same files.

    python -m validate.opendss.imported FILE.dss [FILE.dss ...] [--float32] [--hand-built ieee123]

Each file is compiled and solved by the OpenDSS engine (its controls, then the controls frozen and the
tolerance tightened to 1e-10), imported into a temporary folder (:mod:`jaxmg.grid.opendss`), and its
standard case is solved by the JAX power flow. Every OpenDSS node is compared in OpenDSS's own per-unit
bases and names: the largest magnitude and angle differences and the share of OpenDSS's nodes the model
covers. It also counts the load phases OpenDSS's solution puts outside their nominal band (below
``vminpu`` or above ``vmaxpu``), where OpenDSS's load conventions bind.

``--hand-built CASE`` also compares the imported 123-node feeder with the hand-typed one (bus by bus, phase
magnitudes in per unit of each bus's base).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxmg import cli
from jaxmg.errors import UsageError


@dataclass(frozen=True)
class FeederCheck:
    name: str
    n_opendss_nodes: int
    n_covered: int
    max_magnitude_error_pu: float
    worst_node: str
    max_angle_error_deg: float
    jax_iterations: int
    loads_outside_band: int


def check_folder(folder: Path, *, x64: bool = True) -> tuple[FeederCheck, dict[tuple[str, str], complex]]:
    """Solve the standard case of an imported feeder folder and compare it with the voltages OpenDSS solved."""
    import jax
    import jax.numpy as jnp

    from jaxmg.grid import powerflow as pf
    from jaxmg.grid.case import load_case
    from jaxmg.grid.imported import ImportedFeeder, node_phase
    from jaxmg.grid.imported_network import build_imported_network
    from jaxmg.grid.network_model import unsplit

    case = load_case(folder)
    feeder = case.feeder
    assert isinstance(feeder, ImportedFeeder)
    with jax.enable_x64(x64):
        dtype = jnp.float64 if x64 else jnp.float32
        network = build_imported_network(case, np.float64 if x64 else np.float32)
        inputs = pf.nominal_inputs(network)
        tol = 1e-12 if x64 else pf.default_tolerance(dtype)
        solution = jax.jit(lambda n, i: pf.solve(n, i, tol=tol, max_iter=500))(network, inputs)
        if not bool(solution.converged):
            raise RuntimeError(f"{folder}: the JAX power flow did not converge")
        v = unsplit(pf.node_voltages(network, inputs, solution))
        branch_u = unsplit(solution.branch_voltage)
    index = network.info.node_phase_index
    worst, worst_node, worst_angle, covered = 0.0, "", 0.0, 0
    jax_pu: dict[tuple[str, str], complex] = {}
    reference = {n: u for n, u in feeder.opendss_voltage.items() if not n.split(".")[0].endswith("_emf")}
    for node, volts in reference.items():
        key = node_phase(node)
        if key not in index:
            continue
        covered += 1
        ref = volts / (feeder.node_kv_base_ln[node] * 1000.0)
        ours = complex(v[index[key]])
        jax_pu[key] = ours
        error = abs(abs(ours) - abs(ref))
        if error > worst:
            worst, worst_node = error, node
        if abs(ref) > 1e-6:
            worst_angle = max(worst_angle, abs(float(np.degrees(np.angle(ours / ref)))))
    bands = network.load_bands
    n_loads = len(network.info.injections) - 3 * network.n_gfl
    outside = 0
    if bands is not None:
        x = np.abs(branch_u[:n_loads]) / np.asarray(network.branch_v_nominal[:n_loads])
        outside = int(np.sum((x < np.asarray(bands.v_min[:n_loads])) | (x > np.asarray(bands.v_max[:n_loads]))))
    check = FeederCheck(
        name=feeder.name,
        n_opendss_nodes=len(reference),
        n_covered=covered,
        max_magnitude_error_pu=worst,
        worst_node=worst_node,
        max_angle_error_deg=worst_angle,
        jax_iterations=int(solution.iterations),
        loads_outside_band=outside,
    )
    return check, jax_pu


def check_file(path: Path, *, x64: bool = True) -> tuple[FeederCheck, dict[tuple[str, str], complex]]:
    """Import ``path`` into a temporary folder and check it (:func:`check_folder`)."""
    from jaxmg.grid.opendss import import_feeder

    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch) / path.stem.lower()
        import_feeder(path, folder)
        return check_folder(folder, x64=x64)


def compare_with_hand_built(imported: dict[tuple[str, str], complex], case_name: str) -> tuple[float, str, int]:
    """The largest |V| difference (pu) between the imported feeder's solution and a hand-built case's, over
    the bus-phases both have; returns it, where, and how many bus-phases were compared."""
    import jax

    from jaxmg.grid import powerflow as pf
    from jaxmg.grid.case import load_case
    from jaxmg.grid.network import build_network
    from jaxmg.grid.network_model import unsplit

    case = load_case(case_name)
    network = build_network(case)
    inputs = pf.nominal_inputs(network)
    solution = jax.jit(pf.solve)(network, inputs)
    v = np.abs(unsplit(pf.node_voltages(network, inputs, solution)))
    worst, where, n = 0.0, "", 0
    for (node, phase), k in network.info.node_phase_index.items():
        ours = imported.get((node.lower(), phase))
        if ours is None:
            continue
        n += 1
        if abs(abs(ours) - v[k]) > worst:
            worst, where = abs(abs(ours) - v[k]), f"{node}.{phase}"
    return worst, where, n


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(prog="python -m validate.opendss.imported", description=__doc__)
    parser.add_argument("files", type=Path, nargs="+", help="OpenDSS entry files (e.g. IEEE13Nodeckt.dss)")
    parser.add_argument("--float32", action="store_true", help="build and solve in float32 (default float64)")
    parser.add_argument("--hand-built", metavar="CASE", help="also compare the last file's solution with this case")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without reading a feeder."""
    args = build_parser().parse_args(argv)
    for path in args.files:
        if not path.is_file():
            raise UsageError(f"{path}: no such OpenDSS file")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: _main(parse_args(argv)))


def _main(args: argparse.Namespace) -> int:
    header = f"{'feeder':<16}{'nodes':>7}{'covered':>9}{'max |dV| pu':>13}{'max dθ deg':>12}  {'worst node':<22}"
    print(header + f"{'iter':>5}{'loads off band':>16}")
    solution: dict[tuple[str, str], complex] = {}
    for path in args.files:
        check, solution = check_file(path, x64=not args.float32)
        print(
            f"{check.name:<16}{check.n_opendss_nodes:>7}{check.n_covered:>9}{check.max_magnitude_error_pu:>13.2e}"
            f"{check.max_angle_error_deg:>12.2e}  {check.worst_node:<22}{check.jax_iterations:>5}"
            f"{check.loads_outside_band:>16}"
        )
    if args.hand_built:
        worst, where, n = compare_with_hand_built(solution, args.hand_built)
        print(f"vs hand-built {args.hand_built}: max |dV| {worst:.4f} pu at {where} over {n} bus-phases")
    return 0


if __name__ == "__main__":
    sys.exit(main())
