"""Training throughput: env-steps/s and gradient steps/s of the jitted FedSAC loop, beside stable-baselines3
SAC trained on the Gymnasium wrapper of the same environment, for the same number of env-steps, same run.

    python -m benchmarks.train_throughput [--steps 8192] [--n-envs 256]

The JAX figure is measured after compilation (its compile time is printed apart); stable-baselines3 runs
its own loop (one gradient step per env-step, batch 256, 2x64 networks, the paper's learning rate) on the
centralized Gymnasium view. stable-baselines3 and torch are optional: ``pip install stable-baselines3``.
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
from jaxmg.rl.trainer import MODES, TrainConfig, Trainer


def jax_throughput(env, params, n_envs: int, steps: int, updates_per_iteration: int, seed: int) -> dict[str, float]:
    iterations = max(1, steps // n_envs)
    config = TrainConfig(
        **MODES["fed"],
        n_envs=n_envs,
        total_env_steps=n_envs * iterations * 2,
        updates_per_iteration=updates_per_iteration,
        random_env_steps=0,
    )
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


def sb3_throughput(env, params, steps: int, seed: int) -> dict[str, float] | None:
    try:
        from stable_baselines3 import SAC
    except ImportError:
        return None
    import torch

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
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: benchmark(parse_args(argv)))


def benchmark(args: argparse.Namespace) -> int:
    env, params = make(args.case)
    ours = jax_throughput(env, params, args.n_envs, args.steps, args.updates_per_iteration, args.seed)
    theirs = sb3_throughput(env, params, args.steps, args.seed)
    print(f"{'trainer':<44} {'env-steps/s':>12} {'grad steps/s':>13}")
    print(
        f"{'jaxmg FedSAC, ' + str(args.n_envs) + ' envs, 3 agents (per agent)':<44} "
        f"{ours['env_steps_per_s']:>12,.0f} {ours['updates_per_s']:>13,.0f}"
    )
    print(
        f"  (first call incl. compile {ours['first_call_s']:.1f} s; {ours['agent_updates_per_s']:,.0f} agent-updates/s)"
    )
    if theirs is None:
        print("stable-baselines3 not installed: pip install stable-baselines3")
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
