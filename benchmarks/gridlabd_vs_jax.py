"""Simulated seconds per wall second: one GridLAB-D episode against the JAX environment, same case, same run.

GridLAB-D runs one no-control attack episode of the training pool (``--seconds`` of episode after the replay's
1 s warm-up, 1 ms time-accurate deltamode steps, in its own process as in a replay); the warm-up is timed
apart. JAX rolls the environment at n-envs 1 and ``--n-envs`` (random actions, the training pool, 20 ms
integration steps), its simulated seconds summed over the batch. GridLAB-D is the baseline of the ratios.

    python -m benchmarks.gridlabd_vs_jax [--seconds 4] [--n-envs 256]

Keep the machine otherwise idle: GridLAB-D uses one core, JAX all of them.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from benchmarks.env_throughput import measure
from jaxmg import cli
from jaxmg.env.attacks import AttackScenario
from jaxmg.env.environment import MicrogridEnv, make
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE
from validate.cosim.orchestrator import run_case
from validate.cosim.protocol import CaseSpec
from validate.gridlabd.pipeline import WARMUP_S

INTERVAL_S = 0.1


def gridlabd_episode(env: MicrogridEnv, attack: AttackScenario, seconds: float) -> dict[str, float]:
    """Wall time of one no-control GridLAB-D episode of ``attack``: total, and the episode without load and
    warm-up."""
    steps = round(seconds / env.config.control_interval_s)
    spec = CaseSpec(
        case=env.config.case_name,
        **CaseSpec.attack_fields(attack),
        episode_steps=steps,
        control_interval_s=env.config.control_interval_s,
        jax_step_s=env.config.integration_step_s,
        warmup_s=WARMUP_S,
        trace_every_steps=10,
        agent_inverters=[list(a) for a in env.agent_inverters],
    )
    marks: list[float] = []
    with tempfile.TemporaryDirectory() as folder:
        started = time.perf_counter()
        result = run_case(
            spec, Path(folder) / "episode.npz", timeout_s=3600, on_progress=lambda _: marks.append(time.perf_counter())
        )
        total = time.perf_counter() - started
    episode_s = marks[-1] - marks[0]  # from the end of the first interval to the end of the last
    return {
        "seconds": steps * env.config.control_interval_s,
        "wall_total_s": total,
        "gld_process_s": float(result["wall_s"]),
        "sim_s_per_wall_s": (steps - 1) * env.config.control_interval_s / episode_s,
    }


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=cli.positive_float, default=4.0, help="episode seconds on GridLAB-D")
    parser.add_argument("--n-envs", type=cli.positive_int, default=256, help="the JAX batch (default 256)")
    parser.add_argument(
        "--steps", type=cli.positive_int, default=200, help="JAX env-steps per environment per measurement"
    )
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE)
    parser.add_argument("--seed", type=cli.non_negative_int, default=0)
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: benchmark(parse_args(argv)))


def benchmark(args: argparse.Namespace) -> int:
    env, params = make(args.case)
    gld = gridlabd_episode(env, params.scenarios.take(0), args.seconds)
    interval = env.config.control_interval_s
    rows = [("GridLAB-D, 1 episode (1 ms steps)", gld["sim_s_per_wall_s"])]
    for n in sorted({1, args.n_envs}):
        r = measure(env, params, n, args.steps, args.seed)
        rows.append((f"JAX env, n-envs {n} (20 ms steps)", r["steps_per_s"] * interval))
    print(
        f"case {args.case}: GridLAB-D episode of {gld['seconds']:g} s took {gld['wall_total_s']:.0f} s of wall time "
        f"(process {gld['gld_process_s']:.0f} s, including the model load and the {WARMUP_S:g} s warm-up)"
    )
    print(f"{'engine':<40} {'sim s / wall s':>15} {'vs GridLAB-D':>13}")
    for name, rate in rows:
        print(f"{name:<40} {rate:>15,.3f} {rate / rows[0][1]:>12,.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
