"""The multi-agent attack environment: pure ``reset``/``step`` functions in the gymnax style.

One agent per microgrid, stacked on a leading agent axis. Agent ``a`` observes the phase-voltage
magnitudes at its inverter buses (its GFM's bus first, then its GFLs in inverter order) divided by their
pre-attack steady-state values (and, by default, its previous action), and acts on its GFM's voltage set-point:
``V_res = u * v_correction_scale_pu`` with ``u`` in [-1, 1]. In the ``absolute`` action mode (the paper's)
``u`` is the action; in the ``incremental`` mode the action ``a`` in [-1, 1] moves it,
``u_t = clip(u_{t-1} + action_increment * a, -1, 1)``: the owner keeps an integrator, so holding a correction
that cancels a persistent offset needs no exact output, and a small action means a small change. Everywhere
below "the action (sent)" is ``u``, the correction the owner sends (its previous one is what it observes).
One env step is one control interval
of physics (``advance`` over ``steps_per_interval`` integration steps). Every episode carries one attack (on
one GFM or several at once, :mod:`jaxmg.env.attacks`), drawn at reset from ``EnvParams.scenarios`` (the
training pool, or any table such as the test cases).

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

Faults (``EnvParams.faults``, a :class:`Faults`; all off by default, and then every number is the same as
without them). Every field is per agent, so one agent's sensors or link can fail alone, and every field is a
leaf, so a batch of environments can each carry its own faults (``vmap`` over ``params.faults``, see
``faults_in_axes``). Their randomness comes from ``EnvState.key``, a typed PRNG key drawn at reset and split
every step, so ``step_env`` stays pure and an episode is reproducible from its reset key.

- Measurement faults act on what an agent observes, its V / V_ss (pu), and only on its real buses:
  Gaussian ``noise_std`` (pu, independent per phase and step), a constant ``bias`` (pu), ``spoof_offset``
  (pu, false data on all the agent's sensors from ``spoof_start_s`` on), ``stuck_start_s`` (from then on the
  observation stays frozen at the last one delivered), ``dropout_prob`` (each step, with that probability,
  the agent gets its previous, stale observation again). A reading is the true ratio plus noise, bias and
  spoofing; dropout and a stuck sensor then hold the previous observation instead. The reset observation is
  a fresh reading (noise, bias, spoofing on at ``t = 0``, nothing to hold). The previous action in the
  observation is the agent's own memory and stays exact.
- Communication faults act between an owner and its GFM: ``correction_delay`` (control steps, 0 to
  ``MAX_CORRECTION_DELAY``: the GFM receives the action sent that many steps ago, no correction before
  the first one arrives) and ``correction_drop_prob`` (each step, with that probability, the correction
  due is lost and the GFM keeps the last one it received). ``info["applied_correction"]`` is the
  correction the GFMs applied (pu).
- The owner's voltage alarm (:mod:`jaxmg.env.arming`, ``EnvConfig.arming_level``, off at 0, the default): until
  the filtered deviation of one of an agent's observed buses has exceeded that level, the correction it sends
  is 0 (in the incremental mode its integrator stays at 0), so ordinary operating changes inside the band
  call for nothing. ``info["armed"]`` says which owners are armed.
- The reward is computed on the true voltages, and its invalid-action penalty on the action the agent
  sent (the paper's ``|V_res|`` of the agent's action), not on what a faulty link delivered: faults change
  what the agent sees and what its GFM does, never the score's definition.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxmg.dynamics.model import DeviceState, Model, Outputs, SetPoints, WarmStart, advance, build_model
from jaxmg.env.arming import alarm, filter_gain
from jaxmg.env.attacks import (
    AttackScenario,
    AttackSequences,
    TestDistribution,
    TestFamily,
    attack_started,
    parse_attack_pool,
    parse_test_distribution,
    parse_test_families,
    set_point_offsets,
)
from jaxmg.env.events import BenignEvent, event_inputs
from jaxmg.errors import DataError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, Case, load_case
from jaxmg.grid.tables import PHASES

CONFIG_FILE = "environment.toml"
# Where ``make`` lists each agent's GFM among its inverters; its observation's GFM-bus phases follow.
GFM_SLOT = 0
# The longest delay of a correction on its way to the GFM, in control steps (the state's buffer holds this many
# past actions besides the current one).
MAX_CORRECTION_DELAY = 3
# "absolute": the action is the correction (the paper's); "incremental": the action moves the correction.
ACTION_MODES = ("absolute", "incremental")
# --- benign events (jaxmg.env.events) ---
# ``reset`` draws the episode's event with ``fold_in(reset key, EVENT_STREAM)``: a stream of its own, so the
# attack's index and the faults' key are drawn exactly as before events existed.
EVENT_STREAM = 0x6576656E  # "even"


@dataclass(frozen=True)
class EnvConfig:
    """The environment's static settings (from the case's ``environment.toml``)."""

    case_name: str
    control_interval_s: float
    integration_step_s: float
    episode_steps: int
    v_correction_scale_pu: float
    observe_previous_action: bool
    action_mode: str  # one of ACTION_MODES: what an action means (module docstring)
    action_increment: float  # "incremental": the largest change of the correction per step, share of full scale
    invalid_action_weight: float
    voltage_weight: float
    band: float
    test_attacks: TestDistribution
    test_families: tuple[TestFamily, ...]  # the evaluation suite's held-out families (evaluate.benchmark)
    # +-Hz around the nominal frequency that a family judged by "voltage_and_frequency" must return inside
    # (``[evaluation] frequency_band_hz``; None when the case gives none, and then no family may ask for it)
    frequency_band_hz: float | None = None
    observation_history: int = 1  # readings of V / V_ss in an observation: the newest and the ones before it
    # pu of V / V_ss: an owner's corrections stay 0 until a bus's filtered deviation exceeds it (jaxmg.env.arming);
    # 0: always armed (the paper's). A controller's setting, not the case's: ``make(..., arming_level=)`` sets it.
    arming_level: float = 0.0
    arming_filter_s: float = 0.0  # s: the time constant of the alarm's low-pass (0: the newest reading alone)

    @property
    def arming_alpha(self) -> float:
        """The alarm filter's gain per control step (jaxmg.env.arming.filter_gain)."""
        return filter_gain(self.control_interval_s, self.arming_filter_s)

    @property
    def steps_per_interval(self) -> int:
        return round(self.control_interval_s / self.integration_step_s)


def _positive(table: dict[str, Any], key: str, path: Path, section: str) -> float:
    value = table.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise DataError(path, None, f"{section}.{key}", value, "must be a positive number")
    return float(value)


def _section(data: dict[str, Any], name: str, path: Path) -> dict[str, Any]:
    if not isinstance(data.get(name), dict):
        raise DataError(path, None, name, None, "missing section")
    return data[name]


def load_env_config(case: Case) -> tuple[EnvConfig, AttackScenario]:
    """The environment settings and the training attack pool of ``case``."""
    path = case.folder / CONFIG_FILE
    if not path.is_file():
        raise DataError(path, None, "(file)", None, f"case {case.name} has no environment file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise DataError(path, None, "(toml)", None, str(error)) from None
    timing, action, reward = (_section(data, name, path) for name in ("timing", "action", "reward"))
    interval = _positive(timing, "control_interval_s", path, "timing")
    step = _positive(timing, "integration_step_s", path, "timing")
    if abs(interval / step - round(interval / step)) > 1e-9 or step > interval:
        raise DataError(path, None, "timing.integration_step_s", step, f"must divide control_interval_s {interval}")
    episode_steps = timing.get("episode_steps")
    if isinstance(episode_steps, bool) or not isinstance(episode_steps, int) or episode_steps < 1:
        raise DataError(path, None, "timing.episode_steps", episode_steps, "must be a positive integer")
    observe = action.get("observe_previous_action")
    if not isinstance(observe, bool):
        raise DataError(path, None, "action.observe_previous_action", observe, "must be true or false")
    mode = action.get("mode", "absolute")
    if mode not in ACTION_MODES:
        raise DataError(path, None, "action.mode", mode, f"must be one of {list(ACTION_MODES)}")
    increment = _positive(action, "increment", path, "action") if "increment" in action else 1.0
    if increment > 1:
        raise DataError(path, None, "action.increment", increment, "is a share of the full correction: at most 1")
    band = _positive(reward, "band", path, "reward")
    if band >= 1:
        raise DataError(path, None, "reward.band", band, "is a fraction of the voltage: must be below 1")
    arming_filter_s = action.get("arming_filter_s", 0.0)
    if isinstance(arming_filter_s, bool) or not isinstance(arming_filter_s, int | float) or not arming_filter_s >= 0:
        raise DataError(path, None, "action.arming_filter_s", arming_filter_s, "must be a non-negative number of s")
    gfm_numbers = tuple(g.number for g in case.gfms)
    test_attacks = parse_test_distribution(data, gfm_numbers, path)  # first: the families inherit its keys
    families = parse_test_families(data, gfm_numbers, path)
    frequency_band_hz = None
    if "evaluation" in data:
        evaluation = _section(data, "evaluation", path)
        frequency_band_hz = _positive(evaluation, "frequency_band_hz", path, "evaluation")
    for family in families:
        if family.criterion == "voltage_and_frequency" and frequency_band_hz is None:
            raise DataError(
                path,
                None,
                f"test_families.{family.name}.criterion",
                family.criterion,
                "needs [evaluation] frequency_band_hz",
            )
    config = EnvConfig(
        case_name=case.name,
        control_interval_s=interval,
        integration_step_s=step,
        episode_steps=episode_steps,
        v_correction_scale_pu=_positive(action, "v_correction_scale_pu", path, "action"),
        observe_previous_action=observe,
        action_mode=mode,
        action_increment=increment,
        invalid_action_weight=_positive(reward, "invalid_action_weight", path, "reward"),
        voltage_weight=_positive(reward, "voltage_weight", path, "reward"),
        band=band,
        test_attacks=test_attacks,
        test_families=families,
        frequency_band_hz=frequency_band_hz,
        arming_filter_s=float(arming_filter_s),
    )
    for family in config.test_families:
        for name, value in family.faults:
            if name not in Faults.__dataclass_fields__:
                known = sorted(Faults.__dataclass_fields__)
                raise DataError(path, None, f"test_families.{family.name}.faults.{name}", value, f"not one of {known}")
    return config, parse_attack_pool(data, gfm_numbers, path)


@struct.dataclass
class Faults:
    """Measurement and communication faults, per agent (every field ``(n_agents,)``); see the module docstring."""

    noise_std: jax.Array  # pu of V / V_ss: Gaussian noise on every observed phase voltage, drawn each step
    bias: jax.Array  # pu of V / V_ss: a constant offset on every observed phase voltage
    stuck_start_s: jax.Array  # s: observations after this time stay frozen at the last one delivered (inf: never)
    dropout_prob: jax.Array  # probability per step that the agent gets its previous (stale) observation again
    spoof_offset: jax.Array  # pu of V / V_ss: false data added to the agent's observed voltages ...
    spoof_start_s: jax.Array  # s: ... from this time on (inf: never)
    correction_delay: jax.Array  # int32, control steps (0..MAX_CORRECTION_DELAY): age of the action the GFM receives
    correction_drop_prob: jax.Array  # probability per step that the correction is lost (the GFM keeps the last one)

    @classmethod
    def none(cls, n_agents: int, dtype: jnp.dtype = jnp.float32) -> Faults:
        """No fault at all: the environment behaves, to the bit, as without faults."""
        zeros = jnp.zeros(n_agents, dtype)
        never = jnp.full(n_agents, jnp.inf, dtype)
        return cls(
            noise_std=zeros,
            bias=zeros,
            stuck_start_s=never,
            dropout_prob=zeros,
            spoof_offset=zeros,
            spoof_start_s=never,
            correction_delay=jnp.zeros(n_agents, jnp.int32),
            correction_drop_prob=zeros,
        )

    def check(self, n_agents: int) -> None:
        """Shapes and dtypes, at the boundary (values are not checked: they may be traced)."""
        fields = {name: getattr(self, name) for name in self.__dataclass_fields__}
        chex.assert_shape(list(fields.values()), (n_agents,))
        chex.assert_type(self.correction_delay, jnp.int32)
        for name, value in fields.items():
            if name != "correction_delay" and not jnp.issubdtype(jnp.asarray(value).dtype, jnp.floating):
                raise TypeError(f"Faults.{name} must be floating point, is {jnp.asarray(value).dtype}")


@struct.dataclass
class EnvParams:
    """Everything ``reset``/``step`` read that is not static; batch or differentiate any leaf."""

    model: Model
    scenarios: AttackScenario  # (K,) the attacks ``reset`` draws from, uniformly
    v_steady: jax.Array  # (n_agents, max_inverters_per_agent, 3) pre-attack terminal magnitudes, 1 where padded
    v_correction_scale: jax.Array  # pu per unit of action
    invalid_action_weight: jax.Array
    voltage_weight: jax.Array
    band: jax.Array
    tracking_weight: jax.Array  # per pu: after the attack, the penalty on deviations inside the band (0: the paper's)
    faults: Faults  # measurement and communication faults (all off by default): ``with_faults`` replaces them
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
    dtype = params.v_steady.dtype
    unknown = set(fields) - set(Faults.__dataclass_fields__)
    if unknown:
        raise TypeError(f"Faults has no field {sorted(unknown)}")
    cast = {
        name: jnp.broadcast_to(jnp.asarray(value, jnp.int32 if name == "correction_delay" else dtype), (n_agents,))
        for name, value in fields.items()
    }
    faults = faults.replace(**cast)
    faults.check(n_agents)
    return params.replace(faults=faults)


def faults_in_axes(params: EnvParams, axis: int = 0) -> EnvParams:
    """``in_axes`` for ``vmap`` over a batch of ``params`` that differ only in their faults."""
    return jax.tree_util.tree_map(lambda _: None, params).replace(
        faults=jax.tree_util.tree_map(lambda _: axis, params.faults)
    )


@struct.dataclass
class EnvState:
    device: DeviceState
    outputs: Outputs  # the network solution at ``device``
    warm: WarmStart
    scenario: AttackScenario  # this episode's attack
    time_step: jax.Array  # int32: control steps taken
    previous_action: jax.Array  # (n_agents,) the action the agent sent last
    voltage: jax.Array  # (n_agents, max_inverters_per_agent, 3) last true terminal magnitudes, pu
    key: jax.Array  # typed PRNG key of the faults' randomness, split every step
    observed: jax.Array  # (n_agents, max_inverters_per_agent, 3) V / V_ss as last observed, faults included
    sent_actions: jax.Array  # (n_agents, MAX_CORRECTION_DELAY + 1) the actions sent, newest first
    applied_action: jax.Array  # (n_agents,) the action whose correction the GFM holds (what reached it)
    # (n_agents, observation_history - 1, max_inverters_per_agent, 3): the readings before ``observed``, newest first
    past_observed: jax.Array
    armed: jax.Array  # (n_agents,) bool: whether the owner's alarm has fired (jaxmg.env.arming); latched
    alarm_filter: jax.Array  # (n_agents, max_inverters_per_agent) the alarm's filtered bus deviations, pu
    event: BenignEvent = struct.field(default_factory=BenignEvent.none)  # this episode's benign event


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
        key = jax.random.key(0) if key is None else _typed_key(key)
        key, reading_key = jax.random.split(key)
        ratio = params.v_steady / params.v_steady
        zeros = jnp.zeros(self.n_agents, params.v_steady.dtype)
        observed = self.measure(ratio, ratio, reading_key, jnp.zeros((), ratio.dtype), params, hold=False)
        state = EnvState(
            device=model.steady_state,
            outputs=model.steady_outputs,
            warm=model.steady_warm,
            scenario=scenario,
            time_step=jnp.int32(0),
            previous_action=zeros,
            voltage=params.v_steady,
            key=key,
            observed=observed,
            sent_actions=jnp.zeros((self.n_agents, MAX_CORRECTION_DELAY + 1), zeros.dtype),
            applied_action=zeros,
            # Before the first step the grid has been at its steady state: every earlier reading is the first.
            past_observed=jnp.repeat(observed[:, None], self.config.observation_history - 1, axis=1),
            armed=jnp.full(self.n_agents, self.config.arming_level <= 0),
            alarm_filter=jnp.zeros(observed.shape[:2], observed.dtype),
            event=BenignEvent.none(dtype=params.v_steady.dtype) if event is None else event,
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
        """One control interval without the automatic reset."""
        chex.assert_shape(action, (self.n_agents,))
        config = self.config
        # A non-finite action is a failed step: the physics runs without that agent's correction, so nothing
        # non-finite enters the state, the observation or the reward, and the episode terminates.
        action_valid = jnp.all(jnp.isfinite(action))
        action = jnp.where(jnp.isfinite(action), jnp.clip(action, -1.0, 1.0), 0.0)
        if config.action_mode == "incremental":
            # The owner's integrator: the correction it sends moves by at most ``action_increment`` per step.
            action = jnp.clip(state.previous_action + config.action_increment * action, -1.0, 1.0)
        # The owner's alarm, on the readings the action was chosen from: silent owners send no correction (and,
        # incremental, their integrator stays at 0).
        armed_now, alarm_filter = alarm(
            state.armed, state.alarm_filter, state.observed, config.arming_level, config.arming_alpha
        )
        action = jnp.where(armed_now, action, 0.0)
        key, reading_key, drop_key = jax.random.split(state.key, 3)
        sent_actions, applied_action = self.deliver(state, action, drop_key, params)
        device, outputs, warm, status = advance(
            params.model, state.device, state.outputs, state.warm, self.set_points(state, applied_action, params)
        )
        voltage = self.agent_voltages(outputs.terminal_voltage, params)
        ok = status.converged & jnp.all(jnp.isfinite(voltage))
        voltage = jnp.where(ok, voltage, state.voltage)
        time_step = state.time_step + 1
        t_end = time_step * config.control_interval_s
        attacked = attack_started(state.scenario, t_end, config.integration_step_s)
        # The reward sees the true voltages and the action the agent sent (module docstring).
        reward = self.reward(voltage, action, attacked, params)
        ratio = voltage / params.v_steady
        next_state = EnvState(
            device=device,
            outputs=outputs,
            warm=warm,
            scenario=state.scenario,
            time_step=time_step,
            previous_action=action,
            voltage=voltage,
            key=key,
            observed=self.measure(
                ratio, state.observed, reading_key, t_end, params, hold=True, offset=self.sensor_offset(state, params)
            ),
            sent_actions=sent_actions,
            applied_action=applied_action,
            past_observed=jnp.concatenate([state.observed[:, None], state.past_observed], axis=1)[
                :, : self.config.observation_history - 1
            ],
            armed=armed_now,
            alarm_filter=alarm_filter,
            event=state.event,
        )
        truncated = time_step >= config.episode_steps
        info = {
            "global_reward": jnp.sum(reward),
            "voltage": voltage,
            "frequency": outputs.frequency,
            "gfm_p": outputs.p,
            "gfm_q": outputs.q,
            "attacked": attacked,
            "converged": ok,
            "action_valid": action_valid,
            "action": action,
            "armed": armed_now,
            "applied_correction": applied_action * params.v_correction_scale,
            "max_iterations": status.max_iterations,
            "time_s": t_end,
        }
        terminated = ~(ok & action_valid)
        return self.observe(next_state, params), next_state, reward, terminated, truncated, info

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

    def deliver(
        self, state: EnvState, action: jax.Array, key: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, jax.Array]:
        """The communication faults: (the actions sent, newest first, with ``action`` pushed; the action each GFM
        applies this interval), after ``correction_delay`` and ``correction_drop_prob``."""
        faults = params.faults
        sent = jnp.concatenate([action[:, None], state.sent_actions[:, :-1]], axis=1)
        delay = jnp.clip(faults.correction_delay, 0, MAX_CORRECTION_DELAY)
        arrived = jnp.take_along_axis(sent, delay[:, None], axis=1)[:, 0]
        dropped = jax.random.uniform(key, (self.n_agents,), faults.correction_drop_prob.dtype) < (
            faults.correction_drop_prob
        )
        return sent, jnp.where(dropped, state.applied_action, arrived)

    def measure(
        self,
        ratio: jax.Array,
        previous: jax.Array,
        key: jax.Array,
        time_s: jax.Array,
        params: EnvParams,
        *,
        hold: bool,
        offset: jax.Array | float = 0.0,
    ) -> jax.Array:
        """The measurement faults: what the agents observe of the true ``ratio`` V / V_ss at ``time_s``, given
        their ``previous`` observation (held on dropout or a stuck sensor when ``hold``), real buses only;
        ``offset`` is a searched false-data offset on the reading (:meth:`sensor_offset`)."""
        faults = params.faults
        noise_key, dropout_key = jax.random.split(key)
        dt = self.config.integration_step_s
        per_agent = (slice(None), None, None)
        spoof = jnp.where(time_s > faults.spoof_start_s - 0.5 * dt, faults.spoof_offset, 0.0)
        noise = faults.noise_std[per_agent] * jax.random.normal(noise_key, ratio.shape, ratio.dtype)
        reading = ratio + noise + faults.bias[per_agent] + spoof[per_agent] + offset
        if hold:
            stale = jax.random.uniform(dropout_key, (self.n_agents,), faults.dropout_prob.dtype) < faults.dropout_prob
            stuck = time_s > faults.stuck_start_s + 0.5 * dt
            reading = jnp.where((stale | stuck)[per_agent], previous, reading)
        return jnp.where(jnp.asarray(self.inverter_mask)[..., None], reading, ratio)

    def sensor_offset(self, state: EnvState, params: EnvParams) -> jax.Array | float:
        """The searched false data on the reading at the end of this interval (``params.attack_sequences``)."""
        sequences = params.attack_sequences
        return 0.0 if sequences is None else sequences.sensor[state.time_step]

    def observe(self, state: EnvState, params: EnvParams) -> jax.Array:
        """(n_agents, observation_size): V / V_ss at the agent's (padded) phases as observed (measurement faults
        included), the newest reading and then the ``observation_history - 1`` before it [, its previous action]."""
        readings = jnp.concatenate([state.observed[:, None], state.past_observed], axis=1)
        normalized = readings.reshape(self.n_agents, self.observed_voltage_width)
        if self.config.observe_previous_action:
            return jnp.concatenate([normalized, state.previous_action[:, None]], axis=-1)
        return normalized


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
    extra = {} if solve_tol is None else {"solve_tol": solve_tol}
    model = build_model(case, dt=config.integration_step_s, dtype=dtype, **extra)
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
    "MAX_CORRECTION_DELAY",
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
