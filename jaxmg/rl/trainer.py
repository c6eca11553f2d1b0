"""The collect + update loop of SAC, decentralized SAC and FedSAC, ``jit``-compiled end to end.

One *iteration* steps all ``n_envs`` environments once (one env-step each), writes the transitions to the
replay buffer, and takes ``updates_per_iteration`` gradient steps of every agent (``vmap`` over the agent
axis). The update-to-data ratio is therefore ``updates_per_iteration / n_envs`` gradient steps per
env-step: with many environments the loop is bound by gradient steps (~200 per second for three agents on
two CPU cores), so a few updates per iteration keep both the physics and the learners busy.

Two independent choices make a method. ``learners``: ``per_agent`` (one learner per microgrid, on its own
observations, action and reward) or ``central`` (one learner, all observations, all actions, the global
reward: the privacy-violating upper reference). ``aggregator``: how the per-agent critics and target
critics are combined after ``fed_start`` updates and every ``fed_every`` updates, by name from
``jaxmg.rl.aggregators.AGGREGATORS``. Clipped double-Q is used for the first ``twin_fraction`` of the
updates and one critic afterwards. ``MODES`` names the paper's three methods as such choices.
"""

from __future__ import annotations

import dataclasses
import functools
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from jaxmg.env.actions import ConsensusBase
from jaxmg.env.adversary import load_attack_budgets
from jaxmg.env.config import CONFIG_FILE
from jaxmg.env.controllers import microgrid_adjacency
from jaxmg.env.environment import ACTION_MODES, EnvParams, EnvState, Faults, MicrogridEnv, faults_in_axes, make
from jaxmg.env.training import TrainingDistribution, load_training_distribution
from jaxmg.errors import RunError
from jaxmg.grid.case import Case
from jaxmg.rl import message_privacy, options, privacy
from jaxmg.rl import poisoning as poisonings
from jaxmg.rl.adversarial_training import (
    ADVERSARY_STREAM,
    AdversarySettings,
    TrainingAdversary,
    initial_adversary,
    searched_adversary,
    started_episodes,
)
from jaxmg.rl.aggregation import CriticTransform, aggregation_round
from jaxmg.rl.aggregators import AGGREGATORS, aggregation_chain, check_learners, is_aggregation_step, round_key
from jaxmg.rl.messages import LISTENING, MessageChannel, base_over, draw_delivery, graph_array, message_readings
from jaxmg.rl.normalization import RunningStats, fixed_stats, init_stats, normalize, update_stats
from jaxmg.rl.options import ConfigError, option
from jaxmg.rl.replay import ReplayBuffer, Transition, add, init_buffer, sample
from jaxmg.rl.sac import SAC, AgentState, CriticView, SACConfig
from jaxmg.rl.vertical import VERTICAL_RULES, combine

LEARNERS = ("per_agent", "central")
# "running": a running mean and variance (the paper's); "band": V / V_ss - 1 in units of the band, fixed.
OBSERVATION_SCALINGS = ("running", "band")
# The paper's methods. Decentralized and centralized SAC are plain SAC: clipped double-Q throughout.
MODES: dict[str, dict[str, Any]] = {
    "fed": {"learners": "per_agent", "aggregator": "mean", "twin_fraction": 0.5},
    "decentralized": {"learners": "per_agent", "aggregator": "none", "twin_fraction": 1.0},
    "centralized": {"learners": "central", "aggregator": "none", "twin_fraction": 1.0},
}
# What the agents face and how they see it, orthogonal to the method: one TOML file of TrainConfig fields per
# preset in PRESET_FOLDER (robust.toml, paper.toml), the file's comments saying why.
PRESET_FOLDER = Path(__file__).resolve().parent / "presets"
PRESETS: dict[str, dict[str, Any]] = {
    path.stem: tomllib.loads(path.read_text()) for path in sorted(PRESET_FOLDER.glob("*.toml"))
}


class SolveFailureError(RunError):
    """Too many of the environment's solves did not converge for the training to mean anything."""


@dataclass(frozen=True)
class TrainConfig:
    """One training run's method, environment and learning settings.

    Every field but ``sac`` is an option declared with :func:`jaxmg.rl.options.option`: its help, bounds and
    choices make ``train.fedsac``'s flags, the keys of a preset file and the checks of ``__post_init__``.
    """

    learners: str = option(
        "per_agent", help="one learner per microgrid, or one central learner", group="method", choices=LEARNERS
    )
    aggregator: str = option(
        "mean", help="how the per-agent critics are combined", group="method", choices=tuple(AGGREGATORS)
    )
    n_envs: int = option(256, help="environments stepped together", group="run", low=1)
    total_env_steps: int = option(
        1_000_000, help="env-steps over all environments", group="run", flag="total-steps", low=1
    )
    updates_per_iteration: int = option(4, help="gradient steps of every agent per iteration", group="run", low=1)
    random_env_steps: int = option(
        10_240, help="env-steps of uniform random actions before any update", group="run", flag="random-steps", low=0
    )
    buffer_size: int = option(1_000_000, help="replay buffer slots (at most the run's env-steps)", group="SAC", low=1)
    fed_start: int = option(100, help="updates before the first aggregation", group="method", low=0)
    fed_every: int = option(10, help="updates between aggregations", group="method", low=1)
    twin_fraction: float = option(
        0.5, help="share of the updates with clipped double-Q (one critic afterwards)", group="method", low=0, high=1
    )
    # Networked MARL's neighbourhood reward: an owner learns what its correction does to its neighbours' buses
    # too, which a per-owner reward never charges it for. The neighbours send their reward, one scalar per step, over
    # the communication graph; their readings stay theirs.
    neighbour_reward: float = option(
        0.0,
        help="share of the neighbours' mean reward in each owner's training reward (0: its own alone, the paper's)",
        group="method",
        low=0,
        high=1,
    )
    max_nonconverged_fraction: float = option(
        0.01,
        help="share of failed solves in a logged chunk that stops training",
        group="run",
        flag="max-nonconverged",
        low=0,
        high=1,
    )
    action_mode: str = option(
        "absolute", help="absolute corrections or increments of them", group="environment", choices=ACTION_MODES
    )
    # A residual on classical control: the owners' own distributed secondary control (jaxmg.env.actions'
    # consensus base controller) moves each held correction, and the learned increment moves it further.
    consensus_base_gain: float = option(
        0.0,
        help="error gain k of a consensus base controller under the learned increments (with the coupling 0: none)",
        group="environment",
        low=0,
    )
    consensus_base_coupling: float = option(
        0.0,
        help="consensus gain c of that controller, towards the neighbours' last corrections (with k 0: none)",
        group="environment",
        low=0,
    )
    consensus_base_late_share: float = option(
        1.0,
        help="share of that coupling for a neighbour's correction heard late (1: the full coupling)",
        group="environment",
        low=0,
        high=1,
    )
    consensus_base_hold_lost: bool = option(
        False,
        help="that controller holds a neighbour's last correction heard when one is lost, coupled at the late "
        "share (off: a lost one drops out of its consensus term)",
        group="environment",
    )
    consensus_base_dead_band: float = option(
        0.0,
        help="pu of V / V_ss: the learned increment is 0 while an owner's GFM-bus error read is within it, where "
        "that controller alone moves the correction (0: the increment always acts)",
        group="environment",
        low=0,
        high=0.5,
    )
    consensus_base_readback_gain: float = option(
        0.0,
        help="error gain of that controller while an owner's GFM reads back another correction than the one it "
        "sent last (its own set-point link late or lossy); 0: the error gain k always",
        group="environment",
        low=0,
    )
    consensus_base_faulty_links: bool = option(
        False,
        help="in training: that controller hears its neighbours' corrections over the messages' training links "
        "(lost and late as --message-loss and --message-late say; deployed on healthy ones)",
        group="environment",
    )
    observation_scaling: str = option(
        "running",
        help="running mean and variance, or V / V_ss - 1 in units of the band",
        group="environment",
        choices=OBSERVATION_SCALINGS,
    )
    reward_margin: float = option(
        0.0,
        help="pu by which the training reward's band is narrower (needs a tracking weight other than the voltage "
        "weight: at it no band enters the reward)",
        group="environment",
        low=0,
        below=0.01,
    )
    tracking_weight: float = option(
        0.0, help="per pu: the training reward's penalty on deviations inside the band", group="environment", low=0
    )
    # Hidden, with incremental actions, the policy can only move the correction as a function of the voltages: an
    # integral controller with a learnt, nonlinear gain, which cannot jump to a level and stop there.
    actor_sees_correction: bool = option(
        True, help="whether the actor observes its previous correction (the critics always do)", group="environment"
    )
    observation_history: int = option(1, help="voltage readings per observation", group="environment", low=1)
    randomize: bool = option(
        False, help="train on the case's training families and fault ranges (jaxmg.env.training)", group="environment"
    )
    benign_episodes: bool = option(
        False,
        help="when randomized, also the unattacked episodes and benign events of [training_events]",
        group="environment",
    )
    # The alarm acts once the agents are deployed (evaluation, the suite, validation, the GridLAB-D replay:
    # ``Trainer.deployed_env``); training always sees every correction act.
    arming_level: float = option(
        0.0,
        help="pu: the owners' voltage alarm the trained agents are deployed behind (0: always armed)",
        group="environment",
        low=0,
        below=0.01,
    )
    # Adversarial training: the smoothness regulariser of SA-DDPG, the worst perturbation of every reading found
    # by PGD on every batch inside the jitted loop (jaxmg.rl.sac.SAC.sensitivity). Needs the band scaling (a fixed
    # unit per reading).
    adversarial_sensor_pu: float = option(
        0.0,
        help="pu: adversarial training against false data of this size on every reading (0: off)",
        group="robustness",
        flag="adversarial-sensor",
        low=0,
        below=0.01,
    )
    adversarial_weight: float = option(
        1.0, help="weight of that penalty against the actor's SAC loss", group="robustness", low=0
    )
    poisoning: str = option(
        "none",
        help="what a compromised owner sends to every aggregation in place of its critic (jaxmg.rl.poisoning)",
        group="robustness",
        choices=poisonings.POISONINGS,
    )
    poisoned_owner: int = option(0, help="the compromised owner's index", group="robustness", low=0)
    dp_clip_norm: float = option(
        0.0,
        help="differential privacy (jaxmg.rl.privacy): every owner's critic update clipped to this L2 norm (0: off)",
        group="privacy",
        low=0,
    )
    dp_noise_multiplier: float = option(
        0.0, help="Gaussian noise on the sum of the clipped updates, in units of the clip norm", group="privacy", low=0
    )
    # Learned messages between neighbouring owners (jaxmg.rl.messages), trained through the receivers' losses.
    message_size: int = option(
        0,
        help="entries of the message each owner sends its neighbours every interval (0: no messages)",
        group="messages",
        low=0,
    )
    message_loss: float = option(
        0.25, help="in training: probability that a message is lost", group="messages", low=0, below=1
    )
    message_late: float = option(
        0.25,
        help="in training: probability that a sender's messages arrive one interval late",
        group="messages",
        low=0,
        high=1,
    )
    message_listening: str = option(
        "mean",
        help="how an owner combines its neighbours' messages: their mean, or the median with a silent vote "
        "(robust to one lying neighbour)",
        group="messages",
        choices=tuple(LISTENING),
    )
    message_dp_clip_norm: float = option(
        0.0,
        help="differential privacy of the messages (jaxmg.rl.message_privacy): each clipped to this L2 norm (0: off)",
        group="messages",
        low=0,
    )
    message_dp_noise_multiplier: float = option(
        0.0,
        help="Gaussian noise on every message sent, in units of its sensitivity (twice the clip norm)",
        group="messages",
        low=0,
    )
    # The vertical critic (jaxmg.rl.vertical): the critics read the combination of every owner's embedding.
    vertical_embedding: int = option(
        0,
        help="entries of the embedding of its observation and action that each owner's encoder gives the vertical "
        "critic (0: every critic reads its own owner alone)",
        group="vertical critic",
        low=0,
    )
    vertical_rule: str = option(
        "mean",
        help="how the owners' embeddings are combined, a rule of the aggregation registry",
        group="vertical critic",
        choices=VERTICAL_RULES,
    )
    # Adversarial training against whole-episode attacks (jaxmg.rl.adversarial_training): some environments'
    # episodes carry the worst attacks within a budget of the case, searched against the current policy.
    adversarial_attacks: str = option(
        "",
        help="a budget of the case's [attack_budgets]: a share of the training episodes carry its worst attacks, "
        "searched against the current policy by gradient through the grid ('': off)",
        group="robustness",
    )
    adversarial_share: float = option(
        0.25, help="the share of the environments whose episodes carry them", group="robustness", above=0, below=1
    )
    adversarial_every: int = option(
        50, help="iterations between the adversary's searches against the current policy", group="robustness", low=1
    )
    # Ten steps: the search's step sizes (jaxmg.env.adversary) then add up to more than a box, so false data on
    # the meters, which starts at zero, can reach its bound.
    adversarial_steps: int = option(
        10, help="projected signed-gradient steps of each search", group="robustness", low=1
    )
    # An actor whose correction cannot rise with any voltage reading (jaxmg.rl.networks.Actor): false data of
    # +-b on the readings carries where an owner settles by at most b, as it carries an integral controller.
    monotone_actor: bool = option(
        False,
        help="an actor whose correction never rises with a voltage reading: false data of +-b moves where it "
        "settles by at most b",
        group="robustness",
    )
    sac: SACConfig = field(default_factory=SACConfig)

    def __post_init__(self):
        options.check(self)
        if self.vertical_embedding > 0 and self.learners != "per_agent":
            raise ConfigError(lambda name: f"{name('vertical_embedding')} needs per-agent learners (owners' critics)")
        if self.vertical_embedding > 0 and self.message_size > 0:
            raise ConfigError(
                lambda name: (
                    f"{name('vertical_embedding')} and {name('message_size')} together: not yet (one or the other)"
                )
            )
        self._check_consensus_base()
        if self.message_dp_clip_norm > 0 and self.message_size == 0:
            raise ConfigError(lambda name: f"{name('message_dp_clip_norm')} needs {name('message_size')} (messages)")
        if self.message_dp_noise_multiplier > 0 and not self.message_dp_clip_norm > 0:
            raise ConfigError(
                lambda name: (
                    f"{name('message_dp_noise_multiplier')} needs a {name('message_dp_clip_norm')} "
                    "(the noise is a multiple of it)"
                )
            )
        if self.message_size > 0 and self.learners != "per_agent":
            raise ConfigError(lambda name: f"{name('message_size')} needs per-agent learners (owners that talk)")
        if self.message_size > 0 and self.observation_history < 2 + int(self.message_late > 0):
            raise ConfigError(
                lambda name: (
                    f"{name('message_size')} needs {name('observation_history')} of at least "
                    f"{2 + int(self.message_late > 0)} (a message encodes a reading one interval old, "
                    f"two when late), got {self.observation_history}"
                )
            )
        if self.adversarial_sensor_pu > 0 and self.observation_scaling != "band":
            raise ConfigError(
                lambda name: (
                    f"{name('adversarial_sensor_pu')} needs {name('observation_scaling')} 'band' "
                    "(a fixed unit per reading)"
                )
            )
        if self.total_env_steps < self.n_envs:
            raise ConfigError(
                lambda name: (
                    f"{name('total_env_steps')} {self.total_env_steps}: less than one step of the "
                    f"{name('n_envs')} {self.n_envs} environments"
                )
            )
        if self.poisoning != "none" and (self.learners != "per_agent" or self.aggregator == "none"):
            raise ConfigError(lambda name: "a poisoning needs per-agent learners whose critics are aggregated")
        if self.dp_noise_multiplier > 0 and not self.dp_clip_norm > 0:
            raise ConfigError(
                lambda name: (
                    f"{name('dp_noise_multiplier')} needs a {name('dp_clip_norm')} (the noise is a multiple of it)"
                )
            )
        if self.dp_clip_norm > 0 and (self.learners != "per_agent" or self.aggregator not in privacy.DP_AGGREGATORS):
            raise ConfigError(
                lambda name: (
                    f"{name('dp_clip_norm')} needs per-agent learners and a mean "
                    f"({', '.join(sorted(privacy.DP_AGGREGATORS))}), got aggregator {self.aggregator!r}"
                )
            )

    def _check_consensus_base(self) -> None:
        """One line for a consensus base the rest of the config cannot carry, or a base option without a base."""
        if self.has_consensus_base and self.action_mode != "incremental":
            raise ConfigError(
                lambda name: (
                    f"{name('consensus_base_gain')} and {name('consensus_base_coupling')} need "
                    f"{name('action_mode')} 'incremental' (the base controller moves the correction an owner "
                    f"holds), got {self.action_mode!r}"
                )
            )
        if self.has_consensus_base and self.learners != "per_agent":
            raise ConfigError(lambda name: f"{name('consensus_base_gain')} needs per-agent learners (the owners')")
        given = [
            field_name
            for field_name, is_set in (
                ("consensus_base_late_share", self.consensus_base_late_share != 1.0),
                ("consensus_base_hold_lost", self.consensus_base_hold_lost),
                ("consensus_base_dead_band", self.consensus_base_dead_band > 0),
                ("consensus_base_readback_gain", self.consensus_base_readback_gain > 0),
                ("consensus_base_faulty_links", self.consensus_base_faulty_links),
            )
            if is_set
        ]
        if given and not self.has_consensus_base:
            raise ConfigError(
                lambda name: (
                    f"{name(given[0])} needs a consensus base "
                    f"({name('consensus_base_gain')} or {name('consensus_base_coupling')})"
                )
            )

    @property
    def has_consensus_base(self) -> bool:
        """Whether the owners run a consensus base controller under their increments."""
        return self.consensus_base_gain > 0 or self.consensus_base_coupling > 0

    @property
    def exploring_iterations(self) -> int:
        """The first iterations, of uniform random actions and no updates (``random_env_steps``)."""
        return min(self.iterations, -(-self.random_env_steps // self.n_envs))

    @property
    def learning_updates(self) -> int:
        """The updates the run makes: ``updates_per_iteration`` in every iteration after the exploring ones."""
        return (self.iterations - self.exploring_iterations) * self.updates_per_iteration

    @property
    def aggregation_rounds(self) -> int:
        """How many aggregations the run makes (the rounds a privacy budget counts)."""
        return privacy.aggregation_rounds(self.learning_updates, self.fed_start, self.fed_every)

    @property
    def iterations(self) -> int:
        return self.total_env_steps // self.n_envs

    @property
    def buffer_capacity(self) -> int:
        """The replay buffer's slots: ``buffer_size``, at most the run's env-steps (at least one iteration's)."""
        return min(self.buffer_size, max(self.total_env_steps, self.n_envs))

    @property
    def release_schedule(self) -> message_privacy.ReleaseSchedule:
        """How often the run releases a reading in its messages (what the messages' privacy accounting needs)."""
        return message_privacy.ReleaseSchedule(
            n_envs=self.n_envs,
            exploring_iterations=self.exploring_iterations,
            iterations=self.iterations,
            updates_per_iteration=self.updates_per_iteration,
            batch_size=self.sac.batch_size,
            capacity=self.buffer_capacity,
        )

    @property
    def total_updates(self) -> int:
        return self.iterations * self.updates_per_iteration


class TrainState(struct.PyTreeNode):
    agents: AgentState  # stacked on a leading learner axis
    buffer: ReplayBuffer
    stats: RunningStats
    env_state: EnvState  # batched over n_envs
    env_faults: Faults  # batched over n_envs: each running episode's faults (all off unless randomised)
    obs: jax.Array  # (n_envs, n_env_agents, obs)
    key: jax.Array
    iteration: jax.Array  # int32
    updates: jax.Array  # int32
    episode_return: jax.Array  # (n_envs, n_learners) return of the running episodes
    aggregation: Any  # the aggregation chain's state (``Trainer.aggregation``; no leaves for a stateless chain)
    adversary: TrainingAdversary | None = None  # the training adversary's attacks (None without adversarial_attacks)


class SteppedEnvironments(struct.PyTreeNode):
    """One step of every environment (``Trainer.step_environments``), leading axis n_envs."""

    next_obs: jax.Array  # the observations the step ended in (before any reset)
    obs: jax.Array  # the observations to act on next: next_obs, or the new episode's first where one ended
    env_state: EnvState
    env_faults: Faults
    adversary: TrainingAdversary | None  # with the attacks the new episodes carry
    reward: jax.Array  # (n_envs, n_agents)
    terminated: jax.Array
    done: jax.Array  # terminated or truncated
    info: dict


class IterationMetrics(struct.PyTreeNode):
    finished_return: jax.Array  # (n_learners,) sum of the returns of the episodes that ended
    finished_episodes: jax.Array  # () how many episodes ended
    critic_loss: jax.Array  # (n_learners,)
    actor_loss: jax.Array
    alpha: jax.Array
    entropy: jax.Array
    nonconverged: jax.Array  # () how many environment steps ended in a solve that did not converge


def nonconverged_share(metrics: IterationMetrics, n_envs: int) -> float:
    """The share of the solves of a chunk of iterations (``metrics`` stacked over them) that failed."""
    failed = np.asarray(metrics.nonconverged)
    return float(failed.sum()) / (failed.size * n_envs)


class NonFiniteLearningError(RunError):
    """A learner's losses or temperature stopped being finite: nothing it learns from then on means anything."""


def check_finite(metrics: IterationMetrics, iteration: int, names: Sequence[str]) -> None:
    """Raise ``NonFiniteLearningError`` when a chunk of iterations (``metrics`` stacked over them, ending at
    ``iteration``) holds a loss or a temperature that is not finite, naming the first iteration and learner
    (``names``) where it happened."""
    chunk = np.asarray(metrics.critic_loss).shape[0]
    for quantity in ("critic_loss", "actor_loss", "alpha"):
        bad = ~np.isfinite(np.asarray(getattr(metrics, quantity)))
        if bad.any():
            step, learner = (int(i) for i in np.argwhere(bad)[0])
            raise NonFiniteLearningError(
                f"iteration {iteration - chunk + step + 1}: the {quantity.replace('_', ' ')} of {names[learner]} is "
                "not finite; training stopped there (the checkpoints before it are kept)"
            )


def check_solves(share: float, config: TrainConfig, iteration: int) -> None:
    """Raise ``SolveFailureError`` when a chunk's share of failed solves is past the config's threshold.

    A failed solve ends its episode with the last good voltages, so a few are harmless; many mean the
    agents learn from a grid that the model no longer describes.
    """
    if share > config.max_nonconverged_fraction:
        raise SolveFailureError(
            f"iteration {iteration}: {share:.2%} of the solves did not converge in the last chunk, more than "
            f"max_nonconverged_fraction {config.max_nonconverged_fraction:.2%}"
        )


@dataclass(frozen=True)
class Trainer:
    """The training loop of one method. ``training`` is the case's training distribution, which a
    ``randomize`` config needs (``make_trainer`` builds both from a case)."""

    env: MicrogridEnv
    config: TrainConfig
    training: TrainingDistribution | None = None
    # Who hears whom when the owners send messages or rewards (``communication_graph[i][j]``: receiver i, sender
    # j); the case's communication graph, which ``make_trainer`` reads.
    communication_graph: tuple[tuple[float, ...], ...] | None = None
    # The adversary of ``config.adversarial_attacks``: its budget, read from the case by ``make_trainer``.
    adversary: AdversarySettings | None = None

    def __post_init__(self):
        if bool(self.config.adversarial_attacks) != (self.adversary is not None):
            raise ValueError("config.adversarial_attacks needs its case's budget, and only it (use make_trainer)")
        if (self.messaging or self.config.neighbour_reward > 0) and self.communication_graph is None:
            raise ValueError("a config with messages or neighbour rewards needs the owners' communication graph")
        if self.config.neighbour_reward > 0 and self.centralized:
            raise ValueError("neighbour_reward is for per-owner learners: a central learner has every reward")
        if self.config.randomize and self.training is None:
            raise ValueError("a randomize config needs the case's training distribution (use make_trainer)")
        if self.config.observation_history != self.env.config.observation_history:
            raise ValueError("the config's observation_history is not the env's (use make_trainer)")
        if self.env.config.arming_level != 0.0:
            raise ValueError("the training env must be always armed: config.arming_level is for deployed_env")
        check_learners(self.config.aggregator, self.n_learners)
        if self.config.poisoning != "none" and self.config.poisoned_owner >= self.n_learners:
            raise ValueError(f"poisoned_owner {self.config.poisoned_owner}: there are {self.n_learners} owners")
        if self.config.action_mode != self.env.config.action_mode:
            raise ValueError(
                f"the config's action_mode {self.config.action_mode!r} is not the env's {self.env.config.action_mode!r}"
            )

    @property
    def deployed_env(self) -> MicrogridEnv:
        """The environment the trained agents are judged and deployed in: the training one, behind the owners'
        voltage alarm at ``config.arming_level``, with its consensus base (if any) on healthy links (a command
        that judges them over faulty ones says so: :func:`jaxmg.runs.trained.on_message_links`)."""
        env = self.env.with_arming_level(self.config.arming_level)
        base = env.config.consensus_base
        if base is None or not base.faulty:
            return env
        healthy = base_over(base, MessageChannel.healthy())
        return dataclasses.replace(env, config=dataclasses.replace(env.config, consensus_base=healthy))

    @property
    def centralized(self) -> bool:
        return self.config.learners == "central"

    @property
    def n_learners(self) -> int:
        return 1 if self.centralized else self.env.n_agents

    @property
    def learner_names(self) -> tuple[str, ...]:
        """The learners' names in logs and errors: the microgrids', or ``central``."""
        return ("central",) if self.centralized else tuple(self.env.microgrid_names)

    @property
    def messaging(self) -> bool:
        """Whether the owners send each other learned messages (``config.message_size``)."""
        return self.config.message_size > 0

    @property
    def vertical(self) -> bool:
        """Whether the critics read the owners' combined embeddings (``config.vertical_embedding``)."""
        return self.config.vertical_embedding > 0

    @property
    def combined_size(self) -> int:
        """The entries a learner's observation gains from the vertical critic's combination (the actor hides them)."""
        return self.config.vertical_embedding

    @property
    def heard_size(self) -> int:
        """The entries an owner's observation gains from what it hears: the mean message and the share that came."""
        return self.config.message_size + 1 if self.messaging else 0

    @property
    def training_channel(self) -> MessageChannel:
        """The message links the agents train with: lost and late as the config says."""
        return MessageChannel.of(self.config.message_loss, self.config.message_late)

    def hear(
        self,
        encoders: Any,
        obs: jax.Array,
        key: jax.Array,
        channel: MessageChannel,
        forged: tuple[int, jax.Array] | None = None,
    ) -> jax.Array:
        """Every owner's normalised observation (..., n_agents, obs) with what it hears appended: its neighbours'
        messages about their earlier readings, encoded by ``encoders`` (stacked per owner), clipped and noised
        when the config makes them private, delivered through ``channel`` with draws from ``key`` and combined by
        the config's listening rule. ``forged``, ``(owner, message (size,))``: that owner is compromised and
        sends the message given in place of its own. Without messages, ``obs`` itself."""
        if not self.messaging or self.communication_graph is None:
            return obs
        age, arrived = draw_delivery(key, channel, obs.shape[:-1])
        readings = message_readings(obs, self.env.observed_phases_per_agent, age)
        messages = jax.vmap(self.sac.encode, in_axes=(0, -2), out_axes=-2)(encoders, readings)
        if self.config.message_dp_clip_norm > 0:
            messages = message_privacy.privatize(
                messages,
                jax.random.fold_in(key, 11),
                self.config.message_dp_clip_norm,
                self.config.message_dp_noise_multiplier,
            )
        if forged is not None:
            liar, message = forged
            messages = messages.at[..., liar, :].set(jnp.broadcast_to(message, messages[..., liar, :].shape))
        listen = LISTENING[self.config.message_listening]
        return jnp.concatenate([obs, listen(messages, graph_array(self.communication_graph), arrived)], axis=-1)

    def without_combination(self, obs: jax.Array) -> jax.Array:
        """``obs`` (..., obs) with the vertical critic's combination as zeros, the actors' view (without the
        vertical critic: ``obs`` itself)."""
        if not self.vertical:
            return obs
        return jnp.concatenate([obs, jnp.zeros((*obs.shape[:-1], self.combined_size), obs.dtype)], axis=-1)

    def embeddings(self, encoders: Any, obs: jax.Array, action: jax.Array) -> jax.Array:
        """(..., n_agents, size) every owner's embedding of its observation (..., n_agents, obs) and action."""
        inputs = jnp.concatenate([obs, action], axis=-1)
        return jax.vmap(self.sac.encode, in_axes=(0, -2), out_axes=-2)(encoders, inputs)

    def with_combination(self, encoders: Any, obs: jax.Array, action: jax.Array, key: jax.Array) -> jax.Array:
        """Every owner's ``obs`` (..., n_agents, obs) with the combination of the owners' embeddings appended."""
        combined = combine(self.config.vertical_rule, self.embeddings(encoders, obs, action), key)
        combined = jnp.broadcast_to(combined[..., None, :], (*obs.shape[:-1], self.combined_size))
        return jnp.concatenate([obs, combined], axis=-1)

    @property
    def actor_mask(self) -> tuple[float, ...] | None:
        """The SAC actor's input mask of one learner (None: it sees its whole observation)."""
        env = self.env
        hides_correction = not self.config.actor_sees_correction and env.config.observe_previous_action
        if not hides_correction and not self.vertical:
            return None
        return self.per_learner_entry(readings=1.0, correction=0.0 if hides_correction else 1.0, heard=1.0)

    def per_learner_entry(
        self, readings: float, correction: float = 0.0, heard: float = 0.0, combined: float = 0.0
    ) -> tuple[float, ...]:
        """One value per entry of a learner's observation, laid out as the observation is: ``readings`` for each
        voltage reading, ``correction`` for the previous correction (where observed), ``heard`` for each entry
        of what it hears and ``combined`` for each of the vertical critic's combination; repeated for every
        agent a centralized learner sees."""
        env = self.env
        agent = (
            [readings] * env.observed_voltage_width
            + [correction] * int(env.config.observe_previous_action)
            + [heard] * self.heard_size
            + [combined] * self.combined_size
        )
        return tuple(agent * (env.n_agents if self.centralized else 1))

    @property
    def monotone_mask(self) -> tuple[float, ...] | None:
        """1 per learner observation entry the monotone actor's correction must not rise with (every voltage
        reading), 0 per other entry; None without ``monotone_actor``."""
        return self.per_learner_entry(readings=1.0) if self.config.monotone_actor else None

    @property
    def smoothness_radius(self) -> tuple[float, ...] | None:
        """The adversarial radius per normalised entry of one learner's observation (None: off): the readings'
        ``adversarial_sensor_pu`` in units of the band, 0 for the previous correction (the owner's own memory)."""
        env, radius = self.env, self.config.adversarial_sensor_pu
        if radius <= 0:
            return None
        return self.per_learner_entry(readings=radius / env.config.band)

    @functools.cached_property
    def aggregation(self) -> CriticTransform:
        """The config's aggregation chain (``jaxmg.rl.aggregators.aggregation_chain``) over the critic and the
        target critic; a stale owner replays SAC's initial critics."""
        return aggregation_chain(self.config, lambda: poisonings.stale_critics(self.sac.init))

    @property
    def sac(self) -> SAC:
        env = self.env
        size = (
            (env.n_agents * env.observation_size, env.n_agents)
            if self.centralized
            else (
                env.observation_size + self.heard_size + self.combined_size,
                env.action_size,
            )
        )
        return SAC(
            self.config.sac,
            *size,
            self.actor_mask,
            smoothness_radius=self.smoothness_radius,
            smoothness_weight=self.config.adversarial_weight,
            message_size=self.config.message_size,
            message_reading_width=env.observed_phases_per_agent,
            embedding_size=self.config.vertical_embedding,
            embedding_input_width=env.observation_size + env.action_size,
            monotone_mask=self.monotone_mask,
        )

    # --- views between the environment's agents and the learners ---

    def learner_obs(self, obs: jax.Array) -> jax.Array:
        """(..., n_agents, obs) -> (..., n_learners, learner obs)."""
        return obs.reshape(*obs.shape[:-2], 1, -1) if self.centralized else obs

    def env_action(self, action: jax.Array) -> jax.Array:
        """(..., n_learners, learner action) -> (..., n_agents)."""
        return action.reshape(*action.shape[:-2], self.env.n_agents)

    def learner_reward(self, reward: jax.Array) -> jax.Array:
        """(..., n_agents) environment rewards -> (..., n_learners) training rewards: the sum for a central
        learner; for each owner, ``1 - neighbour_reward`` of its own and ``neighbour_reward`` of the mean of the
        rewards its neighbours send (its own where it has none), so that the reward keeps its scale."""
        if self.centralized:
            return jnp.sum(reward, axis=-1, keepdims=True)
        graph = self.communication_graph  # present with a weight (checked at construction)
        share = self.config.neighbour_reward
        if share > 0 and graph is not None:
            weights = graph_array(graph).astype(reward.dtype)  # receiver i, sender j
            heard_from = jnp.sum(weights, axis=-1)
            neighbours = (reward @ weights.T) / jnp.maximum(heard_from, 1.0)  # their mean
            # An owner nobody talks to keeps its own reward.
            return jnp.where(heard_from > 0, (1 - share) * reward + share * neighbours, reward)
        return reward

    def policy_action(
        self,
        agents: AgentState,
        stats: RunningStats,
        obs: jax.Array,
        key: jax.Array,
        deterministic: bool = False,
        channel: MessageChannel | None = None,
        forged: tuple[int, jax.Array] | None = None,
    ) -> jax.Array:
        """Actions (n_envs, n_agents) of every learner for a batch of env observations; with messages, each owner
        hears its neighbours through ``channel`` (None: healthy links), a compromised one's ``forged`` message
        in place of its own (:meth:`hear`)."""
        learner_obs = normalize(stats, self.learner_obs(obs))
        if self.messaging:
            channel = MessageChannel.healthy() if channel is None else channel
            learner_obs = self.hear(agents.encoder, learner_obs, jax.random.fold_in(key, 7), channel, forged)
        learner_obs = self.without_combination(learner_obs)
        keys = jax.random.split(key, self.n_learners)
        act = jax.vmap(lambda agent, o, k: self.sac.act(agent, o, k, deterministic), in_axes=(0, 1, 0), out_axes=1)
        return self.env_action(act(agents, learner_obs, keys))

    def episode_policy(self, agents: AgentState, stats: RunningStats, channel: MessageChannel | None = None):
        """The deterministic policy of ``agents`` for :func:`jaxmg.env.rollout.run_episode`, and its first carry.

        With messages the owners hear each other through ``channel`` (None: healthy links); the channel's draws
        and the messages' privacy noise come from a key the policy carries from step to step. Without, the carry
        is unused."""
        if not self.messaging:

            def policy(obs: jax.Array, carry: jax.Array):
                return self.policy_action(agents, stats, obs[None], jax.random.key(0), True)[0], carry

            return policy, jnp.zeros(())

        def policy_over_channel(obs: jax.Array, key: jax.Array):
            key, draw = jax.random.split(key)
            return self.policy_action(agents, stats, obs[None], draw, True, channel)[0], key

        return policy_over_channel, jax.random.key(0)

    # --- the training environment ---

    @property
    def training_distribution(self) -> TrainingDistribution:
        """The case's training distribution, which a config with ``randomize`` trains on."""
        if self.training is None:
            raise ValueError("the trainer has no training distribution: its config does not randomize")
        return self.training

    def training_params(self, params: EnvParams) -> EnvParams:
        """What the agents train on: with ``randomize`` the training attacks in place of the pool; the
        reward's band narrowed by ``reward_margin`` and its ``tracking_weight`` (the recovery rule keeps the
        case's band and the paper's reward)."""
        if self.config.randomize:
            params = self.training_distribution.params(params)
        tracking = jnp.asarray(self.config.tracking_weight, params.tracking_weight.dtype)
        return params.replace(band=params.band - self.config.reward_margin, tracking_weight=tracking)

    def draw_faults(self, key: jax.Array, params: EnvParams) -> Faults:
        """(n_envs,) episodes' faults: drawn from the training ranges, else the params' own for every env."""
        n = self.config.n_envs
        if self.config.randomize:
            keys = jax.random.split(key, n)
            faults = self.training_distribution.faults
            return jax.vmap(lambda k: faults.sample(k, self.env.n_agents, params.v_steady.dtype))(keys)
        return jax.tree_util.tree_map(lambda leaf: jnp.broadcast_to(leaf, (n, *leaf.shape)), params.faults)

    def batched_params(
        self, params: EnvParams, faults: Faults, adversary: TrainingAdversary | None = None
    ) -> tuple[EnvParams, EnvParams]:
        """``params`` carrying one row of faults per env (and with an ``adversary``, the attack sequences every
        running episode carries), and the ``in_axes`` that ``vmap`` needs for it."""
        if adversary is None:
            return params.replace(faults=faults), faults_in_axes(params)
        axes = faults_in_axes(params).replace(attack_sequences=jax.tree_util.tree_map(lambda _: 0, adversary.running))
        return params.replace(faults=faults, attack_sequences=adversary.running), axes

    def initial_stats(self, shape: tuple[int, ...], params: EnvParams) -> RunningStats:
        if self.config.observation_scaling == "running":
            return init_stats(shape)
        shift, scale = self.env.observation_reference(params)
        return fixed_stats(self.learner_obs(shift), self.learner_obs(scale))

    # --- init and one iteration ---

    def init(self, key: jax.Array, params: EnvParams) -> TrainState:
        config, sac = self.config, self.sac
        case_params, params = params, self.training_params(params)
        agent_key, reset_key, key = jax.random.split(key, 3)
        agents = jax.vmap(sac.init)(jax.random.split(agent_key, self.n_learners))
        env_faults = self.draw_faults(jax.random.fold_in(reset_key, 1), params)
        batched, axes = self.batched_params(params, env_faults)
        obs, env_state = jax.vmap(self.env.reset, in_axes=(0, axes))(
            jax.random.split(reset_key, config.n_envs), batched
        )
        learner = self.learner_obs(obs[0])
        example = Transition(
            obs=learner,
            action=jnp.zeros((self.n_learners, sac.action_size)),
            reward=jnp.zeros(self.n_learners),
            next_obs=learner,
            done=jnp.zeros(self.n_learners),
        )
        capacity = config.buffer_capacity
        state = TrainState(
            agents=agents,
            buffer=init_buffer(capacity, example),
            stats=self.initial_stats(learner.shape, case_params),
            env_state=env_state,
            env_faults=env_faults,
            obs=obs,
            key=key,
            iteration=jnp.int32(0),
            updates=jnp.int32(0),
            episode_return=jnp.zeros((config.n_envs, self.n_learners)),
            aggregation=self.aggregation.init((agents.critic, agents.target_critic)),
            adversary=None
            if self.adversary is None
            else initial_adversary(
                self.adversary, self.env, params, config.n_envs, jax.random.fold_in(reset_key, ADVERSARY_STREAM)
            ),
        )
        # Distinct buffers for every leaf (a target starts as its critic), so the state can be donated.
        return jax.tree_util.tree_map(jnp.copy, state)

    def aggregate(self, agents: AgentState, updates: jax.Array, aggregation: Any) -> tuple[AgentState, Any]:
        """The round after ``updates`` updates: every learner's critics replaced by the aggregate of what the
        learners send (``Trainer.aggregation``: a compromised owner's poisoning, the owners' clipping and noise for
        differential privacy, then the rule), and the chain's next state."""
        critics, aggregation = aggregation_round(
            self.aggregation, (agents.critic, agents.target_critic), aggregation, round_key(updates)
        )
        return agents.replace(critic=critics[0], target_critic=critics[1]), aggregation

    def step_environments(
        self,
        env_state: EnvState,
        env_faults: Faults,
        action: jax.Array,
        reset_key: jax.Array,
        params: EnvParams,
        adversary: TrainingAdversary | None = None,
    ) -> SteppedEnvironments:
        """Every environment stepped with ``action`` (n_envs, n_agents) on the training ``params``; those whose
        episode ended start the next one (its faults drawn first: the reset reads them; where the ``adversary``
        attacks, with its newest attack)."""
        config, env = self.config, self.env
        batched, axes = self.batched_params(params, env_faults, adversary)
        next_obs, env_state, reward, terminated, truncated, info = jax.vmap(env.step_env, in_axes=(0, 0, axes))(
            env_state, action, batched
        )
        done = terminated | truncated

        def select(reset, kept):
            mask = done.reshape(done.shape + (1,) * (kept.ndim - 1))
            return jnp.where(mask, reset, kept)

        new_faults = self.draw_faults(jax.random.fold_in(reset_key, 1), params)
        env_faults = jax.tree_util.tree_map(select, new_faults, env_faults)
        batched, axes = self.batched_params(params, env_faults)
        reset_obs, reset_state = jax.vmap(env.reset, in_axes=(0, axes))(
            jax.random.split(reset_key, config.n_envs), batched
        )
        if adversary is not None:
            assert self.adversary is not None  # the config's (__post_init__)
            adversary, scenario = started_episodes(self.adversary, adversary, done, reset_state.scenario)
            reset_state = reset_state.replace(scenario=scenario)
        return SteppedEnvironments(
            next_obs=next_obs,
            obs=select(reset_obs, next_obs),
            env_state=jax.tree_util.tree_map(select, reset_state, env_state),
            env_faults=env_faults,
            adversary=adversary,
            reward=reward,
            terminated=terminated,
            done=done,
            info=info,
        )

    def iterate(self, state: TrainState, params: EnvParams) -> tuple[TrainState, IterationMetrics]:
        config = self.config
        params = self.training_params(params)
        key, action_key, random_key, reset_key, update_key = jax.random.split(state.key, 5)
        policy = self.policy_action(state.agents, state.stats, state.obs, action_key, channel=self.training_channel)
        uniform = jax.random.uniform(random_key, policy.shape, minval=-1.0, maxval=1.0)
        exploring = state.iteration * config.n_envs < config.random_env_steps
        action = jnp.where(exploring, uniform, policy)

        adversary = self.refreshed_adversary(state, params, exploring, jax.random.fold_in(update_key, ADVERSARY_STREAM))
        stepped = self.step_environments(state.env_state, state.env_faults, action, reset_key, params, adversary)
        next_obs, reward, terminated, done = stepped.next_obs, stepped.reward, stepped.terminated, stepped.done

        learner_reward = self.learner_reward(reward)
        n_learners = self.n_learners
        transition = Transition(
            obs=self.learner_obs(state.obs),
            action=action.reshape(config.n_envs, n_learners, -1),
            reward=learner_reward,
            next_obs=self.learner_obs(next_obs),
            done=jnp.broadcast_to(terminated[:, None], (config.n_envs, n_learners)).astype(jnp.float32),
        )
        buffer = add(state.buffer, transition)
        stats = (
            update_stats(state.stats, transition.next_obs) if config.observation_scaling == "running" else state.stats
        )
        episode_return = state.episode_return + learner_reward
        finished = done.astype(jnp.float32)[:, None]

        agents, updates, aggregation, metrics = self.learn(state, buffer, stats, update_key, exploring)
        new_state = TrainState(
            agents=agents,
            buffer=buffer,
            stats=stats,
            env_state=stepped.env_state,
            env_faults=stepped.env_faults,
            obs=stepped.obs,
            key=key,
            iteration=state.iteration + 1,
            updates=updates,
            episode_return=episode_return * (1.0 - finished),
            aggregation=aggregation,
            adversary=stepped.adversary,
        )
        last = jax.tree_util.tree_map(lambda m: m[-1], metrics)
        return new_state, IterationMetrics(
            finished_return=jnp.sum(episode_return * finished, axis=0),
            finished_episodes=jnp.sum(finished),
            critic_loss=last["critic_loss"],
            actor_loss=last["actor_loss"],
            alpha=last["alpha"],
            entropy=last["entropy"],
            nonconverged=jnp.sum(~stepped.info["converged"]),
        )

    def refreshed_adversary(
        self, state: TrainState, params: EnvParams, exploring: jax.Array, key: jax.Array
    ) -> TrainingAdversary | None:
        """The training adversary of this iteration (``params``: the training ones): every ``adversarial_every``
        iterations after the exploring ones, new attacks searched against the current deterministic policy."""
        if self.adversary is None or state.adversary is None:
            return state.adversary
        settings, adversary = self.adversary, state.adversary
        policy, carry = self.episode_policy(state.agents, state.stats, self.training_channel)
        due = (state.iteration % settings.every == 0) & ~exploring
        return jax.lax.cond(
            due,
            lambda: searched_adversary(settings, self.env, params, policy, carry, adversary, key),
            lambda: adversary,
        )

    def learn(
        self, state: TrainState, buffer: Any, stats: RunningStats, update_key: jax.Array, exploring: jax.Array
    ) -> tuple[AgentState, jax.Array, Any, dict[str, jax.Array]]:
        """One iteration's ``updates_per_iteration`` gradient steps of every learner on batches of ``buffer``
        (normalised by ``stats``), each followed by an aggregation where one is due; while ``exploring`` the
        agents, their update count and the aggregation's state stay as they were.

        Returns:
            The agents, the update count, the aggregation's state and every step's metrics.
        """
        config, n_learners = self.config, self.n_learners

        def update(carry, key):
            agents, updates, aggregation = carry
            sample_key, step_key = jax.random.split(key)
            batch = sample(buffer, sample_key, config.sac.batch_size)
            batch = batch.replace(obs=normalize(stats, batch.obs), next_obs=normalize(stats, batch.next_obs))
            twin = updates < config.twin_fraction * config.total_updates
            keys = jax.random.split(step_key, n_learners)
            shared_key = jax.random.fold_in(key, 5)  # the messages' or the embeddings' draws
            if self.messaging:
                agents, metrics = self.update_with_messages(agents, batch, keys, twin, shared_key)
            elif self.vertical:
                agents, metrics = self.update_with_vertical_critic(agents, batch, keys, twin, shared_key)
            else:
                agents, metrics = jax.vmap(self.sac.update, in_axes=(0, 1, 0, None))(agents, batch, keys, twin)
            aggregated = self.aggregate(agents, updates, aggregation)
            aggregate = is_aggregation_step(updates + 1, config.fed_start, config.fed_every)
            agents, aggregation = jax.tree_util.tree_map(
                lambda a, b: jnp.where(aggregate, a, b), aggregated, (agents, aggregation)
            )
            return (agents, updates + 1, aggregation), metrics

        learning = ~exploring
        (agents, updates, aggregation), metrics = jax.lax.scan(
            update,
            (state.agents, state.updates, state.aggregation),
            jax.random.split(update_key, config.updates_per_iteration),
        )
        agents, aggregation = jax.tree_util.tree_map(
            lambda new, old: jnp.where(learning, new, old), (agents, aggregation), (state.agents, state.aggregation)
        )
        updates = jnp.where(learning, updates, state.updates)
        return agents, updates, aggregation, metrics

    def update_with_messages(
        self, agents: AgentState, batch: Transition, keys: jax.Array, twin: jax.Array, key: jax.Array
    ) -> tuple[AgentState, dict[str, jax.Array]]:
        """One gradient step of every owner on ``batch`` (normalised, per owner on axis 1) with what each hears,
        its messages drawn anew through the training channel; every encoder then steps on the gradients its
        messages received from all its neighbours' losses."""
        hear_key, next_key = jax.random.split(key)
        channel = self.training_channel
        obs, pullback = jax.vjp(lambda encoders: self.hear(encoders, batch.obs, hear_key, channel), agents.encoder)
        next_obs = self.hear(agents.encoder, batch.next_obs, next_key, channel)
        update = jax.vmap(self.sac.update_with_input_gradient, in_axes=(0, 1, 0, None), out_axes=(0, 0, 1))
        agents, metrics, grads = update(agents, batch.replace(obs=obs, next_obs=next_obs), keys, twin)
        assert grads is not None  # asked for (input_gradient's default)
        (encoder_grad,) = pullback(grads[0] + grads[1])
        optimizer = self.sac.optimizer
        step, encoder_opt = jax.vmap(optimizer.update)(encoder_grad, agents.encoder_opt, agents.encoder)
        return agents.replace(encoder=optax.apply_updates(agents.encoder, step), encoder_opt=encoder_opt), metrics

    def update_with_vertical_critic(
        self, agents: AgentState, batch: Transition, keys: jax.Array, twin: jax.Array, key: jax.Array
    ) -> tuple[AgentState, dict[str, jax.Array]]:
        """One gradient step of every owner on ``batch`` (normalised, per owner on axis 1) with the vertical
        critic (:mod:`jaxmg.rl.vertical`): every critic reads the combination of the owners' embeddings of the
        batch's observations and actions, and every encoder steps on the gradients that all the owners' critic
        losses send back through the combination. Where an owner's critic values an action its actor samples
        (its actor's loss, its target), its own embedding in the combination is of that action."""
        combine_key, next_key, action_key = jax.random.split(key, 3)
        encoders, rule, width = agents.encoder, self.config.vertical_rule, self.combined_size

        def observed(encoders: Any) -> jax.Array:
            return self.with_combination(encoders, batch.obs, batch.action, combine_key)

        obs, pullback = jax.vjp(observed, encoders)
        act = jax.vmap(lambda agent, o, k: self.sac.act(agent, o, k), in_axes=(0, 1, 0), out_axes=1)
        next_action = act(
            agents, self.without_combination(batch.next_obs), jax.random.split(action_key, self.n_learners)
        )
        next_obs = jax.lax.stop_gradient(self.with_combination(encoders, batch.next_obs, next_action, next_key))
        frozen = jax.lax.stop_gradient(encoders)
        current = jax.lax.stop_gradient(self.embeddings(encoders, batch.obs, batch.action))
        following = jax.lax.stop_gradient(self.embeddings(encoders, batch.next_obs, next_action))

        def view(embeddings: jax.Array, own: int, encoder: Any, draw: jax.Array):
            def seen(agent_obs: jax.Array, action: jax.Array) -> jax.Array:
                own_obs = agent_obs[..., :-width]
                mine = self.sac.encode(encoder, jnp.concatenate([own_obs, action], axis=-1))
                combined = combine(rule, embeddings.at[..., own, :].set(mine), draw)
                return jnp.concatenate([own_obs, combined], axis=-1)

            return seen

        def update_one(agent, agent_batch, agent_key, own, encoder):
            critic_view = CriticView(view(current, own, encoder, combine_key), view(following, own, encoder, next_key))
            return self.sac.update_with_input_gradient(agent, agent_batch, agent_key, twin, True, critic_view)

        update = jax.vmap(update_one, in_axes=(0, 1, 0, 0, 0), out_axes=(0, 0, 1))
        agents, metrics, grads = update(
            agents, batch.replace(obs=obs, next_obs=next_obs), keys, jnp.arange(self.n_learners), frozen
        )
        assert grads is not None  # asked for (input_gradient's default)
        (encoder_grad,) = pullback(grads[0])  # the critics' losses alone train the embeddings
        step, encoder_opt = jax.vmap(self.sac.optimizer.update)(encoder_grad, agents.encoder_opt, agents.encoder)
        return agents.replace(encoder=optax.apply_updates(agents.encoder, step), encoder_opt=encoder_opt), metrics

    def run(self, state: TrainState, params: EnvParams, iterations: int) -> tuple[TrainState, IterationMetrics]:
        """``iterations`` iterations inside one ``lax.scan`` (jit this with ``iterations`` static)."""
        return jax.lax.scan(lambda s, _: self.iterate(s, params), state, None, length=iterations)


def make_trainer(
    case: Case, config: TrainConfig, base: tuple[MicrogridEnv, EnvParams] | None = None
) -> tuple[Trainer, EnvParams]:
    """The trainer of ``config`` on ``case``, with the environment its action mode and observation history need,
    and the env's default parameters (the trainer derives its training parameters from them). ``base``, the
    ``make(case)`` of the same case, saves building its model again."""
    if base is None:
        env, params = make(case, action_mode=config.action_mode, observation_history=config.observation_history)
    else:
        env, params = base
        # Training always sees every correction act (TrainConfig.arming_level): arming level 0.
        settings = dataclasses.replace(
            env.config,
            action_mode=config.action_mode,
            observation_history=config.observation_history,
            arming_level=0.0,
        )
        env = dataclasses.replace(env, config=settings)
    _check_reward_margin(config, env)
    training = load_training_distribution(case, env.config) if config.randomize else None
    if training is not None and not config.benign_episodes:
        training = dataclasses.replace(training, events=None)
    talks = config.message_size > 0 or config.neighbour_reward > 0  # messages or rewards between owners
    graph = None
    if talks or config.has_consensus_base:
        graph = tuple(tuple(float(a) for a in row) for row in microgrid_adjacency(case, env))
    if config.has_consensus_base and graph is not None:
        gains = (config.consensus_base_gain, config.consensus_base_coupling)
        consensus = ConsensusBase(
            *gains,
            graph,
            late_share=config.consensus_base_late_share,
            hold_lost=config.consensus_base_hold_lost,
            dead_band=config.consensus_base_dead_band,
            readback_gain=config.consensus_base_readback_gain,
        )
        if config.consensus_base_faulty_links:
            consensus = base_over(consensus, MessageChannel.of(config.message_loss, config.message_late))
        env = dataclasses.replace(env, config=dataclasses.replace(env.config, consensus_base=consensus))
    return Trainer(env, config, training, graph if talks else None, _adversary_settings(case, config)), params


def _check_reward_margin(config: TrainConfig, env: MicrogridEnv) -> None:
    """Refuse a reward margin that would change nothing: with a tracking weight equal to the case's voltage
    weight the reward charges a deviation alike inside the band and outside it, so no band enters it."""
    if config.reward_margin > 0 and config.tracking_weight == env.config.voltage_weight:
        raise ConfigError(
            lambda name: (
                f"{name('reward_margin')} {config.reward_margin} changes nothing with {name('tracking_weight')} "
                f"{config.tracking_weight}, the case's voltage weight: the reward is then the same inside the band "
                "and outside it"
            )
        )


def _adversary_settings(case: Case, config: TrainConfig) -> AdversarySettings | None:
    """The adversary of ``config.adversarial_attacks``: the case's budget of that name, or a one-line refusal."""
    name = config.adversarial_attacks
    if not name:
        return None
    budgets = load_attack_budgets(case)
    if name not in budgets:
        known = ", ".join(sorted(budgets)) or "none"
        raise ConfigError(
            lambda flag: (
                f"{flag('adversarial_attacks')} {name!r}: {case.folder / CONFIG_FILE} has no [attack_budgets.{name}] "
                f"(its budgets: {known})"
            )
        )
    budget = budgets[name]
    empty = budget.emptiness()
    if empty is not None:
        raise ConfigError(lambda flag: f"{flag('adversarial_attacks')} {name!r}: {empty}")
    n_attacked = max(1, round(config.adversarial_share * config.n_envs))
    return AdversarySettings(budget, n_attacked, config.adversarial_every, config.adversarial_steps)


__all__ = [
    "LEARNERS",
    "MODES",
    "OBSERVATION_SCALINGS",
    "PRESETS",
    "IterationMetrics",
    "NonFiniteLearningError",
    "SolveFailureError",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "check_finite",
    "check_solves",
    "make_trainer",
    "nonconverged_share",
]
