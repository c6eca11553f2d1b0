"""How the cost of an imported feeder grows with its size, from the IEEE 13-node to the 8,500-node feeder.

    python -m benchmarks.feeder_scaling [--feeders 13,34,37,123,8500] [--batch 64] [--seconds 2]
                                        [--figure scaling.png] [--cases ieee13_2mg,ieee8500_4mg] [--n-envs 16,64]

For each feeder shipped in ``network_data/opendss/``, in one run: the import (OpenDSS compile and solve,
tables written), the network assembly (sparse LU reduction to the injections), the ``jit`` compile of the
power flow, the time per solve at batch 1 and at batch ``--batch`` (``vmap``, float32, cold start from
the no-load voltages, each member at its own load level 0.9-1.1) and warm (from the solution at the
nominal load, as OpenDSS's re-solve starts from its last), the network's memory, one gradient
(``grad`` of a bus voltage with respect to every load, through the implicit fixed point), and the baseline:
OpenDSS's warm solve of the same compiled file (its controls off, so the taps and capacitors are the
ones the JAX model holds, its load multiplier changed before each solve, default tolerance). The ratio
columns are jaxmg's time per solve at the large batch, cold and warm, over OpenDSS's. The alternative the reduction is
measured against is the dense Z-bus of all nodes (``numpy.linalg.inv`` of the whole admittance matrix,
what the hand-built 123-node feeder uses): its time and memory.

A log-log figure of time against nodes, with the fitted exponent of each curve, and the environments'
throughput (env-steps per second) for ``--cases`` at ``--n-envs``. Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.timing import calls_per_second, machine_line, opendss_solves_per_second
from jaxmg import cli

FEEDERS = {
    "13": "13Bus/IEEE13Nodeckt.dss",
    "34": "34Bus/ieee34Mod1.dss",
    "37": "37Bus/ieee37.dss",
    "123": "123Bus/IEEE123Master.dss",
    "8500": "8500-Node/Master.dss",
}
DENSE_LIMIT_NODES = 20000  # above this the dense alternative's inverse would not fit in memory


@dataclass(frozen=True)
class FeederCost:
    feeder: str
    nodes: int
    branches: int
    import_s: float
    assembly_s: float
    compile_s: float
    solve_ms_batch1: float
    solve_ms_batch: float
    iterations: float
    warm_ms_batch: float
    warm_iterations: float
    memory_mb: float
    gradient_ms: float
    opendss_ms: float
    dense_s: float
    dense_mb: float


def _time_per_call(fn, seconds: float) -> float:
    """Seconds per call of ``fn`` (:func:`benchmarks.timing.calls_per_second`)."""
    return 1.0 / calls_per_second(fn, seconds)[0]


def opendss_warm_solve_s(path: Path, seconds: float) -> float:
    """Seconds per warm re-solve of the compiled file: controls off, load multiplier 0.9-1.1 each solve."""
    from jaxmg.grid.opendss import compile_feeder

    return 1.0 / opendss_solves_per_second(compile_feeder(path), 1e-4, seconds, str(path))


def _dense_alternative(case) -> tuple[float, float]:
    """Time (s) and memory (MB) of the dense Z-bus of every node: the inverse of the whole admittance block."""
    import scipy.sparse as sp

    from jaxmg.grid.imported_network import admittance_matrix

    y, free = admittance_matrix(case)
    y_ff = sp.csc_matrix(y)[free][:, free].toarray()
    start = time.perf_counter()
    z = np.linalg.inv(y_ff)
    return time.perf_counter() - start, z.nbytes / 1e6


def feeder_cost(name: str, path: Path, batch: int, seconds: float, dense: bool) -> FeederCost:
    import jax
    import jax.numpy as jnp

    from jaxmg.grid import powerflow as pf
    from jaxmg.grid.case import load_case
    from jaxmg.grid.imported_network import build_imported_network
    from jaxmg.grid.opendss import import_feeder

    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch) / f"ieee{name}"
        start = time.perf_counter()
        import_feeder(path, folder)
        import_s = time.perf_counter() - start
        start = time.perf_counter()
        case = load_case(folder)
        network = build_imported_network(case)
        assembly_s = time.perf_counter() - start
        dense_s, dense_mb = _dense_alternative(case) if dense else (float("nan"), float("nan"))
    base = pf.nominal_inputs(network)
    solve_batch = jax.jit(jax.vmap(lambda net, i: pf.solve(net, i, max_iter=200), in_axes=(None, 0)))
    timings = {}
    iterations = 0.0
    compile_s = 0.0
    for size in (1, batch):
        scales = jnp.asarray(np.random.default_rng(size).uniform(0.9, 1.1, size), jnp.float32)
        inputs = jax.vmap(lambda s: base.replace(load_scale=s))(scales)
        start = time.perf_counter()
        solutions = jax.block_until_ready(solve_batch(network, inputs))
        if size == 1:
            compile_s = time.perf_counter() - start
        if not bool(jnp.all(solutions.converged)):
            raise RuntimeError(f"feeder {name}: a benchmark solve did not converge")
        iterations = float(jnp.mean(solutions.iterations))
        per_call = _time_per_call(lambda inputs=inputs: jax.block_until_ready(solve_batch(network, inputs)), seconds)
        timings[size] = per_call / size
    # Warm: every member starts from the solution at the nominal load, as OpenDSS's re-solve starts from its last.
    nominal = jax.jit(lambda net, i: pf.solve(net, i, max_iter=200))(network, base).branch_voltage
    warm_batch = jax.jit(jax.vmap(lambda net, i, u0: pf.solve(net, i, u0, max_iter=200), in_axes=(None, 0, None)))
    scales = jnp.asarray(np.random.default_rng(batch).uniform(0.9, 1.1, batch), jnp.float32)
    inputs = jax.vmap(lambda s: base.replace(load_scale=s))(scales)
    warm = jax.block_until_ready(warm_batch(network, inputs, nominal))
    if not bool(jnp.all(warm.converged)):
        raise RuntimeError(f"feeder {name}: a warm benchmark solve did not converge")
    warm_s = _time_per_call(lambda: jax.block_until_ready(warm_batch(network, inputs, nominal)), seconds) / batch

    def voltage(load_s):
        net = network.replace(load_s_nominal=load_s)
        solution = pf.solve(net, base, max_iter=200)
        v = pf.node_voltages(net, base, solution)
        return jnp.hypot(v[0, -1], v[1, -1])

    gradient = jax.jit(jax.grad(voltage))
    jax.block_until_ready(gradient(network.load_s_nominal))
    gradient_s = _time_per_call(lambda: jax.block_until_ready(gradient(network.load_s_nominal)), seconds)
    memory = sum(x.nbytes for x in jax.tree_util.tree_leaves(network)) / 1e6
    return FeederCost(
        feeder=name,
        nodes=sum(not bus.endswith("_emf") for bus, _ in network.info.node_phases),  # OpenDSS's nodes
        branches=network.n_branches,
        import_s=import_s,
        assembly_s=assembly_s,
        compile_s=compile_s,
        solve_ms_batch1=timings[1] * 1e3,
        solve_ms_batch=timings[batch] * 1e3,
        iterations=iterations,
        warm_ms_batch=warm_s * 1e3,
        warm_iterations=float(jnp.mean(warm.iterations)),
        memory_mb=memory,
        gradient_ms=gradient_s * 1e3,
        opendss_ms=opendss_warm_solve_s(path, seconds) * 1e3,
        dense_s=dense_s,
        dense_mb=dense_mb,
    )


def fitted_exponent(nodes: Sequence[int], values: Sequence[float]) -> float:
    """The slope of ``log(values)`` against ``log(nodes)`` (least squares)."""
    return float(np.polyfit(np.log(np.asarray(nodes, float)), np.log(np.asarray(values, float)), 1)[0])


def plot(costs: list[FeederCost], batch: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxmg import outputs

    nodes = [c.nodes for c in costs]
    curves = {
        "jaxmg solve, batch 1": [c.solve_ms_batch1 for c in costs],
        f"jaxmg solve, batch {batch} (per solve)": [c.solve_ms_batch for c in costs],
        f"jaxmg warm solve, batch {batch} (per solve)": [c.warm_ms_batch for c in costs],
        "jaxmg gradient (all loads)": [c.gradient_ms for c in costs],
        "OpenDSS warm solve": [c.opendss_ms for c in costs],
        "network assembly (sparse LU)": [c.assembly_s * 1e3 for c in costs],
    }
    fig, ax = plt.subplots(figsize=(7.5, 5))
    for label, values in curves.items():
        exponent = f" (exponent {fitted_exponent(nodes, values):.2f})" if len(nodes) > 1 else ""
        ax.loglog(nodes, values, marker="o", label=label + exponent)
    ax.set_xlabel("nodes (OpenDSS node-phases)")
    ax.set_ylabel("time (ms)")
    ax.set_title("Cost of an imported feeder against its size (IEEE 13 to 8,500 nodes)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    outputs.save_figure(fig, path)
    plt.close(fig)


def env_throughput(case_name: str, sizes: Sequence[int], steps: int = 10) -> dict[int, float]:
    """Env-steps per second of ``n`` vectorised environments of ``case_name`` (random actions), per ``n``."""
    from benchmarks.env_throughput import measure
    from jaxmg.env.environment import make

    env, params = make(case_name)
    return {n: measure(env, params, n, steps, seed=0)["steps_per_s"] for n in sizes}


def _sizes(text: str) -> tuple[int, ...]:
    """An argparse type: comma-separated positive integers."""
    return tuple(cli.positive_int(part.strip()) for part in text.split(","))


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(prog="python -m benchmarks.feeder_scaling", description=__doc__)
    parser.add_argument("--feeders", type=cli.name_list(tuple(FEEDERS), "feeder"), default=tuple(FEEDERS))
    parser.add_argument("--batch", type=cli.positive_int, default=64, help="the large batch (default 64)")
    parser.add_argument("--seconds", type=cli.positive_float, default=2.0, help="timing window per measurement")
    parser.add_argument("--figure", type=Path, help="write the log-log figure (PNG) here")
    parser.add_argument("--cases", type=cli.name_list(None, "case"), default=(), help="cases to time env-steps on")
    parser.add_argument("--n-envs", type=_sizes, default=(16, 64), help="env batch sizes, comma-separated")
    parser.add_argument("--no-dense", action="store_true", help="skip the dense Z-bus alternative")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without writing anything."""
    args = build_parser().parse_args(argv)
    if args.figure is not None:
        cli.check_output_file(args.figure, "--figure")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: benchmark(parse_args(argv)))


def benchmark(args: argparse.Namespace) -> int:
    from jaxmg.grid.case import network_data_root

    print(machine_line())
    root = network_data_root() / "opendss"
    costs = [
        feeder_cost(name, root / FEEDERS[name], args.batch, args.seconds, not args.no_dense) for name in args.feeders
    ]
    print(
        f"{'feeder':<7}{'nodes':>6}{'inj':>6}{'import s':>9}{'build s':>8}{'jit s':>7}{'ms b1':>8}"
        f"{f'ms b{args.batch}':>9}{'iter':>6}{'warm ms':>9}{'iter':>6}{'MB':>7}{'grad ms':>9}{'OpenDSS ms':>11}"
        f"{'ratio':>7}{'warm ratio':>11}"
        f"{'dense s':>9}{'dense MB':>9}"
    )
    for c in costs:
        print(
            f"{c.feeder:<7}{c.nodes:>6}{c.branches:>6}{c.import_s:>9.2f}{c.assembly_s:>8.2f}{c.compile_s:>7.2f}"
            f"{c.solve_ms_batch1:>8.3f}{c.solve_ms_batch:>9.3f}{c.iterations:>6.1f}{c.warm_ms_batch:>9.3f}"
            f"{c.warm_iterations:>6.1f}{c.memory_mb:>7.1f}{c.gradient_ms:>9.2f}{c.opendss_ms:>11.3f}"
            f"{c.solve_ms_batch / c.opendss_ms:>7.2f}{c.warm_ms_batch / c.opendss_ms:>11.2f}"
            f"{c.dense_s:>9.2f}{c.dense_mb:>9.1f}"
        )
    if len(costs) > 1:
        nodes = [c.nodes for c in costs]
        for label, values in (
            ("solve, batch 1", [c.solve_ms_batch1 for c in costs]),
            (f"solve, batch {args.batch}", [c.solve_ms_batch for c in costs]),
            (f"warm solve, batch {args.batch}", [c.warm_ms_batch for c in costs]),
            ("gradient", [c.gradient_ms for c in costs]),
            ("OpenDSS warm solve", [c.opendss_ms for c in costs]),
            ("assembly", [c.assembly_s for c in costs]),
        ):
            print(f"fitted exponent (time ~ nodes^k), {label}: k = {fitted_exponent(nodes, values):.2f}")
    if args.figure is not None:
        plot(costs, args.batch, args.figure)
        print(f"figure: {args.figure}")
    for case in args.cases:
        for size, rate in env_throughput(case, args.n_envs).items():
            print(f"env-steps/s, {case}, {size} envs: {rate:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
