"""Soft actor-critic (Haarnoja et al. 2018) for one agent, as pure functions; ``vmap`` them over agents.

Twin critics with clipped double-Q, a tanh-Gaussian actor, automatic entropy tuning towards
``-action_size``, Polyak-averaged target critics. ``twin`` is a traced flag: when it is off, only the first
critic and its target are used and trained (FedSAC's second half), with every shape unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, cast

import jax
import jax.numpy as jnp
import optax
from flax import struct
from flax.typing import VariableDict

from jaxmg.rl import options
from jaxmg.rl.messages import MessageEncoder
from jaxmg.rl.networks import Actor, TwinCritic, sample_action
from jaxmg.rl.options import option
from jaxmg.rl.replay import Transition


class CriticView(NamedTuple):
    """What a critic reads for an action its actor samples, at the batch's observation and at the next one:
    ``(obs, action) -> obs`` each, for a critic whose observation holds the agent's own action too."""

    current: Callable[[jax.Array, jax.Array], jax.Array]
    next: Callable[[jax.Array, jax.Array], jax.Array]


@dataclass(frozen=True)
class SACConfig:
    """The paper's values by default; the fields declared with :func:`jaxmg.rl.options.option` are options
    of the command line and of config files."""

    learning_rate: float = option(
        3e-4, help="Adam's step size of the actor, critics and temperature", group="SAC", above=0
    )
    gamma: float = 0.99
    tau: float = 0.005
    batch_size: int = option(256, help="transitions per gradient step", group="SAC", low=1)
    hidden: tuple[int, ...] = (64, 64)
    initial_alpha: float = option(1.0, help="the entropy temperature at the start", group="SAC", above=0)

    def __post_init__(self):
        options.check(self)


class AgentState(struct.PyTreeNode):
    actor: VariableDict  # the actor's flax variables
    critic: VariableDict  # the twin critics'
    target_critic: VariableDict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    # The owner's encoder of what it shares and its optimizer's state: its messages' (jaxmg.rl.messages) or its
    # embedding's for the vertical critic (jaxmg.rl.vertical); empty when it shares neither.
    encoder: VariableDict = struct.field(default_factory=dict)
    encoder_opt: optax.OptState = struct.field(default_factory=dict)


@dataclass(frozen=True)
class SAC:
    """The networks and optimizers of one agent; methods are pure."""

    config: SACConfig
    obs_size: int
    action_size: int
    # Multiplies the (normalised) observation before the actor sees it; the critics see all of it. A zero hides an
    # entry from the policy alone (an asymmetric actor-critic). None: the actor sees everything.
    actor_mask: tuple[float, ...] | None = None
    # The actor's smoothness regulariser against false data (SA-DDPG, Zhang et al. 2020): per normalised
    # observation entry, the radius of the perturbations the deterministic policy must not react to (None: off),
    # the weight of the squared action change under the worst one, and the PGD steps that find it per batch.
    smoothness_radius: tuple[float, ...] | None = None
    smoothness_weight: float = 0.0
    smoothness_steps: int = 3
    # Learned messages (jaxmg.rl.messages): the entries of the message this agent sends (0: none) and of the
    # reading it encodes. ``obs_size`` counts what the agent hears, which the trainer appends.
    message_size: int = 0
    message_reading_width: int = 0
    # The vertical critic (jaxmg.rl.vertical): the entries of the embedding this agent's encoder makes of its own
    # observation and action (0: none), and of that input. ``obs_size`` counts the combination, which the trainer
    # appends and the actor does not read.
    embedding_size: int = 0
    embedding_input_width: int = 0
    # The monotone actor (jaxmg.rl.networks.Actor): 1 per observation entry its mean must not rise with (the
    # voltage readings), 0 per free one; None: an unconstrained actor.
    monotone_mask: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.message_size > 0 and self.embedding_size > 0:
            raise ValueError("an agent's encoder makes messages or embeddings, not both")

    def actor_obs(self, obs: jax.Array) -> jax.Array:
        return obs if self.actor_mask is None else obs * jnp.asarray(self.actor_mask, obs.dtype)

    @property
    def actor_net(self) -> Actor:
        return Actor(self.config.hidden, self.action_size, self.monotone_mask)

    @property
    def critic_net(self) -> TwinCritic:
        return TwinCritic(self.config.hidden)

    @property
    def optimizer(self) -> optax.GradientTransformation:
        return optax.adam(self.config.learning_rate)

    @property
    def encoder_net(self) -> MessageEncoder:
        return MessageEncoder(self.message_size or self.embedding_size)

    @property
    def encoder_input_width(self) -> int:
        """The entries the encoder reads: one reading (messages) or the observation and action (embeddings)."""
        return self.message_reading_width if self.message_size > 0 else self.embedding_input_width

    def encode(self, encoder: VariableDict, reading: jax.Array) -> jax.Array:
        """What this agent shares of ``reading`` (..., :attr:`encoder_input_width`): its message or embedding."""
        return cast(jax.Array, self.encoder_net.apply(encoder, reading))

    def init(self, key: jax.Array) -> AgentState:
        actor_key, critic_key = jax.random.split(key)
        encoder: VariableDict = {}
        if self.message_size > 0 or self.embedding_size > 0:
            encoder = self.encoder_net.init(jax.random.fold_in(key, 3), jnp.zeros((1, self.encoder_input_width)))
        obs = jnp.zeros((1, self.obs_size))
        action = jnp.zeros((1, self.action_size))
        actor = self.actor_net.init(actor_key, obs)
        critic = self.critic_net.init(critic_key, obs, action)
        log_alpha = jnp.log(jnp.asarray(self.config.initial_alpha, jnp.float32))
        return AgentState(
            actor=actor,
            critic=critic,
            target_critic=critic,
            log_alpha=log_alpha,
            actor_opt=self.optimizer.init(actor),
            critic_opt=self.optimizer.init(critic),
            alpha_opt=self.optimizer.init(log_alpha),
            encoder=encoder,
            encoder_opt=self.optimizer.init(encoder) if encoder else {},
        )

    def actor_output(self, actor: VariableDict, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The actor's (mean, log_std) on ``obs``, through :meth:`actor_obs`."""
        # Module.apply's declared return also covers a call with ``mutable`` (output, updated variables); this
        # call has none, so it returns the module's output alone.
        return cast(tuple[jax.Array, jax.Array], self.actor_net.apply(actor, self.actor_obs(obs)))

    def critic_output(self, critic: VariableDict, obs: jax.Array, action: jax.Array) -> jax.Array:
        """The twin critics' (2, ...) values of ``action`` at ``obs`` (no ``mutable``: the output alone)."""
        return cast(jax.Array, self.critic_net.apply(critic, obs, action))

    def act(self, agent: AgentState, obs: jax.Array, key: jax.Array, deterministic: bool = False) -> jax.Array:
        mean, log_std = self.actor_output(agent.actor, obs)
        if deterministic:
            return jnp.tanh(mean)
        return sample_action(mean, log_std, key)[0]

    def _policy(self, actor: VariableDict, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, log_std = self.actor_output(actor, obs)
        return sample_action(mean, log_std, key)

    def _mean_action(self, actor: VariableDict, obs: jax.Array) -> jax.Array:
        return jnp.tanh(self.actor_output(actor, obs)[0])

    def sensitivity(self, actor: VariableDict, obs: jax.Array, key: jax.Array) -> jax.Array:
        """The smoothness penalty: the mean over ``obs`` of ``|mu(o + d) - mu(o)|^2``, ``d`` the worst perturbation
        inside ``smoothness_radius`` found by signed-gradient ascent from a uniform start (``d`` held constant for
        the actor's gradient, as in SA-DDPG)."""
        radius = jnp.asarray(self.smoothness_radius, obs.dtype)
        clean = jax.lax.stop_gradient(self._mean_action(actor, obs))
        frozen = jax.lax.stop_gradient(actor)

        def gap(delta: jax.Array, params: VariableDict) -> jax.Array:
            return jnp.sum((self._mean_action(params, obs + delta) - clean) ** 2, axis=-1)

        delta = radius * jax.random.uniform(key, obs.shape, obs.dtype, -1.0, 1.0)
        for _ in range(self.smoothness_steps):
            grad = jax.grad(lambda d: jnp.sum(gap(d, frozen)))(delta)
            delta = jnp.clip(delta + 0.5 * radius * jnp.sign(grad), -radius, radius)
        return jnp.mean(gap(jax.lax.stop_gradient(delta), actor))

    @staticmethod
    def _value(q: jax.Array, twin: jax.Array) -> jax.Array:
        """Clipped double-Q while ``twin``, else the first critic alone."""
        return jnp.where(twin, jnp.min(q, axis=0), q[0])

    def update(
        self, agent: AgentState, batch: Transition, key: jax.Array, twin: jax.Array
    ) -> tuple[AgentState, dict[str, jax.Array]]:
        """One gradient step of the critics, the actor and the temperature on ``batch``."""
        new_agent, metrics, _ = self.update_with_input_gradient(agent, batch, key, twin, False)
        return new_agent, metrics

    def update_with_input_gradient(
        self,
        agent: AgentState,
        batch: Transition,
        key: jax.Array,
        twin: jax.Array,
        input_gradient: bool = True,
        critic_view: CriticView | None = None,
    ) -> tuple[AgentState, dict[str, jax.Array], tuple[jax.Array, jax.Array] | None]:
        """:meth:`update`, and with ``input_gradient`` the gradients of the critics' loss and of the actor's loss
        with respect to ``batch.obs`` (what carries the gradients of shared messages or embeddings back to their
        owners), else None. The encoder is left as it is: the trainer updates it from the gradients of every
        receiver. ``critic_view``: what the critic reads for an action the actor samples, where that action is
        part of the critic's observation too (the vertical critic's combination); None: the observation as it is."""
        config = self.config
        target_key, actor_key = jax.random.split(key)
        smooth_key = jax.random.fold_in(key, 2)  # a stream of its own: the other keys stay as they were
        alpha = jnp.exp(agent.log_alpha)

        next_action, next_log_prob = self._policy(agent.actor, batch.next_obs, target_key)
        next_seen = batch.next_obs if critic_view is None else critic_view.next(batch.next_obs, next_action)
        next_q = self._value(self.critic_output(agent.target_critic, next_seen, next_action), twin)
        target = batch.reward + config.gamma * (1.0 - batch.done) * (next_q - alpha * next_log_prob)
        target = jax.lax.stop_gradient(target)

        argnums = (0, 1) if input_gradient else 0

        def critic_loss(critic, obs):
            q = self.critic_output(critic, obs, batch.action)
            errors = jnp.mean((q - target) ** 2, axis=-1)
            return jnp.where(twin, errors[0] + errors[1], errors[0]), jnp.mean(q[0])

        (c_loss, q_mean), c_grads = jax.value_and_grad(critic_loss, argnums, has_aux=True)(agent.critic, batch.obs)
        c_grad, c_obs_grad = c_grads if input_gradient else (c_grads, None)
        c_updates, critic_opt = self.optimizer.update(c_grad, agent.critic_opt, agent.critic)
        critic = optax.apply_updates(agent.critic, c_updates)

        def actor_loss(actor, obs):
            action, log_prob = self._policy(actor, obs, actor_key)
            seen = obs if critic_view is None else critic_view.current(obs, action)
            q = self._value(self.critic_output(critic, seen, action), twin)
            loss = jnp.mean(alpha * log_prob - q)
            if self.smoothness_radius is not None:
                loss = loss + self.smoothness_weight * self.sensitivity(actor, obs, smooth_key)
            return loss, log_prob

        (a_loss, log_prob), a_grads = jax.value_and_grad(actor_loss, argnums, has_aux=True)(agent.actor, batch.obs)
        a_grad, a_obs_grad = a_grads if input_gradient else (a_grads, None)
        a_updates, actor_opt = self.optimizer.update(a_grad, agent.actor_opt, agent.actor)
        actor = optax.apply_updates(agent.actor, a_updates)

        target_entropy = -float(self.action_size)

        def alpha_loss(log_alpha):
            return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))

        al_loss, al_grad = jax.value_and_grad(alpha_loss)(agent.log_alpha)
        al_updates, alpha_opt = self.optimizer.update(al_grad, agent.alpha_opt, agent.log_alpha)
        log_alpha = optax.apply_updates(agent.log_alpha, al_updates)

        target_critic = optax.incremental_update(critic, agent.target_critic, config.tau)
        new_agent = agent.replace(
            actor=actor,
            critic=critic,
            target_critic=target_critic,
            log_alpha=log_alpha,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            alpha_opt=alpha_opt,
        )
        metrics = {
            "critic_loss": c_loss,
            "actor_loss": a_loss,
            "alpha_loss": al_loss,
            "alpha": alpha,
            "q_mean": q_mean,
            "entropy": -jnp.mean(log_prob),
        }
        obs_grads = None if c_obs_grad is None or a_obs_grad is None else (c_obs_grad, a_obs_grad)
        return new_agent, metrics, obs_grads


__all__ = ["SAC", "AgentState", "CriticView", "SACConfig"]
