"""Hand-written reference controllers for :func:`jaxmg.env.run_episode` (no learning).

``integral_controller``: each enabled agent integrates the voltage error of its own GFM bus,
``u <- u + gain (1 - mean(V / V_ss)) / scale``, the textbook secondary voltage control. It shows that
the action space can cancel an attack, and it is the yardstick a learned policy should beat (it needs no
knowledge of the attack, but it reacts only to its own bus).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxmg.env.environment import EnvParams, MicrogridEnv

Policy = Callable[[jax.Array, jax.Array], tuple[jax.Array, jax.Array]]


def no_control(env: MicrogridEnv) -> tuple[Policy, jax.Array]:
    """The nominal grid: every correction zero."""

    def policy(obs: jax.Array, carry: jax.Array):
        return jnp.zeros(env.n_agents, obs.dtype), carry

    return policy, jnp.zeros(())


def integral_controller(
    env: MicrogridEnv, params: EnvParams, *, gain: float = 0.8, agents: tuple[int, ...] | None = None
) -> tuple[Policy, jax.Array]:
    """Integral correction on each agent in ``agents`` (all by default); returns (policy, initial carry)."""
    dtype = params.v_steady.dtype
    chosen = jnp.array(agents if agents is not None else range(env.n_agents))
    enabled = jnp.zeros(env.n_agents, dtype).at[chosen].set(1.0)
    gfm_bus = env.gfm_observation_slice

    def policy(obs: jax.Array, correction: jax.Array):
        error = 1.0 - jnp.mean(obs[:, gfm_bus], axis=-1)
        correction = jnp.clip(correction + enabled * gain * error / params.v_correction_scale, -1.0, 1.0)
        return correction, correction

    return policy, jnp.zeros(env.n_agents, dtype)


__all__ = ["Policy", "integral_controller", "no_control"]
