"""Training throughput: env-steps/s and gradient steps/s of the jitted FedSAC loop, beside stable-baselines3
SAC trained on the Gymnasium wrapper of the same environment, for the same number of env-steps, same run.

    python -m benchmarks.train_throughput [--steps 8192] [--n-envs 256]

The JAX figure is measured after compilation (its compile time is printed apart); stable-baselines3 runs
its own loop (one gradient step per env-step, batch 256, 2x64 networks, the paper's learning rate) on the
centralized Gymnasium view. stable-baselines3 and torch are optional (the extra ``bench``:
``pip install 'jaxmg-microgrids[bench]'``); without them the benchmark says so before it starts and measures
the rest.

Seeds in one program (``jaxmg.rl.seeds``): the same per-seed FedSAC configuration with 1, 4 and 16 seeds
vmapped (``--seed-counts``), aggregate env-steps/s and gradient steps/s over all seeds, each printed as a
ratio to the 1-seed figure measured in the same run. Compile time (ahead-of-time lowering + XLA) is measured
apart from the steady state (the second call of the compiled program).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import jax

from jaxmg import cli
from jaxmg.env.environment import make
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE
from jaxmg.rl.seeds import SeedTrainer, seed_keys
from jaxmg.rl.trainer import MODES, TrainConfig, Trainer


def throughput_config(n_envs: int, iterations: int, updates_per_iteration: int) -> TrainConfig:
    """FedSAC learning from the first iteration, long enough for two measured calls of ``iterations``."""
    return TrainConfig(
        **MODES["fed"],
        n_envs=n_envs,
        total_env_steps=n_envs * iterations * 2,
        updates_per_iteration=updates_per_iteration,
        random_env_steps=0,
    )


def jax_throughput(env, params, n_envs: int, steps: int, updates_per_iteration: int, seed: int) -> dict[str, float]:
    iterations = max(1, steps // n_envs)
    config = throughput_config(n_envs, iterations, updates_per_iteration)
    trainer = Trainer(env, config)
    run = jax.jit(trainer.run, static_argnums=2, donate_argnums=0)
    state = trainer.init(jax.random.key(seed), params)
    start = time.perf_counter()
    state, _ = jax.block_until_ready(run(state, params, iterations))
    compile_and_first = time.perf_counter() - start
    start = time.perf_counter()
    state, _ = jax.block_until_ready(run(state, params, iterations))
    elapsed = time.perf_counter() - start
    return {
        "env_steps_per_s": n_envs * iterations / elapsed,
        "updates_per_s": updates_per_iteration * iterations / elapsed,
        "agent_updates_per_s": updates_per_iteration * iterations * trainer.n_learners / elapsed,
        "first_call_s": compile_and_first,
        "env_steps": n_envs * iterations,
    }


def seeds_throughput(
    env, params, n_seeds: int, n_envs: int, steps: int, updates_per_iteration: int, seed: int
) -> dict[str, float]:
    """Aggregate throughput of ``n_seeds`` vmapped seeds of the same per-seed config (``steps`` per seed)."""
    iterations = max(1, steps // n_envs)
    trainer = Trainer(env, throughput_config(n_envs, iterations, updates_per_iteration))
    runner = SeedTrainer(trainer, params)
    state = jax.block_until_ready(runner.init(seed_keys(range(seed, seed + n_seeds))))
    runner.compiled(state, iterations)
    state, _ = jax.block_until_ready(runner.run(state, iterations))  # first call: allocation, warm caches
    start = time.perf_counter()
    state, _ = jax.block_until_ready(runner.run(state, iterations))
    elapsed = time.perf_counter() - start
    return {
        "env_steps_per_s": n_seeds * n_envs * iterations / elapsed,
        "updates_per_s": n_seeds * updates_per_iteration * iterations / elapsed,
        "compile_s": runner.compile_s,
        "steady_s": elapsed,
    }


def seed_counts(text: str) -> tuple[int, ...]:
    """An argparse type: comma-separated seed counts (1, the baseline, is always measured first)."""
    counts = [cli.positive_int(part.strip()) for part in text.split(",")]
    return tuple(sorted(set(counts) | {1}))


SB3_MODULES = ("stable_baselines3", "torch")


def sb3_throughput(env, params, steps: int, seed: int) -> dict[str, float]:
    import torch
    from stable_baselines3 import SAC

    from jaxmg.env.wrappers.gymnasium import MicrogridGymEnv

    torch.set_num_threads(2)
    gym_env = MicrogridGymEnv(env, params)
    model = SAC(
        "MlpPolicy",
        gym_env,
        learning_rate=3e-4,
        buffer_size=1_000_000,
        batch_size=256,
        tau=0.005,
        gamma=0.99,
        learning_starts=256,
        policy_kwargs={"net_arch": [64, 64]},
        seed=seed,
        verbose=0,
    )
    model.learn(total_timesteps=300)  # warm-up: jit of the environment, torch start-up
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    elapsed = time.perf_counter() - start
    return {"env_steps_per_s": steps / elapsed, "updates_per_s": steps / elapsed, "env_steps": steps}


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=cli.positive_int, default=8192, help="env-steps measured for each trainer")
    parser.add_argument("--n-envs", type=cli.positive_int, default=256)
    parser.add_argument("--updates-per-iteration", type=cli.positive_int, default=4)
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE, help="a case name or a case folder")
    parser.add_argument("--seed", type=cli.non_negative_int, default=0)
    parser.add_argument(
        "--seed-counts", type=seed_counts, default=(1, 4, 16), help="seeds vmapped together (default 1,4,16)"
    )
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: benchmark(parse_args(argv)))


def _step(text: str) -> None:
    print(text, flush=True)


def benchmark(args: argparse.Namespace) -> int:
    missing = cli.missing_modules(SB3_MODULES)
    if missing:
        _step(
            f"note: {', '.join(missing)} not installed: the stable-baselines3 comparison is skipped "
            f"({cli.extra_hint('bench')})"
        )
    env, params = make(args.case)
    iterations = max(1, args.steps // args.n_envs)
    _step(f"measuring jaxmg FedSAC: {args.n_envs} envs x {iterations} iterations, twice (the first call compiles)")
    ours = jax_throughput(env, params, args.n_envs, args.steps, args.updates_per_iteration, args.seed)
    vmapped = {}
    for n in args.seed_counts:
        _step(f"measuring {n} seed(s) vmapped in one program (compiled first, then called twice)")
        vmapped[n] = seeds_throughput(env, params, n, args.n_envs, args.steps, args.updates_per_iteration, args.seed)
    theirs = None
    if not missing:
        _step(f"measuring stable-baselines3 SAC: {args.steps} env-steps after a warm-up")
        theirs = sb3_throughput(env, params, args.steps, args.seed)
    print(f"{'trainer':<44} {'env-steps/s':>12} {'grad steps/s':>13}")
    print(
        f"{'jaxmg FedSAC, ' + str(args.n_envs) + ' envs, 3 agents (per agent)':<44} "
        f"{ours['env_steps_per_s']:>12,.0f} {ours['updates_per_s']:>13,.0f}"
    )
    print(
        f"  (first call incl. compile {ours['first_call_s']:.1f} s; {ours['agent_updates_per_s']:,.0f} agent-updates/s)"
    )
    one = vmapped[1]
    print(f"\njaxmg FedSAC, seeds vmapped in one program ({args.n_envs} envs and {args.steps} env-steps per seed)")
    print(f"{'seeds':>5} {'env-steps/s':>12} {'ratio':>6} {'grad steps/s':>13} {'ratio':>6} {'compile s':>10}")
    for n, row in vmapped.items():
        print(
            f"{n:>5} {row['env_steps_per_s']:>12,.0f} {row['env_steps_per_s'] / one['env_steps_per_s']:>5.2f}x "
            f"{row['updates_per_s']:>13,.0f} {row['updates_per_s'] / one['updates_per_s']:>5.2f}x "
            f"{row['compile_s']:>10.1f}"
        )
    print("  (aggregate over all seeds, gradient steps per agent; ratios to 1 seed measured in this run)\n")
    if theirs is None:
        print(f"stable-baselines3 comparison skipped: {', '.join(missing)} not installed ({cli.extra_hint('bench')})")
        return 0
    print(
        f"{'stable-baselines3 SAC, gymnasium wrapper, 1 env':<44} "
        f"{theirs['env_steps_per_s']:>12,.0f} {theirs['updates_per_s']:>13,.0f}"
    )
    print(
        f"ratio jaxmg / stable-baselines3: env-steps {ours['env_steps_per_s'] / theirs['env_steps_per_s']:.0f}x, "
        f"gradient steps {ours['updates_per_s'] / theirs['updates_per_s']:.1f}x (jaxmg updates 3 agents per step)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
