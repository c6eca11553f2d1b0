"""Cross-check the JAX power flow against OpenDSS (dss-python), node-phase by node-phase.

    python -m validate.opendss --case ieee123 [--x64] [--worst 10] [--dss-out model.dss]

The case is exported from ``network_data/`` as a DSS model (:mod:`validate.opendss.export`), solved by
OpenDSS, and every node-phase voltage is compared with the JAX solution. For an islanded case the GFM
EMFs come from the JAX droop steady state and OpenDSS solves the network with them held fixed.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jaxmg import cli, outputs
from jaxmg.errors import UsageError
from jaxmg.grid.case import Case, load_case
from jaxmg.grid.tables import PHASES
from validate.opendss.export import export_dss


@dataclass(frozen=True)
class Comparison:
    case: str
    dtype: str
    node_phases: tuple[tuple[str, str], ...]
    v_jax: np.ndarray  # complex per unit
    v_dss: np.ndarray
    dss_iterations: int
    jax_iterations: int

    @property
    def magnitude_error(self) -> np.ndarray:
        return np.abs(np.abs(self.v_jax) - np.abs(self.v_dss))

    @property
    def phasor_error(self) -> np.ndarray:
        return np.abs(self.v_jax - self.v_dss)

    def summary(self) -> dict[str, float]:
        angle = np.rad2deg(np.abs(np.angle(self.v_jax / self.v_dss)))
        return {
            "node_phases": len(self.node_phases),
            "max_abs_dv_pu": float(self.magnitude_error.max()),
            "mean_abs_dv_pu": float(self.magnitude_error.mean()),
            "max_phasor_error_pu": float(self.phasor_error.max()),
            "max_angle_error_deg": float(angle.max()),
        }


def compile_opendss(commands: str):
    """Load DSS ``commands`` (an exported model, no ``Solve``) into OpenDSS; returns the active circuit."""
    from dss import DSS  # imported here: only the OpenDSS checks need the engine

    DSS.AllowForms = False
    for line in commands.splitlines():
        DSS.Text.Command = line
    return DSS.ActiveCircuit


def solve_opendss(commands: str, base_kv: dict[str, float]) -> tuple[dict[tuple[str, str], complex], int]:
    """Solve DSS ``commands`` (ending before ``Solve``); node-phase -> complex voltage in per unit."""
    circuit = compile_opendss(commands)
    circuit.Solution.Solve()
    if not circuit.Solution.Converged:
        raise RuntimeError("OpenDSS did not converge")
    names = circuit.AllNodeNames
    volts = np.asarray(circuit.AllBusVolts).reshape(-1, 2)
    voltages = {}
    for name, (re, im) in zip(names, volts, strict=True):
        bus, node = name.rsplit(".", 1)
        if int(node) not in (1, 2, 3):
            continue
        v_base = base_kv[bus] * 1000.0 / math.sqrt(3.0)
        voltages[(bus, PHASES[int(node) - 1])] = complex(re, im) / v_base
    return voltages, int(circuit.Solution.Iterations)


def compare(case: Case, *, x64: bool) -> Comparison:
    """Solve ``case`` in JAX and in OpenDSS and line up every node-phase voltage."""
    import jax

    with jax.enable_x64(x64):
        return _compare(case, x64=x64)


def _compare(case: Case, *, x64: bool) -> Comparison:
    import jax
    import jax.numpy as jnp

    from jaxmg.grid import powerflow as pf
    from jaxmg.grid.network import build_network
    from jaxmg.grid.network_model import unsplit
    from jaxmg.grid.steady_state import operating_inputs

    network = build_network(case).astype(jnp.float64 if x64 else jnp.float32)
    inputs = operating_inputs(case, network)
    emf = unsplit(inputs.source)[0::3] if case.islanded else None  # phase A of each GFM
    commands = export_dss(case, gfm_emf=emf)
    solution = jax.jit(pf.solve)(network, inputs)
    v = pf.node_voltages(network, inputs, solution)
    if not bool(solution.converged):
        raise RuntimeError(f"JAX power flow did not converge (residual {float(solution.residual):.3g})")
    v = unsplit(v)
    info = network.info
    dss_voltages, dss_iterations = solve_opendss(commands, {k.lower(): b for k, b in info.base_kv.items()})
    missing = [np_ for np_ in info.node_phases if (np_[0].lower(), np_[1]) not in dss_voltages]
    if missing:
        raise RuntimeError(f"node-phases missing from the OpenDSS solution: {missing[:10]}")
    v_dss = np.array([dss_voltages[(n.lower(), p)] for n, p in info.node_phases])
    return Comparison(
        case=case.name,
        dtype=str(network.branch_from_branch.dtype),
        node_phases=info.node_phases,
        v_jax=v,
        v_dss=v_dss,
        dss_iterations=dss_iterations,
        jax_iterations=int(solution.iterations),
    )


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(
        prog="python -m validate.opendss",
        description="Export a network_data case to OpenDSS, solve it with dss-python, and compare every "
        "node-phase voltage with the JAX power flow.",
    )
    parser.add_argument("--case", default="ieee123", help="case folder under network_data/ (default: ieee123)")
    parser.add_argument("--x64", action="store_true", help="solve the JAX side in float64 (default float32)")
    parser.add_argument("--worst", type=cli.non_negative_int, default=5, help="list the N node-phases that differ most")
    parser.add_argument("--dss-out", type=Path, help="also write the exported DSS model to this file")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without writing anything."""
    args = build_parser().parse_args(argv)
    if args.dss_out is not None:
        cli.check_output_file(args.dss_out, "--dss-out")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: crosscheck(parse_args(argv)))


def crosscheck(args: argparse.Namespace) -> int:
    case = load_case(args.case)
    if args.dss_out:
        if case.islanded:
            raise UsageError(
                f"--dss-out {args.dss_out}: for grid-connected cases (an islanded export needs solved EMFs)"
            )
        cli.writable_output_file(args.dss_out, "--dss-out")
        outputs.write_text(args.dss_out, export_dss(case))
    result = compare(case, x64=args.x64)
    s = result.summary()
    print(
        f"case {result.case}, JAX {result.dtype} ({result.jax_iterations} iterations) vs OpenDSS "
        f"({result.dss_iterations} iterations), {s['node_phases']} node-phases"
    )
    print(f"max |dV|  {s['max_abs_dv_pu']:.3e} pu")
    print(f"mean |dV| {s['mean_abs_dv_pu']:.3e} pu")
    print(f"max phasor error {s['max_phasor_error_pu']:.3e} pu, max angle error {s['max_angle_error_deg']:.3e} deg")
    order = np.argsort(-result.magnitude_error)[: args.worst]
    for k in order:
        node, phase = result.node_phases[k]
        print(
            f"  {node:>5} {phase}  jax {abs(result.v_jax[k]):.7f}  opendss {abs(result.v_dss[k]):.7f}  "
            f"|dV| {result.magnitude_error[k]:.2e}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
