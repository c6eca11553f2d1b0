"""Training against the environment-level adversary: a share of the training episodes carry the worst attacks
that :mod:`jaxmg.env.adversary`'s search finds against the current policy (ATLA-style, Zhang et al. 2021).

The SA regulariser (``TrainConfig.adversarial_sensor_pu``) makes the actor smooth against a perturbation of one
reading; it never sees what an attack does over an episode. Here the adversary attacks whole episodes through the
true dynamics, on the channels a named budget of the case allows (set-point offsets with their rate limit, false
data on the meters, or both), and the agents learn from the episodes it chose:

- every ``every`` iterations (once the random exploration is over) the adversary draws one training attack per
  attacked environment from the training pool, and searches, by ``steps`` projected signed-gradient steps from
  one start, the sequences within the budget that hurt the current deterministic policy most
  (:func:`jaxmg.env.adversary.attack_search`, in the training environment: the training reward's band, every
  correction acting);
- an attacked environment (the last ``n_attacked`` of the batch) starts each of its episodes with the searched
  scenario and sequences it holds then; its faults and benign event are drawn as for any other episode; an
  episode that has started keeps its attack to its end, so no episode changes its adversary halfway.

The adversary alternates with the agents as in ATLA, but it is found by gradient through the grid instead of
learned as a policy: an attack is refreshed against the agents of its moment and then stays for ``every``
iterations. Everything is part of the train state, so a run resumes exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxmg.env.adversary import AttackBudget, attack_search, searched_scenario
from jaxmg.env.attacks import AttackScenario, AttackSequences
from jaxmg.env.environment import EnvParams, MicrogridEnv

# The stream of the adversary's draws, folded into an iteration's update key (unused without the option).
ADVERSARY_STREAM = 0x41544C41  # "ATLA"


@dataclass(frozen=True)
class AdversarySettings:
    """The static part of adversarial training: the budget of the case it searches within, how many
    environments carry its attacks, how often it searches and how hard."""

    budget: AttackBudget
    n_attacked: int
    every: int
    steps: int


class TrainingAdversary(struct.PyTreeNode):
    """The adversary's state in training: its newest attacks and what every running episode carries."""

    scenarios: AttackScenario  # (n_attacked,) the searched attacks' scenarios (searched_scenario of a pool draw)
    sequences: AttackSequences  # (n_attacked,) their searched sequences
    recovered: jax.Array  # (n_attacked,) bool: the policy searched against recovered from each (exact rule)
    running: AttackSequences  # (n_envs,) the sequences every running episode carries (zero where none)


def _pool_draws(settings: AdversarySettings, params: EnvParams, key: jax.Array) -> AttackScenario:
    """(n_attacked,) training attacks drawn uniformly from ``params.scenarios``."""
    index = jax.random.randint(key, (settings.n_attacked,), 0, params.scenarios.dv.shape[0])
    return params.scenarios.take(index)


def initial_adversary(
    settings: AdversarySettings, env: MicrogridEnv, params: EnvParams, n_envs: int, key: jax.Array
) -> TrainingAdversary:
    """The adversary before its first search: drawn scenarios with no sequences (the searched channels off)."""
    dtype = params.v_steady.dtype
    config = env.config

    def zeros(n: int) -> AttackSequences:
        one = AttackSequences.zeros(
            config.episode_steps, params.model.n_gfm, env.n_agents, env.max_inverters_per_agent, dtype
        )
        return jax.tree_util.tree_map(lambda leaf: jnp.broadcast_to(leaf, (n, *leaf.shape)), one)

    return TrainingAdversary(
        scenarios=jax.vmap(lambda drawn: searched_scenario(drawn, settings.budget))(_pool_draws(settings, params, key)),
        sequences=zeros(settings.n_attacked),
        recovered=jnp.ones(settings.n_attacked, bool),
        running=zeros(n_envs),
    )


def searched_adversary(
    settings: AdversarySettings,
    env: MicrogridEnv,
    params: EnvParams,
    policy: Any,
    carry: Any,
    adversary: TrainingAdversary,
    key: jax.Array,
) -> TrainingAdversary:
    """New attacks: one training attack drawn per attacked environment, each searched against ``(policy,
    carry)`` (:func:`jaxmg.env.rollout.run_episode`'s policy) in ``env`` on ``params``; the running episodes keep
    theirs."""
    draw_key, search_key = jax.random.split(key)
    drawn = _pool_draws(settings, params, draw_key)

    def search(scenario: AttackScenario, k: jax.Array):
        budget, steps = settings.budget, settings.steps
        result = attack_search(env, params, scenario, policy, carry, budget, k, steps=steps, restarts=1)
        return searched_scenario(scenario, settings.budget), result.sequences, result.recovered

    scenarios, sequences, recovered = jax.vmap(search)(drawn, jax.random.split(search_key, settings.n_attacked))
    return adversary.replace(scenarios=scenarios, sequences=sequences, recovered=recovered)


def attacked_mask(settings: AdversarySettings, n_envs: int) -> jax.Array:
    """(n_envs,) bool: the environments whose episodes carry the adversary's attacks (the last ``n_attacked``)."""
    return jnp.arange(n_envs) >= n_envs - settings.n_attacked


def started_episodes(
    settings: AdversarySettings, adversary: TrainingAdversary, done: jax.Array, reset_scenario: AttackScenario
) -> tuple[TrainingAdversary, AttackScenario]:
    """Where an episode ``done`` and its environment is attacked, the next one starts with the adversary's
    newest attack: the sequences every episode carries from now on, and the scenarios the resets start with
    (``reset_scenario``, (n_envs,), replaced where attacked)."""
    n_envs = done.shape[0]
    attacked = attacked_mask(settings, n_envs)
    slot = jnp.clip(jnp.arange(n_envs) - (n_envs - settings.n_attacked), 0, settings.n_attacked - 1)

    def per_env(newest: jax.Array, kept: jax.Array, where: jax.Array) -> jax.Array:
        mask = where.reshape(where.shape + (1,) * (kept.ndim - 1))
        return jnp.where(mask, newest[slot], kept)

    running = jax.tree_util.tree_map(
        lambda newest, kept: per_env(newest, kept, done & attacked), adversary.sequences, adversary.running
    )
    scenario = jax.tree_util.tree_map(
        lambda newest, kept: per_env(newest, kept, attacked), adversary.scenarios, reset_scenario
    )
    return adversary.replace(running=running), scenario


__all__ = [
    "ADVERSARY_STREAM",
    "AdversarySettings",
    "TrainingAdversary",
    "attacked_mask",
    "initial_adversary",
    "searched_adversary",
    "started_episodes",
]
