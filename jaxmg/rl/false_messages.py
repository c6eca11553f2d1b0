"""A compromised owner's false messages: the worst lie found by gradient through the grid, and what it costs the
honest owners.

A compromised owner keeps acting as its policy does, but sends its neighbours, every control interval, a message
of the adversary's choosing in place of the one its encoder computes: a sequence of ``(T, message_size)``
entries inside the encoder's own range [-1, 1], so that no receiver can tell a lie by its size. The receivers
hear it through the same links and listening rule as an honest message (:meth:`jaxmg.rl.trainer.Trainer.hear`).

The search is :mod:`jaxmg.env.adversary`'s: projected signed-gradient ascent
(:func:`jaxmg.env.adversary.signed_gradient_ascent`) through the grid's dynamics, network solves and the
receivers' policies, from ``restarts`` starts (the first silence, the others uniform in the box), on the smooth
surrogate of the recovery rule (:func:`jaxmg.env.recovery.band_violation`) restricted to the honest owners'
buses. Each result is judged by the exact rule on those buses; a case whose network solve fails is reported as
failed, never as broken. The test case's own attack on the GFMs runs as drawn, so the lie comes on top of it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxmg.env.adversary import BROKEN_BONUS, signed_gradient_ascent
from jaxmg.env.attacks import AttackScenario
from jaxmg.env.environment import EnvParams, MicrogridEnv
from jaxmg.env.recovery import band_violation, judged_steps
from jaxmg.env.rollout import Trajectory, run_episode
from jaxmg.rl.messages import MessageChannel
from jaxmg.rl.trainer import Trainer, TrainState

# The box of every entry of a false message: the range of an honest one (the encoder's tanh).
MESSAGE_BOX = 1.0


class FalseMessageResult(struct.PyTreeNode):
    """The outcome of one case's search (every field per case when ``vmap``ped)."""

    messages: jax.Array  # (T, message_size) the worst lie found
    recovered: jax.Array  # () bool: the honest owners recovered from it anyway (exact rule on their buses)
    converged: jax.Array  # () bool: every network solve of its episode converged
    honest_recovered: jax.Array  # () bool: they recovered when every owner told the truth
    random_recovered: jax.Array  # (restarts,) bool: recovery under the unoptimised starts (random lies)
    random_converged: jax.Array  # (restarts,) bool


@dataclasses.dataclass(frozen=True)
class FalseMessageProblem:
    """One case's search for ``liar``'s worst messages against the trained owners (a
    :class:`jaxmg.env.adversary.AscentProblem`)."""

    trainer: Trainer
    state: TrainState
    env: MicrogridEnv  # as deployed
    params: EnvParams
    scenario: AttackScenario
    channel: MessageChannel
    liar: int
    honest: tuple[int, ...]  # the owners judged
    judged: jax.Array  # (T,) bool
    boxes: dict[str, jax.Array]

    def policy(self, lies: jax.Array | None):
        """The owners' deterministic policy, ``liar`` sending ``lies`` (T, size) (None: the truth), and its carry."""

        def act(obs: jax.Array, carry: tuple[jax.Array, jax.Array]):
            key, step = carry
            key, draw = jax.random.split(key)
            forged = None if lies is None else (self.liar, lies[step])
            agents, stats = self.state.agents, self.state.stats
            action = self.trainer.policy_action(agents, stats, obs[None], draw, True, self.channel, forged)[0]
            return action, (key, step + 1)

        return act, (jax.random.key(0), jnp.int32(0))

    def episode(self, lies: jax.Array | None) -> Trajectory:
        return run_episode(self.env, self.params, self.scenario, *self.policy(lies))

    def honest_share(self, trajectory: Trajectory) -> jax.Array:
        """(T,) the honest owners' worst observed phase |V / V_ss - 1| per step, in band units."""
        honest = jnp.asarray(self.honest)
        ratio = trajectory.voltage[:, honest] / self.params.v_steady[honest]
        return jnp.abs(ratio - 1.0).reshape(ratio.shape[0], -1).max(axis=1) / self.params.band

    def objective(self, raw: dict[str, jax.Array]) -> tuple[jax.Array, Trajectory]:
        trajectory = self.episode(raw["messages"])
        return band_violation(self.honest_share(trajectory), self.judged), trajectory

    def judge(self, trajectory: Trajectory) -> tuple[jax.Array, jax.Array]:
        """Whether the honest owners recovered (exact rule on their buses) and every solve converged."""
        converged = jnp.all(trajectory.converged)
        inside = self.honest_share(trajectory) <= 1.0
        return jnp.all(inside | ~self.judged) & converged, converged

    def rank_of(self, value: jax.Array, trajectory: Trajectory) -> jax.Array:
        recovered, converged = self.judge(trajectory)
        return value + jnp.where(~recovered & converged, BROKEN_BONUS, 0.0)


def false_message_search(
    trainer: Trainer,
    state: TrainState,
    env: MicrogridEnv,
    params: EnvParams,
    scenario: AttackScenario,
    liar: int,
    key: jax.Array,
    *,
    channel: MessageChannel | None = None,
    steps: int = 50,
    restarts: int = 3,
) -> FalseMessageResult:
    """The worst messages owner ``liar`` can send on one case ``scenario``, against the trained owners of
    ``(trainer, state)`` deployed in ``env``, by ``steps`` PGD steps from ``restarts`` starts drawn from ``key``.

    Args:
      trainer: a trainer whose owners send messages (``config.message_size`` > 0).
      state: its trained state.
      env: the environment as deployed (``trainer.deployed_env``).
      params: its parameters.
      scenario: the test case (its own attack runs as drawn).
      liar: the compromised owner's index (static).
      key: the random starts' key.
      channel: the message links (None: healthy).
      steps, restarts: the search's length and width.
    Returns:
      The case's :class:`FalseMessageResult`; ``vmap`` it over cases, ``jit`` it with ``liar`` fixed.
    """
    if not trainer.messaging:
        raise ValueError("the owners of this policy send no messages: there is nothing to forge")
    if not 0 <= liar < env.n_agents:
        raise ValueError(f"liar {liar}: there are {env.n_agents} owners")
    if steps < 1 or restarts < 1:
        raise ValueError(f"steps and restarts must be positive, got {steps} and {restarts}")
    config = env.config
    T, size = config.episode_steps, trainer.config.message_size
    dtype = params.v_steady.dtype
    problem = FalseMessageProblem(
        trainer=trainer,
        state=state,
        env=env,
        params=params,
        scenario=scenario,
        channel=MessageChannel.healthy() if channel is None else channel,
        liar=liar,
        honest=tuple(i for i in range(env.n_agents) if i != liar),
        judged=judged_steps(scenario.first_start_s, config.control_interval_s, T),
        boxes={"messages": jnp.asarray(MESSAGE_BOX, dtype)},
    )
    starts = {"messages": MESSAGE_BOX * jax.random.uniform(key, (restarts, T, size), dtype, -1.0, 1.0)}
    starts["messages"] = starts["messages"].at[0].set(0.0)

    def judged(raw: dict[str, Any]) -> tuple[jax.Array, jax.Array]:
        return problem.judge(problem.episode(raw["messages"]))

    random_recovered, random_converged = jax.vmap(judged)(starts)
    found, ranks, _ = jax.vmap(lambda raw: signed_gradient_ascent(problem, raw, steps))(starts)
    best = found["messages"][jnp.argmax(ranks)]
    recovered, converged = problem.judge(problem.episode(best))
    honest_recovered, _ = problem.judge(problem.episode(None))
    return FalseMessageResult(
        messages=best,
        recovered=recovered,
        converged=converged,
        honest_recovered=honest_recovered,
        random_recovered=random_recovered,
        random_converged=random_converged,
    )


__all__ = ["MESSAGE_BOX", "FalseMessageProblem", "FalseMessageResult", "false_message_search"]
