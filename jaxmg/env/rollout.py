"""Whole episodes of the environment in one ``lax.scan``: a fixed attack (and benign event), a controller, no reset."""

from __future__ import annotations

import jax
from flax import struct

from jaxmg.env.attacks import AttackScenario
from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.env.events import BenignEvent


class Trajectory(struct.PyTreeNode):
    """One episode, time-major: every field has a leading axis of ``episode_steps``."""

    obs: jax.Array  # (T, n_agents, obs) the observation the action was chosen from
    action: jax.Array  # (T, n_agents) the action the agent sent: clipped, a non-finite one as 0
    reward: jax.Array  # (T, n_agents)
    voltage: jax.Array  # (T, n_agents, max_inverters_per_agent, 3) at the end of each interval, pu
    frequency: jax.Array  # (T, n_gfm) per unit
    attacked: jax.Array  # (T,)
    converged: jax.Array  # (T,)


def run_episode(
    env: MicrogridEnv,
    params: EnvParams,
    scenario: AttackScenario,
    policy,
    policy_state,
    key: jax.Array | None = None,
    event: BenignEvent | None = None,
) -> Trajectory:
    """Roll one whole episode in ``lax.scan`` (no reset): ``policy(obs, policy_state) -> (action, policy_state)``;
    ``key`` seeds the randomness of ``params.faults``, ``event`` is the episode's benign event (default: none;
    see ``MicrogridEnv.reset_to``)."""
    obs, state = env.reset_to(scenario, params, key, event)

    def body(carry, _):
        obs, state, policy_state = carry
        action, policy_state = policy(obs, policy_state)
        next_obs, state, reward, _, _, info = env.step_env(state, action, params)
        record = Trajectory(
            obs=obs,
            action=info["action"],
            reward=reward,
            voltage=info["voltage"],
            frequency=info["frequency"],
            attacked=info["attacked"],
            converged=info["converged"],
        )
        return (next_obs, state, policy_state), record

    _, trajectory = jax.lax.scan(body, (obs, state, policy_state), None, length=env.config.episode_steps)
    return trajectory


__all__ = ["Trajectory", "run_episode"]
