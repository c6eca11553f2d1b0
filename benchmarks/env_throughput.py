"""Environment throughput: env-steps per second of ``jaxmg.env.environment`` (one env-step = one control interval).

Each measurement rolls ``--steps`` env-steps of ``n`` vectorized environments (random actions, automatic
reset, the training attack pool) inside one jitted ``lax.scan``, after a warm-up call that compiles it.
The baseline, measured in the same run, is one environment (n = 1); the ratio is the batch speed-up.

    python -m benchmarks.env_throughput --n-envs 256
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp

from jaxmg import cli
from jaxmg.env.environment import EnvParams, MicrogridEnv, make
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE


def rollout_fn(env: MicrogridEnv, params: EnvParams, n_envs: int, steps: int):
    def rollout(key):
        key, reset_key = jax.random.split(key)
        _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(reset_key, n_envs), params)

        def body(carry, key):
            state, total = carry
            action_key, step_key = jax.random.split(key)
            action = jax.random.uniform(action_key, (n_envs, env.n_agents), minval=-1.0, maxval=1.0)
            _, state, reward, _, _, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
                jax.random.split(step_key, n_envs), state, action, params
            )
            return (state, total + jnp.sum(reward)), info["converged"]

        (_, total), converged = jax.lax.scan(body, (state, 0.0), jax.random.split(key, steps))
        return total, jnp.all(converged)

    return jax.jit(rollout)


def measure(env: MicrogridEnv, params: EnvParams, n_envs: int, steps: int, seed: int) -> dict[str, float]:
    rollout = rollout_fn(env, params, n_envs, steps)
    start = time.perf_counter()
    jax.block_until_ready(rollout(jax.random.key(seed)))
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    _, converged = jax.block_until_ready(rollout(jax.random.key(seed + 1)))
    elapsed = time.perf_counter() - start
    if not bool(converged):
        raise RuntimeError(f"a network solve failed during the n_envs={n_envs} rollout")
    return {"n_envs": n_envs, "compile_s": compile_s, "steps_per_s": n_envs * steps / elapsed, "seconds": elapsed}


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--n-envs", type=cli.positive_int, default=256, help="largest batch of environments")
    parser.add_argument("--steps", type=cli.positive_int, default=200, help="env-steps per environment per measurement")
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE)
    parser.add_argument("--seed", type=cli.non_negative_int, default=0)
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: benchmark(parse_args(argv)))


def benchmark(args: argparse.Namespace) -> int:
    env, params = make(args.case)
    config = env.config
    print(
        f"case {args.case}: control interval {config.control_interval_s} s = {config.steps_per_interval} "
        f"integration steps of {config.integration_step_s} s; {jax.device_count()} {jax.default_backend()} device(s)"
    )
    sizes = sorted({1, min(16, args.n_envs), args.n_envs})
    results = [measure(env, params, n, args.steps, args.seed) for n in sizes]
    baseline = results[0]["steps_per_s"]
    print(f"{'n_envs':>7} {'compile s':>10} {'env-steps/s':>12} {'vs n_envs=1':>12}")
    for r in results:
        print(
            f"{r['n_envs']:>7} {r['compile_s']:>10.1f} {r['steps_per_s']:>12,.0f} {r['steps_per_s'] / baseline:>11.1f}x"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
