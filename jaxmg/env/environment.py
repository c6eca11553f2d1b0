"""The multi-agent attack environment: pure ``reset``/``step`` functions in the gymnax style.

One agent per microgrid, stacked on a leading agent axis. Agent ``a`` observes the phase-voltage
magnitudes at its inverter buses (its GFM's bus first, then its GFLs in inverter order) divided by their
pre-attack steady-state values (and, by default, its previous action), and acts on its GFM's voltage set-point:
``V_res = u * v_correction_scale_pu`` with ``u`` in [-1, 1]. In the ``absolute`` action mode (the paper's)
``u`` is the action; in the ``incremental`` mode the action moves it (:mod:`jaxmg.env.actions`). Everywhere
below "the action (sent)" is ``u``, the correction the owner sends (its previous one is what it observes).
One env step is one control interval of physics (``advance`` over ``steps_per_interval`` integration steps).
Every episode carries one attack (on one GFM or several at once, :mod:`jaxmg.env.attacks`), drawn at reset from
``EnvParams.scenarios`` (the training pool, or any table such as the test cases).

Reward, per agent over its own buses, exactly the paper's eq. (6), at ``t`` the end of the interval:
``-c |V_res|`` while ``t <= t_a``; afterwards ``-Q sum_bus ||V_bus - V_bus,ss||_2`` if any of its phase
voltages is outside ``+-band`` of its pre-attack value, else 0 (or, with ``EnvParams.tracking_weight`` > 0, a
training variant, ``-tracking_weight sum_bus ||V_bus - V_bus,ss||_2``: a reward that keeps pulling the
voltage to its set value inside the band, so that a policy does not settle at the band's edge, where a
meter's noise carries it out). The global reward is the sum over agents.

Shapes come from the case's agent-to-inverter map, and stay static when microgrids hold different numbers of
inverters: every agent's voltages are padded to the largest microgrid's, ``max_inverters_per_agent`` buses of
three phases. A padded bus reads exactly its steady state (ratio 1, deviation 0), so it adds nothing to the
reward, and ``observation_mask`` marks the real entries. Padding, rather than one observation size per
agent, keeps the agents stacked on one axis, which is what ``vmap``, the per-agent learners and the
parameter-averaging aggregators need; a policy that must not see the padding drops it with the mask. With
three inverters everywhere (the default case) there is no padding: (3 agents, 9 + 1).

``step`` resets automatically when an episode ends (``truncated`` after ``episode_steps``, or
``terminated`` if a network solve failed or an action was not finite, which the info reports as
``converged`` and ``action_valid``; neither ever feeds NaN to a learner: a failed solve keeps the last valid
voltages, a non-finite action is applied as no correction).

The owners' extras around the physics, each a module of pure functions over its own slice of the state,
all off by default (and then every number is the same as without them):

- :mod:`jaxmg.env.actions`: what an action means (``absolute`` or ``incremental``), a non-finite one as none, and
  the owners' consensus base controller under their increments (``EnvConfig.consensus_base``, off by default).
- :mod:`jaxmg.env.arming`: the owner's voltage alarm (``EnvConfig.arming_level``, off at 0): until the filtered
  deviation of one of an agent's observed buses has exceeded that level, the correction it sends is 0 (in the
  incremental mode its integrator stays at 0). ``info["armed"]`` says which owners are armed.
- :mod:`jaxmg.env.link`: late and lost corrections between an owner and its GFM; ``info["applied_correction"]``
  is the correction the GFMs applied (pu).
- :mod:`jaxmg.env.meters`: noisy, biased, spoofed, dropped-out and stuck meters, on what an agent observes.
- :mod:`jaxmg.env.history`: the last ``observation_history`` readings an agent observes.

Meter and link faults are ``EnvParams.faults`` (:class:`jaxmg.env.faults.Faults`): every field per agent, so one
agent's meters or link can fail alone, and a leaf, so a batch of environments can each carry its own
(``vmap`` over ``params.faults``, see ``faults_in_axes``). Their randomness comes from ``EnvState.key``, a typed
PRNG key drawn at reset and split every step, so ``step_env`` stays pure and an episode is reproducible from its
reset key. The reset observation is a fresh reading (noise, bias, spoofing on at ``t = 0``, nothing to hold);
the previous action in the observation is the agent's own memory and stays exact. The reward is computed on
the true voltages, and its invalid-action penalty on the action the agent sent (the paper's ``|V_res|``), not
on what a faulty link delivered: faults change what the agent sees and what its GFM does, never the score.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxmg.dynamics.model import (
    DEFAULT_SOLVE_TOL,
    DeviceState,
    Model,
    Outputs,
    SetPoints,
    StepStatus,
    WarmStart,
    advance,
    build_model,
)
from jaxmg.env.actions import (
    ACTION_MODES,
    consensus_update,
    finite_action,
    gfm_bus_error,
    residual_increment,
    sent_correction,
)
from jaxmg.env.arming import AlarmState, silenced, sound_alarm
from jaxmg.env.attacks import AttackScenario, AttackSequences, attack_started, set_point_offsets
from jaxmg.env.config import EnvConfig, load_env_config
from jaxmg.env.events import BenignEvent, event_inputs
from jaxmg.env.faults import Faults
from jaxmg.env.history import ReadingHistory, push, start_history
from jaxmg.env.link import LinkState, deliver
from jaxmg.env.meters import read_meters
from jaxmg.errors import DataError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, Case, load_case
from jaxmg.grid.tables import PHASES

# The stream of an interval's key (EnvState.key) from which the consensus base's faulty link draws its faults.
NEIGHBOUR_LINK_STREAM = 1

# Where ``make`` lists each agent's GFM among its inverters; its observation's GFM-bus phases follow.
GFM_SLOT = 0
# --- benign events (jaxmg.env.events) ---
# ``reset`` draws the episode's event with ``fold_in(reset key, EVENT_STREAM)``: a stream of its own, so the
# attack's index and the faults' key are drawn independently of the event.
EVENT_STREAM = 0x6576656E  # "even"


class EnvParams(struct.PyTreeNode):
    """Everything ``reset``/``step`` read that is not static; batch or differentiate any leaf."""

    model: Model
    scenarios: AttackScenario  # (K,) the attacks ``reset`` draws from, uniformly
    v_steady: jax.Array  # (n_agents, max_inverters_per_agent, 3) pre-attack terminal magnitudes, 1 where padded
    v_correction_scale: jax.Array  # pu per unit of action
    invalid_action_weight: jax.Array
    voltage_weight: jax.Array
    band: jax.Array
    tracking_weight: jax.Array  # per pu: after the attack, the penalty on deviations inside the band (0: the paper's)
    faults: Faults  # meter and link faults (all off by default): ``with_faults`` replaces them
    # (E,) benign events ``reset`` draws from, uniformly and independently of the attack (jaxmg.env.events);
    # the default, one row "no event", leaves every number as it was.
    events: BenignEvent = struct.field(default_factory=lambda: BenignEvent.none(1))
    # False data as free sequences on the control grid (jaxmg.env.adversary's searched attacks); None: none.
    attack_sequences: AttackSequences | None = None


def with_faults(params: EnvParams, faults: Faults | None = None, **fields: Any) -> EnvParams:
    """``params`` with ``faults`` (default: its current ones) and then the given fields replaced; scalars are
    broadcast to every agent, e.g. ``with_faults(params, noise_std=0.002, correction_delay=1)``."""
    faults = params.faults if faults is None else faults
    n_agents = params.v_steady.shape[0]
    faults = faults.with_values(n_agents, params.v_steady.dtype, **fields)
    faults.check(n_agents)
    return params.replace(faults=faults)


def faults_in_axes(params: EnvParams, axis: int = 0) -> EnvParams:
    """``in_axes`` for ``vmap`` over a batch of ``params`` that differ only in their faults."""
    return jax.tree_util.tree_map(lambda _: None, params).replace(
        faults=jax.tree_util.tree_map(lambda _: axis, params.faults)
    )


class EnvState(struct.PyTreeNode):
    """One episode's state: the grid's, the owners' (their last action, meters, links, alarms) and the faults' key."""

    device: DeviceState
    outputs: Outputs  # the network solution at ``device``
    warm: WarmStart
    scenario: AttackScenario  # this episode's attack
    event: BenignEvent  # this episode's benign event
    time_step: jax.Array  # int32: control steps taken
    previous_action: jax.Array  # (n_agents,) the action the agent sent last
    voltage: jax.Array  # (n_agents, max_inverters_per_agent, 3) last true terminal magnitudes, pu
    key: jax.Array  # typed PRNG key of the faults' randomness, split every step
    history: ReadingHistory  # the readings the agents observe, faults included (jaxmg.env.history)
    link: LinkState  # the corrections sent and applied (jaxmg.env.link)
    alarm: AlarmState  # the owners' alarms (jaxmg.env.arming)


@dataclass(frozen=True)
class MicrogridEnv:
    """The environment's static structure; its methods are pure and ``jit``/``vmap``-able."""

    config: EnvConfig
    agent_inverters: tuple[tuple[int, ...], ...]  # per agent: its inverters' positions in inverter order, GFM first
    agent_gfm_index: tuple[int, ...]  # per agent: its GFM's position among the GFMs
    microgrid_names: tuple[str, ...]

    def with_arming_level(self, level: float) -> MicrogridEnv:
        """The same environment with its owners behind the voltage alarm at ``level`` (pu; 0: always armed), which
        must lie inside the band (an alarm above it would let the bus leave the band unanswered)."""
        if not 0.0 <= level < self.config.band:
            raise ValueError(f"arming_level must be in [0, band = {self.config.band}), got {level!r}")
        return dataclasses.replace(self, config=dataclasses.replace(self.config, arming_level=float(level)))

    @property
    def n_agents(self) -> int:
        return len(self.agent_gfm_index)

    @property
    def max_inverters_per_agent(self) -> int:
        return max(len(members) for members in self.agent_inverters)

    @property
    def agent_observed_phases(self) -> tuple[int, ...]:
        """Per agent: how many of its observed phase voltages are real (the rest of the width is padding)."""
        return tuple(len(PHASES) * len(members) for members in self.agent_inverters)

    @property
    def observed_phases_per_agent(self) -> int:
        """The padded width of every agent's voltages in its observation."""
        return len(PHASES) * self.max_inverters_per_agent

    @property
    def observed_voltage_width(self) -> int:
        """The voltage entries of an observation: ``observation_history`` readings of the padded width."""
        return self.observed_phases_per_agent * self.config.observation_history

    @property
    def gfm_observation_slice(self) -> slice:
        """The entries of an agent's observation that are its GFM bus's phases A, B, C."""
        return slice(len(PHASES) * GFM_SLOT, len(PHASES) * (GFM_SLOT + 1))

    @property
    def inverter_mask(self) -> np.ndarray:
        """(n_agents, max_inverters_per_agent) bool: which voltage slots are real inverters."""
        return np.arange(self.max_inverters_per_agent)[None, :] < np.array([[len(m)] for m in self.agent_inverters])

    @property
    def observation_mask(self) -> np.ndarray:
        """(n_agents, observation_size) bool: the real entries of each agent's observation."""
        voltages = np.tile(np.repeat(self.inverter_mask, len(PHASES), axis=-1), self.config.observation_history)
        extra = np.ones((self.n_agents, self.observation_size - self.observed_voltage_width), bool)
        return np.concatenate([voltages, extra], axis=-1)

    @property
    def observation_size(self) -> int:
        return self.observed_voltage_width + int(self.config.observe_previous_action)

    @property
    def action_size(self) -> int:
        return 1

    def observation_reference(self, params: EnvParams) -> tuple[jax.Array, jax.Array]:
        """(shift, scale), each (n_agents, observation_size): an observation's voltages less 1 in units of the
        band, its previous action as it is. A fixed normalisation that keeps the physical meaning of every
        entry (one unit = the band) and so magnifies no noise, unlike a variance learnt from clean data."""
        n_voltages = self.observed_voltage_width
        shape = (self.n_agents, self.observation_size)
        index = jnp.arange(self.observation_size)
        shift = jnp.broadcast_to(jnp.where(index < n_voltages, 1.0, 0.0), shape).astype(params.v_steady.dtype)
        scale = jnp.broadcast_to(jnp.where(index < n_voltages, params.band, 1.0), shape).astype(params.v_steady.dtype)
        return shift, scale

    # --- reset ---

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """Start an episode at the pre-attack steady state with an attack drawn from ``params.scenarios``."""
        index = jax.random.randint(key, (), 0, params.scenarios.dv.shape[0])
        event_key = jax.random.fold_in(_typed_key(key), EVENT_STREAM)
        event = params.events.take(jax.random.randint(event_key, (), 0, params.events.gfl_index.shape[0]))
        return self.reset_to(params.scenarios.take(index), params, jax.random.fold_in(_typed_key(key), 1), event)

    def reset_to(
        self,
        scenario: AttackScenario,
        params: EnvParams,
        key: jax.Array | None = None,
        event: BenignEvent | None = None,
    ) -> tuple[jax.Array, EnvState]:
        """Start an episode with a given attack; ``key`` seeds the faults' randomness (default: a fixed key);
        ``event`` is its benign event (default: none)."""
        params.faults.check(self.n_agents)
        model = params.model
        dtype = params.v_steady.dtype
        key = jax.random.key(0) if key is None else _typed_key(key)
        key, reading_key = jax.random.split(key)
        ratio = params.v_steady / params.v_steady
        first = self.meter_reading(ratio, ratio, reading_key, jnp.zeros((), ratio.dtype), params, hold=False)
        state = EnvState(
            device=model.steady_state,
            outputs=model.steady_outputs,
            warm=model.steady_warm,
            scenario=scenario,
            event=BenignEvent.none(dtype=dtype) if event is None else event,
            time_step=jnp.int32(0),
            previous_action=jnp.zeros(self.n_agents, dtype),
            voltage=params.v_steady,
            key=key,
            history=start_history(first, self.config.observation_history),
            link=LinkState.idle(self.n_agents, dtype),
            alarm=AlarmState.initial(self.n_agents, first.shape[1], self.config.arming_level, first.dtype),
        )
        return self.observe(state, params), state

    # --- step ---

    def step(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One control interval; at an episode's end the returned obs and state are a fresh episode's."""
        obs, next_state, reward, terminated, truncated, info = self.step_env(state, action, params)
        reset_obs, reset_state = self.reset(key, params)
        done = terminated | truncated
        next_state = jax.tree_util.tree_map(lambda r, s: jnp.where(done, r, s), reset_state, next_state)
        return jnp.where(done, reset_obs, obs), next_state, reward, terminated, truncated, info

    def set_points(self, state: EnvState, action: jax.Array, params: EnvParams) -> SetPoints:
        """The GFM set-points of each integration step of the coming interval (leading axis); ``action`` is the
        one the GFMs apply (what reached them)."""
        model = params.model
        n = self.config.steps_per_interval
        dt = self.config.integration_step_s
        correction = jnp.clip(action, -1.0, 1.0) * params.v_correction_scale
        v_res = jnp.zeros(model.n_gfm, correction.dtype).at[jnp.array(self.agent_gfm_index)].set(correction)
        time = (state.time_step * n + jnp.arange(n)) * dt
        dv, dp = set_point_offsets(state.scenario, time, dt, model.n_gfm)
        if params.attack_sequences is not None:
            dv = dv + params.attack_sequences.v_set[state.time_step]
            dp = dp + params.attack_sequences.p_set[state.time_step]
        nominal = model.nominal_set_points()
        load_scale, gfl_scale = event_inputs(state.event, time, dt, model.gfl.t_current.shape[0])  # benign events
        return SetPoints(
            v_set=nominal.v_set + v_res + dv,
            p_set=jnp.broadcast_to(nominal.p_set, (n, model.n_gfm)) + dp,
            load_scale=load_scale.astype(dv.dtype),
            gfl_scale=gfl_scale.astype(dv.dtype),
        )

    def step_env(
        self, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One control interval without the automatic reset: the owners' corrections through their alarms and
        links, the physics, the reward on the true voltages, and the meters' reading of them."""
        chex.assert_shape(action, (self.n_agents,))
        config = self.config
        action_valid, action = finite_action(action)
        if config.consensus_base is not None:  # a dead band leaves the base alone near its equilibrium
            action = residual_increment(action, self.base_error(state), config.consensus_base.dead_band)
        held, heard = self.held_correction(state, params)
        action = sent_correction(held, action, config.action_mode, config.action_increment)
        # The alarm reads the readings the action was chosen from; a silent owner sends no correction.
        alarm = sound_alarm(state.alarm, state.history.newest, config.arming_level, config.arming_alpha)
        action = silenced(alarm, action)
        key, reading_key, drop_key = jax.random.split(state.key, 3)
        link = deliver(state.link.replace(heard=heard), params.faults.link, action, drop_key)
        set_points = self.set_points(state, link.applied, params)
        device, outputs, warm, status = advance(params.model, state.device, state.outputs, state.warm, set_points)
        voltage, converged = self.solved_voltages(outputs, status, state.voltage, params)
        time_step = state.time_step + 1
        t_end = time_step * config.control_interval_s
        attacked = attack_started(state.scenario, t_end, config.integration_step_s)
        reward = self.reward(voltage, action, attacked, params)  # the true voltages, the action sent
        false_data = self.sensor_offset(state, params)
        ratio = voltage / params.v_steady
        reading = self.meter_reading(ratio, state.history.newest, reading_key, t_end, params, false_data=false_data)
        next_state = state.replace(
            device=device,
            outputs=outputs,
            warm=warm,
            time_step=time_step,
            previous_action=action,
            voltage=voltage,
            key=key,
            history=push(state.history, reading),
            link=link,
            alarm=alarm,
        )
        info = self.step_info(next_state, reward, attacked, converged, action_valid, status, params)
        terminated = ~(converged & action_valid)
        truncated = time_step >= config.episode_steps
        return self.observe(next_state, params), next_state, reward, terminated, truncated, info

    def held_correction(self, state: EnvState, params: EnvParams) -> tuple[jax.Array, jax.Array]:
        """(n_agents,) the correction an owner's action moves: the one it sent last, or, with a consensus base
        controller (``config.consensus_base``), that one after the base's step on the owner's newest reading of
        its GFM bus and its neighbours' last corrections as its link delivers them
        (:func:`jaxmg.env.actions.consensus_update`; a faulty link's draws come from a stream of the state's key
        that no other fault uses); and (n_agents, n_agents) the corrections each owner has heard last after this
        interval, ``state.link.heard`` unless the base holds lost corrections over a faulty link."""
        base = self.config.consensus_base
        if base is None:
            return state.previous_action, state.link.heard
        if self.config.action_mode != "incremental":
            raise ValueError(
                f"a consensus base controller needs the incremental action mode, got {self.config.action_mode!r}: "
                "an absolute action would replace the correction the base moved"
            )
        error = self.base_error(state)
        dtype = state.previous_action.dtype
        gain = jnp.ones(self.n_agents, dtype) * base.error_gain
        if base.readback_gain > 0:  # the GFM holds another correction than the owner's last one
            late_own = state.link.applied != state.link.sent[:, 0]
            gain = jnp.where(late_own, jnp.asarray(base.readback_gain, dtype), gain)
        adjacency, scale = jnp.asarray(base.adjacency, dtype), params.v_correction_scale
        neighbours, heard = None, state.link.heard
        if base.faulty:
            late_key, loss_key = jax.random.split(jax.random.fold_in(state.key, NEIGHBOUR_LINK_STREAM))
            late = jax.random.uniform(late_key, (self.n_agents,)) < base.late  # per sender
            lost = jax.random.uniform(loss_key, adjacency.shape) < base.loss  # per receiver and sender
            lost |= jnp.eye(self.n_agents, dtype=bool)  # nobody hears itself: the diagonal stays ignored
            arrived = jnp.where(late, state.link.sent[:, base.delay], state.previous_action)
            stale = jnp.broadcast_to(late[None, :], adjacency.shape)  # per receiver and sender
            if base.hold_lost:  # a lost correction: the receiver holds the last one it heard from that sender
                heard = jnp.where(lost, heard, arrived[None, :])
                neighbours, stale = heard, stale | lost
            else:  # a lost correction drops out of the receiver's term
                neighbours = arrived
                adjacency = jnp.where(lost, 0.0, adjacency).astype(dtype)
            if base.late_share != 1.0:  # a correction heard late (or held) weighs less in its receiver's term
                adjacency = jnp.where(stale, adjacency * base.late_share, adjacency).astype(dtype)
        moved = consensus_update(state.previous_action, error, adjacency, gain, base.consensus_gain, scale, neighbours)
        return moved, heard

    def base_error(self, state: EnvState) -> jax.Array:
        """(n_agents,) each owner's voltage error at its GFM bus as its newest readings give it, the error a
        consensus base integrates (:func:`jaxmg.env.actions.gfm_bus_error`)."""
        return gfm_bus_error(state.history.newest[:, GFM_SLOT])

    def solved_voltages(
        self, outputs: Outputs, status: StepStatus, last_valid: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, jax.Array]:
        """(the agents' voltages of ``outputs``, or ``last_valid`` where the interval failed; whether it converged
        to finite voltages): a failed solve feeds no NaN to the observation or the reward."""
        voltage = self.agent_voltages(outputs.terminal_voltage, params)
        converged = status.converged & jnp.all(jnp.isfinite(voltage))
        return jnp.where(converged, voltage, last_valid), converged

    def step_info(
        self,
        state: EnvState,
        reward: jax.Array,
        attacked: jax.Array,
        converged: jax.Array,
        action_valid: jax.Array,
        status: StepStatus,
        params: EnvParams,
    ) -> dict[str, jax.Array]:
        """What a step reports besides the observation: the grid after it (``state``), the action sent and the
        correction applied, the alarms, and whether the step was sound."""
        return {
            "global_reward": jnp.sum(reward),
            "voltage": state.voltage,
            "frequency": state.outputs.frequency,
            "gfm_p": state.outputs.p,
            "gfm_q": state.outputs.q,
            "attacked": attacked,
            "converged": converged,
            "action_valid": action_valid,
            "action": state.previous_action,
            "armed": state.alarm.armed,
            "applied_correction": state.link.applied * params.v_correction_scale,
            "max_iterations": status.max_iterations,
            "time_s": state.time_step * self.config.control_interval_s,
        }

    def agent_voltages(self, terminal_voltage: jax.Array, params: EnvParams) -> jax.Array:
        """(n_inverters, 3) terminal magnitudes -> (n_agents, max_inverters_per_agent, 3), padding at steady state."""
        gathered = terminal_voltage[jnp.asarray(_padded(self.agent_inverters))]
        return jnp.where(jnp.asarray(self.inverter_mask)[..., None], gathered, params.v_steady)

    def reward(self, voltage: jax.Array, action: jax.Array, attacked: jax.Array, params: EnvParams) -> jax.Array:
        """Paper eq. (6), per agent: (n_agents,)."""
        deviation = voltage - params.v_steady
        outside = jnp.any(jnp.abs(voltage / params.v_steady - 1.0) > params.band, axis=(1, 2))
        squared = jnp.sum(deviation**2, axis=-1)
        # The norm's derivative at a zero deviation is 0 / 0 (NaN, and NaN * 0 = NaN even on the branch the
        # ``where`` below discards): take the root only of a positive sum. Its value is unchanged.
        positive = squared > 0
        bus_norm = jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1.0)), 0.0)
        voltage_penalty = params.voltage_weight * jnp.sum(bus_norm, axis=-1)
        correction = action * params.v_correction_scale
        # JAX differentiates |u| at 0 as 1: a gradient that calls moving away from no correction an improvement.
        # The symmetric derivative there, 0 (what central differences see), keeps zero actions stationary.
        invalid_action = params.invalid_action_weight * jnp.where(correction != 0, jnp.abs(correction), 0.0)
        tracking_penalty = params.tracking_weight * jnp.sum(bus_norm, axis=-1)
        return jnp.where(attacked, jnp.where(outside, -voltage_penalty, -tracking_penalty), -invalid_action)

    def meter_reading(
        self,
        ratio: jax.Array,
        previous: jax.Array,
        key: jax.Array,
        time_s: jax.Array,
        params: EnvParams,
        *,
        hold: bool = True,
        false_data: jax.Array | float = 0.0,
    ) -> jax.Array:
        """What the agents observe of the true ``ratio`` V / V_ss at ``time_s`` through their faulty meters
        (:func:`jaxmg.env.meters.read_meters` on this environment's real buses)."""
        faults, dt, real = params.faults.meters, self.config.integration_step_s, self.inverter_mask
        return read_meters(faults, ratio, previous, key, time_s, dt, real, hold=hold, false_data=false_data)

    def sensor_offset(self, state: EnvState, params: EnvParams) -> jax.Array | float:
        """The searched false data on the reading at the end of this interval (``params.attack_sequences``)."""
        sequences = params.attack_sequences
        return 0.0 if sequences is None else sequences.sensor[state.time_step]

    def observe(self, state: EnvState, params: EnvParams) -> jax.Array:
        """(n_agents, observation_size): V / V_ss at the agent's (padded) phases as observed (meter faults
        included), the newest reading and then the ``observation_history - 1`` before it [, its previous action]."""
        voltages = state.history.flat()
        if self.config.observe_previous_action:
            return jnp.concatenate([voltages, state.previous_action[:, None]], axis=-1)
        return voltages


def _typed_key(key: jax.Array) -> jax.Array:
    """A typed PRNG key from a typed or a raw (uint32) one."""
    return key if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else jax.random.wrap_key_data(key)


def _padded(agent_inverters: tuple[tuple[int, ...], ...]) -> np.ndarray:
    """(n_agents, max_inverters_per_agent) gather indices; a padded slot repeats the agent's GFM (masked)."""
    width = max(len(members) for members in agent_inverters)
    return np.array([members + (members[GFM_SLOT],) * (width - len(members)) for members in agent_inverters])


def make(
    case: str | Path | Case = DEFAULT_ISLANDED_CASE,
    *,
    dtype: jnp.dtype = jnp.float32,
    solve_tol: float | None = None,
    action_mode: str | None = None,
    observation_history: int | None = None,
    arming_level: float | None = None,
) -> tuple[MicrogridEnv, EnvParams]:
    """The environment of an islanded case and its default parameters (the training attack pool).

    One agent per microgrid of ``inverters.csv``; each needs exactly one GFM (the one it acts on) and may hold
    any number of GFLs. ``action_mode`` overrides the case's ``[action] mode``; ``observation_history`` is how many
    readings of its voltages an agent observes (1: the newest alone, the paper's); ``arming_level`` is the level of the
    owners' voltage alarm (:mod:`jaxmg.env.arming`; 0, the default: always armed, the paper's).
    """
    case = load_case(case) if isinstance(case, str | Path) else case
    config, pool = load_env_config(case)
    if action_mode is not None:
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        config = dataclasses.replace(config, action_mode=action_mode)
    if observation_history is not None:
        if isinstance(observation_history, bool) or not isinstance(observation_history, int) or observation_history < 1:
            raise ValueError(f"observation_history must be a positive integer, got {observation_history!r}")
        config = dataclasses.replace(config, observation_history=observation_history)
    tolerance = DEFAULT_SOLVE_TOL if solve_tol is None else solve_tol
    model = build_model(case, dt=config.integration_step_s, solve_tol=tolerance, dtype=dtype)
    microgrids = sorted({inv.microgrid for inv in case.inverters})
    agent_inverters, agent_gfm_index = [], []
    gfm_numbers = [g.number for g in case.gfms]
    for mg in microgrids:
        # The agent's GFM bus first (GFM_SLOT), then its GFLs in inverter order.
        members = [k for k, inv in enumerate(case.inverters) if inv.microgrid == mg]
        members.sort(key=lambda k: case.inverters[k].kind != "gfm")
        gfms = [case.inverters[k].number for k in members if case.inverters[k].kind == "gfm"]
        if len(gfms) != 1:
            raise DataError(
                case.folder / "inverters.csv", None, "microgrid", mg, f"needs exactly one GFM, has {len(gfms)}"
            )
        agent_inverters.append(tuple(members))
        agent_gfm_index.append(gfm_numbers.index(gfms[0]))
    env = MicrogridEnv(
        config=config,
        agent_inverters=tuple(agent_inverters),
        agent_gfm_index=tuple(agent_gfm_index),
        microgrid_names=tuple(case.microgrid_names.get(mg, f"MG{mg}") for mg in microgrids),
    )
    if arming_level is not None:
        env = env.with_arming_level(arming_level)
    steady = model.steady_outputs.terminal_voltage[_padded(env.agent_inverters)]
    cast = jnp.asarray
    params = EnvParams(
        model=model,
        scenarios=jax.tree_util.tree_map(
            lambda leaf: leaf.astype(dtype) if jnp.issubdtype(leaf.dtype, jnp.floating) else leaf, pool
        ),
        v_steady=jnp.where(env.inverter_mask[..., None], steady, jnp.ones((), steady.dtype)),
        v_correction_scale=cast(config.v_correction_scale_pu, dtype),
        invalid_action_weight=cast(config.invalid_action_weight, dtype),
        voltage_weight=cast(config.voltage_weight, dtype),
        band=cast(config.band, dtype),
        tracking_weight=jnp.zeros((), dtype),
        faults=Faults.none(env.n_agents, dtype),
        events=BenignEvent.none(1, dtype),
    )
    return env, params


__all__ = [
    "ACTION_MODES",
    "EVENT_STREAM",
    "GFM_SLOT",
    "EnvConfig",
    "EnvParams",
    "EnvState",
    "Faults",
    "MicrogridEnv",
    "faults_in_axes",
    "load_env_config",
    "make",
    "with_faults",
]
