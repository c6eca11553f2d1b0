"""Independent learners on jaxmg's JaxMARL view: each owner learns its own linear policy from its own reward
(antithetic evolution strategies), every generation one jit + vmap rollout through JaxMARL's LogWrapper.

    python examples/jaxmarl_independent.py [--generations 40] [--population 64]"""

import argparse

import jax
import jax.numpy as jnp
from jaxmarl.wrappers.baselines import LogWrapper

from jaxmg.env.controllers import no_control, plain_policy
from jaxmg.env.environment import make
from jaxmg.env.wrappers.jaxmarl import MicrogridMultiAgentEnv
from jaxmg.runs.evaluation import rollouts, summarize

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--generations", type=int, default=40, help="generations (default 40)")
parser.add_argument("--population", type=int, default=64, help="episodes per generation, even (default 64)")
args = parser.parse_args()
marl = MicrogridMultiAgentEnv(*make("ieee123_3mg"))
env, params = marl.env, marl.params
logged, agents, half, sigma, rate = LogWrapper(marl), marl.agents, args.population // 2, 0.5, 0.6


def act(weights, obs):  # one owner's correction from its readings' deviations (in %) and its last correction
    v = env.observed_voltage_width
    return jnp.tanh(jnp.dot(weights, jnp.concatenate([100.0 * (obs[:v] - 1.0), obs[v:]])))


def returns(weights, key):  # each owner's return, per member of the population (pairs share an episode)
    obs, state = jax.vmap(logged.reset)(jnp.concatenate([jax.random.split(key, half)] * 2))

    def step(carry, k):
        obs, state, total = carry
        actions = {a: jax.vmap(act)(weights[a], obs[a])[:, None] for a in agents}
        obs, state, rewards, _, _ = jax.vmap(logged.step)(jax.random.split(k, 2 * half), state, actions)
        return (obs, state, {a: total[a] + rewards[a] for a in agents}), None

    start = (obs, state, {a: jnp.zeros(2 * half) for a in agents})
    return jax.lax.scan(step, start, jax.random.split(key, env.config.episode_steps))[0][2]


@jax.jit
def generation(mean, key):
    noise = dict(zip(agents, jax.random.normal(key, (len(agents), half, env.observation_size)), strict=True))
    weights = {a: jnp.concatenate([mean[a] + sigma * noise[a], mean[a] - sigma * noise[a]]) for a in agents}
    total = returns(weights, key)
    step = {a: (total[a][:half] - total[a][half:]) @ noise[a] / (half * (jnp.std(total[a]) + 1e-8)) for a in agents}
    return {a: mean[a] + rate * step[a] for a in agents}, sum(jnp.mean(total[a]) for a in agents)


mean = {a: jnp.zeros(env.observation_size) for a in agents}
for g in range(args.generations):
    mean, global_return = generation(mean, jax.random.key(g))
    print(f"generation {g + 1}: mean global return {float(global_return):.2f}")
cases = env.config.test_attacks.sample(200)  # held-out test attacks, scored by the project's rule
owners = plain_policy(lambda obs: jnp.stack([act(mean[a], obs[k]) for k, a in enumerate(agents)]))
for name, controller in [("independent ES", owners), ("none", no_control(env))]:
    print(f"{name}: {summarize(env, params, cases, rollouts(env, params, cases, *controller))['recovery_rate']:.1%}")
