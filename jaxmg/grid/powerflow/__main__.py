"""Solve a case's power flow and print every node-phase voltage with a power summary.

python -m jaxmg.grid.powerflow --case ieee123 [--format csv|table] [--x64]
python -m jaxmg.grid.powerflow --case ieee123_3mg
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, TextIO

import numpy as np

from jaxmg import cli

if TYPE_CHECKING:  # the modules that import JAX load after --x64 is applied
    import jax.numpy as jnp

    from jaxmg.grid.case import Case
    from jaxmg.grid.network_model import Network
    from jaxmg.grid.powerflow import PowerFlowInputs, PowerFlowSolution
    from jaxmg.grid.steady_state import IslandedSteadyState


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(
        prog="python -m jaxmg.grid.powerflow",
        description=(
            "Three-phase unbalanced power flow of a network_data case. Prints one row per node-phase "
            "(node, phase, |V| in per unit of the node's line-to-neutral base, angle in degrees), then a "
            "summary: total load, capacitors, sources, losses, iterations. For an islanded case "
            "(ieee123_3mg) it first solves the droop steady state of the grid-forming inverters and "
            "reports each inverter's output. The summary goes to stderr with --format csv, so that stdout "
            "stays a clean CSV."
        ),
    )
    parser.add_argument("--case", default="ieee123", help="case folder under network_data/ (ieee123, ieee123_3mg)")
    parser.add_argument("--format", choices=("csv", "table"), default="table", help="node-phase output format")
    parser.add_argument("--x64", action="store_true", help="solve in float64 (default float32)")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: solve(parse_args(argv)))


def solve(args: argparse.Namespace) -> int:
    """Solve the case's power flow and print its node-phase voltages, its summary and, for an islanded case,
    each inverter's output; 1 when the power flow does not converge."""
    import jax

    jax.config.update("jax_enable_x64", args.x64)
    import jax.numpy as jnp

    from jaxmg.grid import powerflow as pf
    from jaxmg.grid.case import load_case
    from jaxmg.grid.network import build_network
    from jaxmg.grid.steady_state import solve_islanded

    case = load_case(args.case)
    network = build_network(case)
    dtype = jnp.float64 if args.x64 else jnp.float32
    network = network.astype(dtype)
    steady = None
    if case.islanded:
        steady = solve_islanded(case, network)
        inputs = jax.tree_util.tree_map(lambda x: x.astype(dtype), steady.inputs)
    else:
        inputs = pf.nominal_inputs(network)

    solve = jax.jit(pf.solve)
    solution = solve(network, inputs)
    jax.block_until_ready(solution)
    start = time.perf_counter()
    solution = jax.block_until_ready(solve(network, inputs))
    elapsed = time.perf_counter() - start
    if not bool(solution.converged):
        print(
            f"error: power flow did not converge (residual {float(solution.residual):.3g} pu "
            f"after {int(solution.iterations)} iterations)",
            file=sys.stderr,
        )
        return 1
    report = sys.stderr if args.format == "csv" else sys.stdout
    v = _print_voltages(args.format, network, inputs, solution)
    if case.imported:  # the summary adds up the hand-built feeder's load and capacitor tables
        print(
            f"{len(v)} node-phases solved in {int(solution.iterations)} iterations ({elapsed * 1e3:.2f} ms)",
            file=report,
        )
    else:
        _print_summary(report, case, network, inputs, solution, v, f"{jnp.dtype(dtype)}", elapsed)
    if steady is not None:
        _print_inverters(report, case, network, inputs, solution, v, steady, dtype)
    return 0


def _print_voltages(
    output_format: str, network: Network, inputs: PowerFlowInputs, solution: PowerFlowSolution
) -> np.ndarray:
    """Print one row per node-phase (|V| and angle) to stdout as ``output_format``; the complex node voltages."""
    from jaxmg.grid import powerflow as pf
    from jaxmg.grid.network_model import unsplit

    v = unsplit(pf.node_voltages(network, inputs, solution))
    info = network.info
    out = sys.stdout
    if output_format == "csv":
        print("node,phase,v_mag_pu,v_angle_deg", file=out)
        for (node, phase), value in zip(info.node_phases, v, strict=True):
            print(f"{node},{phase},{abs(value):.7f},{np.degrees(np.angle(value)):.4f}", file=out)
    else:
        print(f"{'node':>6} {'phase':>5} {'|V| pu':>10} {'angle deg':>10}", file=out)
        for (node, phase), value in zip(info.node_phases, v, strict=True):
            print(f"{node:>6} {phase:>5} {abs(value):10.5f} {np.degrees(np.angle(value)):10.3f}", file=out)
    return v


def _print_summary(
    report: TextIO,
    case: Case,
    network: Network,
    inputs: PowerFlowInputs,
    solution: PowerFlowSolution,
    v: np.ndarray,
    dtype_name: str,
    elapsed: float,
) -> None:
    """Print the solve (size, iterations, time), the voltage range and the power balance to ``report``."""
    from jaxmg.grid import powerflow as pf
    from jaxmg.grid.network_model import unsplit
    from jaxmg.grid.powerflow.summary import summarize

    info = network.info
    gfl_kva = complex(np.sum(unsplit(inputs.gfl_power))) * case.base.kva
    summary = summarize(case, info, v, unsplit(pf.source_currents(network, inputs, solution)), gfl_kva)
    magnitudes = np.abs(v)
    print(f"\ncase {case.name}: {case.description}", file=report)
    print(
        f"  {len(info.node_phases)} node-phases, {network.n_branches} non-linear branches, "
        f"{dtype_name}; {int(solution.iterations)} iterations, residual {float(solution.residual):.2e} pu, "
        f"{elapsed * 1e3:.2f} ms",
        file=report,
    )
    print(f"  |V| {magnitudes.min():.4f} .. {magnitudes.max():.4f} pu", file=report)
    if info.deenergized_nodes:
        print(f"  de-energized (no path to a source, no load): {', '.join(info.deenergized_nodes)}", file=report)
    print(
        f"  load        {summary.load_kva.real:9.1f} kW {summary.load_kva.imag:9.1f} kvar (scale {case.load_scale:g})",
        file=report,
    )
    print(f"  capacitors  {'':9} {'':2} {summary.capacitor_kvar:9.1f} kvar", file=report)
    source_label = "GFM total" if case.islanded else "source"
    print(
        f"  {source_label:<11} {summary.source_kva.real:9.1f} kW {summary.source_kva.imag:9.1f} kvar",
        file=report,
    )
    if case.gfls:
        print(f"  GFL total   {summary.gfl_kva.real:9.1f} kW {summary.gfl_kva.imag:9.1f} kvar", file=report)
    print(f"  losses      {summary.losses_kva.real:9.1f} kW {summary.losses_kva.imag:9.1f} kvar", file=report)


def _print_inverters(
    report: TextIO,
    case: Case,
    network: Network,
    inputs: PowerFlowInputs,
    solution: PowerFlowSolution,
    v: np.ndarray,
    steady: IslandedSteadyState,
    dtype: jnp.dtype,
) -> None:
    """Print the droop steady state and each inverter's output and terminal voltage to ``report``."""
    from jaxmg.grid.devices import grid_forming_params
    from jaxmg.grid.steady_state import gfm_terminal_quantities, gfm_terminal_rows

    info = network.info
    rating = grid_forming_params(case, dtype).rating_pu
    rows = gfm_terminal_rows(case, network)
    p, q, vm = (np.asarray(x) for x in gfm_terminal_quantities(network, rating, rows, inputs, solution))
    print(
        f"  droop steady state: {steady.newton_iterations} Newton steps, mismatch {steady.mismatch:.1e}, "
        f"frequency {steady.frequency_pu * case.base.frequency_hz:.4f} Hz",
        file=report,
    )
    print(
        f"  {'inv':>4} {'kind':>4} {'MG':>3} {'node':>5} {'P kW':>8} {'Q kvar':>8} {'S/rating':>8} {'|V| pu':>7}",
        file=report,
    )
    for k, inv in enumerate(case.gfms):
        s_kva = complex(p[k], q[k]) * inv.rating_kva
        print(
            f"  {inv.number:>4} {'GFM':>4} {inv.microgrid:>3} {inv.node:>5} {s_kva.real:8.1f} {s_kva.imag:8.1f} "
            f"{abs(s_kva) / inv.rating_kva:8.3f} {vm[k]:7.4f}",
            file=report,
        )
    for inv in case.gfls:
        s_kva = complex(inv.p_set_kw, inv.q_set_kvar)
        vt = np.mean([abs(v[info.index(inv.node, ph)]) for ph in "ABC"])
        print(
            f"  {inv.number:>4} {'GFL':>4} {inv.microgrid:>3} {inv.node:>5} {s_kva.real:8.1f} {s_kva.imag:8.1f} "
            f"{abs(s_kva) / inv.rating_kva:8.3f} {vt:7.4f}",
            file=report,
        )


if __name__ == "__main__":
    sys.exit(main())
