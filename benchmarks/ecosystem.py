"""The ecosystem wrappers' throughput: Gymnasium's vector environment against ``SyncVectorEnv``, the JaxMARL
rollout, and optionally rejax's SAC on the gymnax view.

* Gymnasium: ``MicrogridVectorEnv`` at each ``--copies`` (one vmapped program) against ``SyncVectorEnv`` of
  ``--sync-copies`` :class:`~jaxmg.env.wrappers.gymnasium.MicrogridGymEnv` copies (each with its own
  compiled programs), the baseline measured in the same run. Each is timed from construction to its first
  step (start-up) and then over ``--episodes`` whole episodes of zero actions, automatic resets included;
  the ratio is env-steps/s over the baseline's.
* JaxMARL: ``LogWrapper(MicrogridMultiAgentEnv)`` under ``jit`` + ``vmap`` at ``--marl-envs``, random actions,
  one ``lax.scan`` of two episodes after a warm-up call.
* rejax (``--rejax-steps N``, 0 to skip): SAC trained for N env-steps on the single-learner gymnax view,
  its wall time and env-steps/s, and its recovery on 200 held-out test cases beside no control.

    python -m benchmarks.ecosystem [--copies 16,64,256] [--sync-copies 4] [--rejax-steps 60000]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import machine_line
from jaxmg import cli
from jaxmg.env.environment import EnvParams, MicrogridEnv, make
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE


def _vector_rate(build, n: int, episode_steps: int, episodes: int, n_agents: int) -> tuple[float, float]:
    """Start-up seconds (construction to the first step) and env-steps/s over ``episodes`` episodes."""
    start = time.perf_counter()
    envs = build()
    envs.reset(seed=0)
    zeros = np.zeros((n, n_agents), np.float32)
    envs.step(zeros)
    startup = time.perf_counter() - start
    steps = episode_steps * episodes
    start = time.perf_counter()
    for _ in range(steps):
        envs.step(zeros)
    return startup, n * steps / (time.perf_counter() - start)


def gymnasium_rates(env: MicrogridEnv, params: EnvParams, copies: list[int], sync: int, episodes: int) -> None:
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    from jaxmg.env.wrappers.gymnasium import MicrogridGymEnv, MicrogridVectorEnv

    steps, agents = env.config.episode_steps, env.n_agents
    base_start, base = _vector_rate(
        lambda: SyncVectorEnv(
            [lambda: MicrogridGymEnv(env, params) for _ in range(sync)], autoreset_mode=AutoresetMode.SAME_STEP
        ),
        sync, steps, episodes, agents,
    )  # fmt: skip
    print(f"SyncVectorEnv of {sync} (baseline): start-up {base_start:.1f} s, {base:,.0f} env-steps/s")
    for n in copies:
        start, rate = _vector_rate(lambda n=n: MicrogridVectorEnv(n, env, params), n, steps, episodes, agents)
        print(f"MicrogridVectorEnv of {n}: start-up {start:.1f} s, {rate:,.0f} env-steps/s ({rate / base:.1f}x)")


def jaxmarl_rate(env: MicrogridEnv, params: EnvParams, n: int) -> None:
    from jaxmarl.wrappers.baselines import LogWrapper

    from jaxmg.env.wrappers.jaxmarl import MicrogridMultiAgentEnv

    marl = MicrogridMultiAgentEnv(env, params)
    logged, steps = LogWrapper(marl), 2 * env.config.episode_steps

    @jax.jit
    def rollout(key):
        _, state = jax.vmap(logged.reset)(jax.random.split(key, n))

        def body(state, k):
            keys = jax.random.split(k, len(marl.agents))
            acts = {a: jax.random.uniform(keys[i], (n, 1), minval=-1.0) for i, a in enumerate(marl.agents)}
            _, state, _, _, info = jax.vmap(logged.step)(jax.random.split(k, n), state, acts)
            return state, info["returned_episode_returns"]

        return jax.lax.scan(body, state, jax.random.split(key, steps))[1]

    jax.block_until_ready(rollout(jax.random.key(0)))
    start = time.perf_counter()
    jax.block_until_ready(rollout(jax.random.key(1)))
    print(f"JaxMARL LogWrapper, {n} envs: {n * steps / (time.perf_counter() - start):,.0f} env-steps/s")


def rejax_sac(env: MicrogridEnv, params: EnvParams, total_steps: int) -> None:
    from rejax import SAC

    from jaxmg.env.controllers import no_control, plain_policy
    from jaxmg.env.wrappers.gymnax import MicrogridGymnax, five_value_step
    from jaxmg.runs.evaluation import rollouts, summarize

    view = MicrogridGymnax(env, params)
    algo = SAC.create(
        env=five_value_step(view), env_params=view.default_params, total_timesteps=total_steps, num_envs=16,
        eval_freq=total_steps, buffer_size=65_536, fill_buffer=2_048, batch_size=256,
        normalize_observations=True, num_epochs=8,
    )  # fmt: skip
    start = time.perf_counter()
    state, _ = jax.block_until_ready(jax.jit(algo.train)(jax.random.key(0)))
    seconds = time.perf_counter() - start
    act = algo.make_act(state)
    trained = plain_policy(lambda obs: act(jnp.reshape(obs, (-1,)), jax.random.key(0)))
    cases = env.config.test_attacks.sample(200)
    rates = {
        name: summarize(env, params, cases, rollouts(env, params, cases, *controller))["recovery_rate"]
        for name, controller in (("rejax SAC", trained), ("no control", no_control(env)))
    }
    print(
        f"rejax SAC, {total_steps:,} env-steps: {seconds:.0f} s with its compile ({total_steps / seconds:,.0f} "
        f"env-steps/s); 200 test cases recovered: {rates['rejax SAC']:.1%} vs {rates['no control']:.1%} without"
    )


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE, help=f"the case (default {DEFAULT_ISLANDED_CASE})")
    parser.add_argument(
        "--copies", type=cli.number_list(positive=True), default=(16, 64, 256), help="vector sizes, comma-separated"
    )
    parser.add_argument("--sync-copies", type=cli.positive_int, default=4, help="SyncVectorEnv copies (default 4)")
    parser.add_argument("--episodes", type=cli.positive_int, default=2, help="episodes timed per size (default 2)")
    parser.add_argument("--marl-envs", type=cli.positive_int, default=64, help="JaxMARL envs (default 64)")
    parser.add_argument("--rejax-steps", type=cli.non_negative_int, default=0, help="rejax SAC env-steps (0: skip)")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: work(parse_args(argv)))


def work(args: argparse.Namespace) -> int:
    """Every measurement of the module docstring, in that order."""
    cli.require_extra("benchmarks.ecosystem", "ecosystem", ("gymnax", "jaxmarl", "rejax"))
    print(machine_line())
    env, params = make(args.case)
    gymnasium_rates(env, params, [int(n) for n in args.copies], args.sync_copies, args.episodes)
    jaxmarl_rate(env, params, args.marl_envs)
    if args.rejax_steps:
        rejax_sac(env, params, args.rejax_steps)
    return 0


if __name__ == "__main__":
    sys.exit(main())
