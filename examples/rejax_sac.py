"""Train rejax's SAC on jaxmg's gymnax view, score it with the project's rule, and save it for the suite.

python examples/rejax_sac.py [--total-steps 60000]   # writes rejax_sac.msgpack
python -m evaluate.benchmark --external examples/rejax_sac.py:policy [--policy ckpt]  # the suite
"""

import argparse
import time
from pathlib import Path

import jax
from flax import serialization
from rejax import SAC

from jaxmg.env.controllers import no_control, plain_policy
from jaxmg.env.environment import make
from jaxmg.env.wrappers.gymnax import MicrogridGymnax, five_value_step
from jaxmg.runs.evaluation import rollouts, summarize

SAVED = Path("rejax_sac.msgpack")


def sac(env, params, total_steps: int = 60_000) -> SAC:
    """rejax's SAC on the single-learner view (flat observations, the global reward), normalized inputs."""
    view = MicrogridGymnax(env, params)
    return SAC.create(
        env=five_value_step(view), env_params=view.default_params, total_timesteps=total_steps, num_envs=16,
        eval_freq=total_steps, buffer_size=65_536, fill_buffer=2_048, batch_size=256,
        normalize_observations=True, num_epochs=8,
    )  # fmt: skip


def policy(env, params, path: Path = SAVED):
    """For ``evaluate.benchmark --external``: the saved SAC's action from the observations."""
    algo = sac(env, params)
    template = algo.init_state(jax.random.key(0))
    saved = serialization.from_bytes(
        {"actor": template.actor_ts.params, "obs": template.obs_rms_state}, path.read_bytes()
    )
    state = template.replace(actor_ts=template.actor_ts.replace(params=saved["actor"]), obs_rms_state=saved["obs"])
    act = algo.make_act(state)
    return lambda obs: act(obs.reshape(-1), jax.random.key(0))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total-steps", type=int, default=60_000, help="training env-steps (default 60000)")
    parser.add_argument("--cases", type=int, default=200, help="held-out test cases (default 200)")
    args = parser.parse_args()
    env, params = make("ieee123_3mg")
    algo = sac(env, params, args.total_steps)
    start = time.perf_counter()
    state, _ = jax.block_until_ready(jax.jit(algo.train)(jax.random.key(0)))
    seconds = time.perf_counter() - start
    SAVED.write_bytes(serialization.to_bytes({"actor": state.actor_ts.params, "obs": state.obs_rms_state}))
    cases = env.config.test_attacks.sample(args.cases)
    for name, controller in [("rejax SAC", plain_policy(policy(env, params))), ("none", no_control(env))]:
        rate = summarize(env, params, cases, rollouts(env, params, cases, *controller))["recovery_rate"]
        print(f"{name}: {rate:.1%} of {args.cases} test cases recovered")
    print(f"trained {args.total_steps} env-steps in {seconds:.0f} s ({args.total_steps / seconds:.0f}/s); {SAVED}")
