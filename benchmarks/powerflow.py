"""Power-flow throughput: JAX (float32, batch 1 and 256) against OpenDSS on the same case, in one run.

    python -m benchmarks.powerflow [--case ieee123] [--batch 256] [--seconds 3]

A *solve* is one converged power flow of the whole feeder from its no-load voltages (cold start), each
batch member at its own load level (uniform 0.9-1.1 of the case). OpenDSS (dss-python, one core) solves the
exported model of the same case, changing its load multiplier before every solve, at its default
tolerance (1e-4) and at 1e-6 (closer to the JAX float32 tolerance of 2e-6). Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

from benchmarks.timing import calls_per_second, machine_line, opendss_solves_per_second
from jaxmg import cli
from jaxmg.errors import UsageError


def jax_rates(case_name: str, batches: list[int], seconds: float) -> dict[int, tuple[float, float]]:
    import jax
    import jax.numpy as jnp

    from jaxmg.grid import powerflow as pf
    from jaxmg.grid.case import load_case
    from jaxmg.grid.network import build_network
    from jaxmg.grid.steady_state import operating_inputs

    case = load_case(case_name)
    network = build_network(case)
    base = operating_inputs(case, network)
    solve_batch = jax.jit(jax.vmap(pf.solve, in_axes=(None, 0)))
    rates = {}
    for batch in batches:
        scales = jnp.asarray(np.random.default_rng(0).uniform(0.9, 1.1, batch), jnp.float32)
        inputs = jax.vmap(lambda s: base.replace(load_scale=s))(scales)
        solutions = jax.block_until_ready(solve_batch(network, inputs))
        assert bool(jnp.all(solutions.converged)), "benchmark batch did not converge"
        calls_per_s, _ = calls_per_second(
            lambda inputs=inputs: jax.block_until_ready(solve_batch(network, inputs)), seconds
        )
        rates[batch] = (calls_per_s * batch, float(jnp.mean(solutions.iterations)))
    return rates


def opendss_rate(case_name: str, tolerance: float, seconds: float) -> float:
    from jaxmg.grid.case import load_case
    from validate.opendss.crosscheck import compile_opendss
    from validate.opendss.export import export_dss

    case = load_case(case_name)
    if case.islanded:
        raise UsageError(
            f"--case {case_name}: the OpenDSS benchmark runs on a grid-connected case (islanded EMFs come from JAX)"
        )
    return opendss_solves_per_second(compile_opendss(export_dss(case)), tolerance, seconds, f"case {case_name}")


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(
        prog="python -m benchmarks.powerflow",
        description="Batched JAX power-flow solves per second vs OpenDSS solves per second, same case, same run.",
    )
    parser.add_argument("--case", default="ieee123", help="grid-connected case to time (default ieee123)")
    parser.add_argument("--batch", type=cli.positive_int, default=256, help="large batch size (default 256)")
    parser.add_argument("--seconds", type=cli.positive_float, default=3.0, help="timing window per measurement")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: benchmark(parse_args(argv)))


def benchmark(args: argparse.Namespace) -> int:

    print(machine_line())
    dss_default = opendss_rate(args.case, 1e-4, args.seconds)
    dss_tight = opendss_rate(args.case, 1e-6, args.seconds)
    rates = jax_rates(args.case, [1, args.batch], args.seconds)
    print(f"case {args.case}")
    print(f"{'engine':<40} {'solves/s':>12} {'vs OpenDSS 1e-4':>16} {'mean iters':>11}")
    print(f"{'OpenDSS (dss-python), tol 1e-4':<40} {dss_default:12.0f} {1.0:16.2f} {'':>11}")
    print(f"{'OpenDSS (dss-python), tol 1e-6':<40} {dss_tight:12.0f} {dss_tight / dss_default:16.2f} {'':>11}")
    for batch, (rate, iterations) in rates.items():
        label = f"JAX float32, batch {batch}, tol 2e-6"
        print(f"{label:<40} {rate:12.0f} {rate / dss_default:16.2f} {iterations:11.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
