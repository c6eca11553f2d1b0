"""Each microgrid owner's deployable policy: its own actor and observation statistics, nothing else.

:func:`export_owner_policies` plays the training coordinator handing every owner its own agent: from a
restored training state it writes one ``<MG>.npz`` per microgrid (the actor's weights, the observation
normalization, the action scale, and which inverters it observes; a communicating policy's message encoder and
neighbours; a consensus base controller's gains and neighbours). A policy federate loads exactly one of
these files, so no process of the replay holds another owner's actor. :class:`OwnerPolicy` evaluates the
deterministic action (``tanh`` of the actor's mean) in NumPy, the same arithmetic as
:meth:`jaxmg.rl.trainer.Trainer.policy_action`.
"""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxmg import outputs
from jaxmg.env.actions import consensus_update, gfm_bus_error, residual_increment
from jaxmg.env.arming import alarm, filter_gain
from jaxmg.env.environment import MicrogridEnv
from jaxmg.errors import InputError
from jaxmg.rl.normalization import CLIP
from jaxmg.rl.trainer import Trainer, TrainState
from validate.cosim.protocol import PHASES_PER_INVERTER

FORMAT = "jaxmg-owner-policy-2"
INTEGRAL_FORMAT = "jaxmg-owner-integral-1"
NORMALIZE_EPS = 1e-8  # the epsilon of jaxmg.rl.normalization.normalize


class PolicyFileError(InputError):
    """An owner policy file is missing, of another format, or inconsistent."""


@dataclass(frozen=True)
class OwnerPolicy:
    microgrid: str
    agent: int
    inverters: tuple[int, ...]  # the inverters it observes (positions in inverter order), its GFM first
    kernels: tuple[np.ndarray, ...]  # Dense layers, input to output
    biases: tuple[np.ndarray, ...]
    obs_mean: np.ndarray
    obs_std: np.ndarray  # sqrt(variance + eps), as the trainer normalizes
    v_correction_scale_pu: float
    observe_previous_action: bool
    # 0: the action is the correction (absolute); else the most the correction moves per step (incremental mode)
    action_increment: float = 0.0
    observation_history: int = 1  # readings of its voltages in an observation, the newest first
    arming_level: float = 0.0  # pu: the owner's voltage alarm (jaxmg.env.arming); 0: always armed
    arming_filter_s: float = 0.0  # s: the alarm filter's time constant
    # Inverters per reading in its observation: the largest microgrid's (the environment pads a smaller
    # microgrid's readings with steady-state ratios of 1); 0: its own.
    padded_inverters: int = 0
    # Learned messages (jaxmg.rl.messages): its message encoder's Dense layers (none: it sends no messages), the
    # owners it listens to, how it combines what they send, and its messages' privacy (clip norm 0: none).
    encoder_kernels: tuple[np.ndarray, ...] = ()
    encoder_biases: tuple[np.ndarray, ...] = ()
    neighbours: tuple[str, ...] = ()
    listening: str = "mean"
    message_clip_norm: float = 0.0
    message_noise_multiplier: float = 0.0
    # The consensus base controller under its increments (jaxmg.env.actions.ConsensusBase; both gains 0: none):
    # its gains, the owners whose last corrections it reads, their agent indices (what a late correction's draw
    # is about) and their weights a_ij, in the same order, the share of the coupling a late one gets, and whether
    # a lost one is held at its last value (OwnerController keeps it) in place of dropping out of the term, the
    # dead band inside which its learned increment is 0, and the error gain while its GFM reads back another
    # correction than the one it sent last (0: base_error_gain always).
    base_error_gain: float = 0.0
    base_coupling: float = 0.0
    base_neighbours: tuple[str, ...] = ()
    base_neighbour_agents: tuple[int, ...] = ()
    base_weights: tuple[float, ...] = ()
    base_late_share: float = 1.0
    base_hold_lost: bool = False
    base_dead_band: float = 0.0
    base_readback_gain: float = 0.0

    def correction(
        self,
        observation: np.ndarray,
        previous: float,
        heard: np.ndarray | None = None,
        base_error: float | None = None,
    ) -> float:
        """The correction, as a share of the scale in [-1, 1], the owner sends after its previous one
        ``previous``: the action itself, or the previous correction moved by it (the env's action modes); with
        a consensus base, ``base_error`` is its GFM bus's error read, inside whose dead band the action is 0
        (:func:`jaxmg.env.actions.residual_increment`)."""
        action = float(np.clip(self.action(observation, heard), -1.0, 1.0))
        if base_error is not None:
            action = float(residual_increment(np.array([action]), np.array([base_error]), self.base_dead_band)[0])
        if self.action_increment:
            return float(np.clip(previous + self.action_increment * action, -1.0, 1.0))
        return action

    @property
    def has_base(self) -> bool:
        """Whether its increments move a consensus base controller's correction (:meth:`held`)."""
        return self.base_error_gain > 0 or self.base_coupling > 0

    def held(
        self,
        reading: np.ndarray,
        previous: float,
        corrections: Sequence[float | None],
        late: Sequence[bool] = (),
        own_link_late: bool = False,
    ) -> float:
        """The correction its action moves (:meth:`jaxmg.env.environment.MicrogridEnv.held_correction`): its
        ``previous`` one after the consensus base's step on this interval's ``reading`` (its V/V_ss values, GFM
        bus first) and its neighbours' ``corrections`` as they arrived (in ``base_neighbours``' order; None: lost,
        out of this interval's consensus term; ``late``: which came late, coupled at ``base_late_share``, none if
        empty); its error integrated at ``base_readback_gain`` if that is set and ``own_link_late`` (its GFM read
        back another correction than ``previous``); ``previous`` itself without a base."""
        if not self.has_base:
            return previous
        if len(corrections) != len(self.base_neighbours):
            count = len(self.base_neighbours)
            raise ValueError(f"{self.microgrid}: {len(corrections)} corrections for {count} neighbours")
        # Row 0 is this owner, which reads every neighbour (rows 1..) and whose own error alone counts.
        last = np.array([previous, *[0.0 if c is None else c for c in corrections]], np.float64)
        error, gain, adjacency = np.zeros_like(last), np.zeros_like(last), np.zeros((last.size, last.size))
        error[0] = gfm_bus_error(np.asarray(reading, np.float64)[:PHASES_PER_INVERTER])
        gain[0] = self.base_readback_gain if own_link_late and self.base_readback_gain > 0 else self.base_error_gain
        adjacency[0, 1:] = [0.0 if c is None else w for c, w in zip(corrections, self.base_weights, strict=True)]
        if late:
            adjacency[0, 1:] *= np.where(np.asarray(late, bool), self.base_late_share, 1.0)
        moved = consensus_update(last, error, adjacency, gain, self.base_coupling, self.v_correction_scale_pu)
        return float(moved[0])

    @property
    def message_size(self) -> int:
        """The entries of the messages it sends (0: none)."""
        return self.encoder_kernels[-1].shape[1] if self.encoder_kernels else 0

    @property
    def heard_size(self) -> int:
        """The entries its actor reads beside its observation: the mean message and the share that arrived."""
        return self.message_size + 1 if self.message_size else 0

    @property
    def observation_size(self) -> int:
        return self.kernels[0].shape[0] - self.heard_size

    @property
    def voltage_width(self) -> int:
        """The phase voltages it observes: its topic's width."""
        return PHASES_PER_INVERTER * len(self.inverters)

    @property
    def reading_width(self) -> int:
        """The width of one reading in its observation, padding included."""
        return PHASES_PER_INVERTER * max(self.padded_inverters, len(self.inverters))

    def normalized(self, observation: np.ndarray) -> np.ndarray:
        """One observation (its V/V_ss values [, previous action]) as the trainer normalizes it."""
        x = np.asarray(observation, np.float64)
        if x.shape != (self.observation_size,):
            raise ValueError(f"{self.microgrid}: observation of shape {x.shape}, expected ({self.observation_size},)")
        return np.clip((x - self.obs_mean) / self.obs_std, -CLIP, CLIP)

    def action(self, observation: np.ndarray, heard: np.ndarray | None = None) -> float:
        """The deterministic action in [-1, 1] for one observation, and what it hears from its neighbours when
        it listens to messages (:meth:`OwnerController.hear`)."""
        x = self.normalized(observation)
        if self.heard_size:
            if heard is None or np.shape(heard) != (self.heard_size,):
                raise ValueError(f"{self.microgrid}: its actor reads {self.heard_size} entries of what it hears")
            x = np.concatenate([x, heard])
        out = _dense_layers(self.kernels, self.biases, x)
        return float(np.tanh(out[: out.shape[0] // 2][0]))

    def message(self, observation: np.ndarray, age: int) -> np.ndarray:
        """The message it sends about the reading ``age`` intervals old in ``observation`` (before privacy)."""
        width = self.reading_width
        reading = self.normalized(observation)[age * width : (age + 1) * width]
        return np.tanh(_dense_layers(self.encoder_kernels, self.encoder_biases, reading))

    def save(self, path: Path) -> None:
        arrays = {f"kernel_{k}": w for k, w in enumerate(self.kernels)}
        arrays |= {f"bias_{k}": b for k, b in enumerate(self.biases)}
        arrays |= {f"encoder_kernel_{k}": w for k, w in enumerate(self.encoder_kernels)}
        arrays |= {f"encoder_bias_{k}": b for k, b in enumerate(self.encoder_biases)}
        outputs.write_npz(
            path,
            format=FORMAT,
            microgrid=self.microgrid,
            agent=self.agent,
            inverters=np.array(self.inverters, np.int64),
            obs_mean=self.obs_mean,
            obs_std=self.obs_std,
            v_correction_scale_pu=self.v_correction_scale_pu,
            observe_previous_action=self.observe_previous_action,
            action_increment=self.action_increment,
            observation_history=self.observation_history,
            arming_level=self.arming_level,
            arming_filter_s=self.arming_filter_s,
            padded_inverters=self.padded_inverters,
            neighbours=np.array(self.neighbours, dtype=np.str_),
            listening=self.listening,
            message_clip_norm=self.message_clip_norm,
            message_noise_multiplier=self.message_noise_multiplier,
            base_error_gain=self.base_error_gain,
            base_coupling=self.base_coupling,
            base_neighbours=np.array(self.base_neighbours, dtype=np.str_),
            base_neighbour_agents=np.array(self.base_neighbour_agents, np.int64),
            base_weights=np.array(self.base_weights, np.float64),
            base_late_share=self.base_late_share,
            base_hold_lost=self.base_hold_lost,
            base_dead_band=self.base_dead_band,
            base_readback_gain=self.base_readback_gain,
            **arrays,
        )

    @classmethod
    def load(cls, path: Path) -> OwnerPolicy:
        path = Path(path)
        if not path.is_file():
            raise PolicyFileError(f"{path}: no such owner policy file")
        try:
            data = np.load(path)
        except (OSError, ValueError, zipfile.BadZipFile) as error:
            raise PolicyFileError(f"{path}: not an owner policy file ({error})") from None
        with data:
            if "format" not in data or str(data["format"]) != FORMAT:
                raise PolicyFileError(f"{path}: field 'format' is not {FORMAT!r}")
            required = ("microgrid", "agent", "inverters", "obs_mean", "obs_std", "kernel_0", "bias_0")
            missing = [f for f in required if f not in data]
            if missing:
                raise PolicyFileError(f"{path}: field {missing[0]!r} is missing")
            n = sum(1 for key in data.files if key.startswith("kernel_"))
            kernels = tuple(np.asarray(data[f"kernel_{k}"], np.float64) for k in range(n))
            biases = tuple(np.asarray(data[f"bias_{k}"], np.float64) for k in range(n))
            m = sum(1 for key in data.files if key.startswith("encoder_kernel_"))
            encoder_kernels = tuple(np.asarray(data[f"encoder_kernel_{k}"], np.float64) for k in range(m))
            encoder_biases = tuple(np.asarray(data[f"encoder_bias_{k}"], np.float64) for k in range(m))
            policy = cls(
                microgrid=str(data["microgrid"]),
                agent=int(data["agent"]),
                inverters=tuple(int(k) for k in np.atleast_1d(data["inverters"])),
                kernels=kernels,
                biases=biases,
                obs_mean=np.asarray(data["obs_mean"], np.float64),
                obs_std=np.asarray(data["obs_std"], np.float64),
                v_correction_scale_pu=float(data["v_correction_scale_pu"]),
                observe_previous_action=bool(data["observe_previous_action"]),
                action_increment=float(data["action_increment"]) if "action_increment" in data else 0.0,
                observation_history=int(data["observation_history"]) if "observation_history" in data else 1,
                arming_level=float(data["arming_level"]) if "arming_level" in data else 0.0,
                arming_filter_s=float(data["arming_filter_s"]) if "arming_filter_s" in data else 0.0,
                padded_inverters=int(data["padded_inverters"]) if "padded_inverters" in data else 0,
                encoder_kernels=encoder_kernels,
                encoder_biases=encoder_biases,
                neighbours=tuple(str(n) for n in np.atleast_1d(data["neighbours"])) if m else (),
                listening=str(data["listening"]) if m else "mean",
                message_clip_norm=float(data["message_clip_norm"]) if m else 0.0,
                message_noise_multiplier=float(data["message_noise_multiplier"]) if m else 0.0,
                **_base_fields_of(data),
            )
        _check_base(policy, path)
        if policy.obs_mean.shape != (policy.observation_size,) or not np.all(np.isfinite(policy.obs_std)):
            raise PolicyFileError(f"{path}: field 'obs_mean'/'obs_std' does not match the actor's input")
        expected = policy.reading_width * policy.observation_history + int(policy.observe_previous_action)
        if expected != policy.observation_size:
            raise PolicyFileError(
                f"{path}: field 'inverters' = {list(policy.inverters)} gives {expected} observations, "
                f"the actor takes {policy.observation_size}"
            )
        return policy


def _check_base(policy: OwnerPolicy, path: Path) -> None:
    """Raise :class:`PolicyFileError`, in one line naming the field, if a policy file's consensus base is
    inconsistent: a neighbour list of another length, another owner's index that is its own, or a late share
    outside [0, 1]."""
    expected = len(policy.base_neighbours)
    for field_name in ("base_weights", "base_neighbour_agents"):
        count = len(getattr(policy, field_name))
        if count != expected and (count or field_name == "base_weights"):  # a file before the agents: none
            raise PolicyFileError(f"{path}: field {field_name!r} has {count} entries for {expected} base_neighbours")
    if policy.agent in policy.base_neighbour_agents or any(j < 0 for j in policy.base_neighbour_agents):
        raise PolicyFileError(f"{path}: field 'base_neighbour_agents' = {list(policy.base_neighbour_agents)}")
    if not 0.0 <= policy.base_late_share <= 1.0:
        raise PolicyFileError(f"{path}: field 'base_late_share' = {policy.base_late_share!r} is not in [0, 1]")
    if not 0.0 <= policy.base_dead_band < 1.0:
        raise PolicyFileError(f"{path}: field 'base_dead_band' = {policy.base_dead_band!r} is not in [0, 1)")
    if not policy.base_readback_gain >= 0.0:
        raise PolicyFileError(f"{path}: field 'base_readback_gain' = {policy.base_readback_gain!r} is below 0")
    for field_name in ("base_dead_band", "base_readback_gain"):
        if getattr(policy, field_name) > 0 and not policy.has_base:
            raise PolicyFileError(f"{path}: field {field_name!r} needs a base ('base_error_gain' or 'base_coupling')")
    for field_name, is_set in (
        ("base_late_share", policy.base_late_share != 1.0),
        ("base_hold_lost", policy.base_hold_lost),
    ):
        if is_set and not policy.base_neighbour_agents:
            raise PolicyFileError(f"{path}: field {field_name!r} needs 'base_neighbour_agents'")


def _base_fields_of(data) -> dict:
    """A policy file's consensus base (none in a file without one)."""
    if "base_error_gain" not in data:
        return {}
    return {
        "base_error_gain": float(data["base_error_gain"]),
        "base_coupling": float(data["base_coupling"]),
        "base_neighbours": tuple(str(n) for n in np.atleast_1d(data["base_neighbours"])),
        "base_weights": tuple(float(w) for w in np.atleast_1d(data["base_weights"])),
        **(
            {
                "base_neighbour_agents": tuple(int(j) for j in np.atleast_1d(data["base_neighbour_agents"])),
                "base_late_share": float(data["base_late_share"]),
            }
            if "base_late_share" in data
            else {}
        ),
        **({"base_hold_lost": bool(data["base_hold_lost"])} if "base_hold_lost" in data else {}),
        **({"base_dead_band": float(data["base_dead_band"])} if "base_dead_band" in data else {}),
        **({"base_readback_gain": float(data["base_readback_gain"])} if "base_readback_gain" in data else {}),
    }


@dataclass(frozen=True)
class IntegralOwner:
    """An owner running the integral controller (:func:`jaxmg.env.controllers.integral_controller`) instead of a
    trained actor: ``u <- clip(u + gain (1 - mean(V / V_ss of its GFM bus)) / scale, -1, 1)``, silenced (and its
    integrator held at 0) until its voltage alarm fires. Same interface as :class:`OwnerPolicy` for a federate."""

    microgrid: str
    agent: int
    inverters: tuple[int, ...]
    gain: float
    v_correction_scale_pu: float
    arming_level: float = 0.0
    arming_filter_s: float = 0.0
    observe_previous_action: bool = False
    observation_history: int = 1

    @property
    def voltage_width(self) -> int:
        return PHASES_PER_INVERTER * len(self.inverters)

    @property
    def reading_width(self) -> int:
        """The width of one reading in its observation: its own phases (it reads only its GFM bus's)."""
        return self.voltage_width

    def correction(self, observation: np.ndarray, previous: float) -> float:
        error = float(gfm_bus_error(observation[:PHASES_PER_INVERTER]))  # its GFM bus: the reading's first three
        return float(np.clip(previous + self.gain * error / self.v_correction_scale_pu, -1.0, 1.0))

    def save(self, path: Path) -> None:
        outputs.write_npz(
            path,
            format=INTEGRAL_FORMAT,
            microgrid=self.microgrid,
            agent=self.agent,
            inverters=np.array(self.inverters, np.int64),
            gain=self.gain,
            v_correction_scale_pu=self.v_correction_scale_pu,
            arming_level=self.arming_level,
            arming_filter_s=self.arming_filter_s,
        )


def load_owner(path: Path) -> OwnerPolicy | IntegralOwner:
    """An owner's controller file: a trained actor (:class:`OwnerPolicy`) or the integral controller."""
    path = Path(path)
    try:
        with np.load(path) as data:
            integral = "format" in data and str(data["format"]) == INTEGRAL_FORMAT
            if integral:
                return IntegralOwner(
                    microgrid=str(data["microgrid"]),
                    agent=int(data["agent"]),
                    inverters=tuple(int(k) for k in np.atleast_1d(data["inverters"])),
                    gain=float(data["gain"]),
                    v_correction_scale_pu=float(data["v_correction_scale_pu"]),
                    arming_level=float(data["arming_level"]),
                    arming_filter_s=float(data["arming_filter_s"]),
                )
    except (OSError, ValueError, KeyError, zipfile.BadZipFile):
        pass  # OwnerPolicy.load names what is wrong
    return OwnerPolicy.load(path)


def export_integral_owners(env: MicrogridEnv, gain: float, out_dir: Path) -> list[Path]:
    """One integral-controller file per microgrid, at ``gain`` and ``env``'s alarm (its arming level)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for agent, name in enumerate(env.microgrid_names):
        owner = IntegralOwner(
            microgrid=name,
            agent=agent,
            inverters=tuple(env.agent_inverters[agent]),
            gain=float(gain),
            v_correction_scale_pu=float(env.config.v_correction_scale_pu),
            arming_level=float(env.config.arming_level),
            arming_filter_s=float(env.config.arming_filter_s),
        )
        path = out_dir / f"{name}.npz"
        owner.save(path)
        paths.append(path)
    return paths


def check_carried(trainer: Trainer) -> None:
    """Raise :class:`PolicyFileError`, in one line, if the owners' policy files cannot carry ``trainer``'s agents."""
    if trainer.centralized:
        raise PolicyFileError(
            "a centralized policy needs every microgrid's voltages; the owners' federates cannot run it "
            "(train with --mode fed or decentralized)"
        )
    if trainer.config.monotone_actor:
        raise PolicyFileError(
            "a monotone actor (--monotone-actor) is not a plain MLP; the owners' policy files carry only those"
        )


def export_owner_policies(env: MicrogridEnv, trainer: Trainer, state: TrainState, out_dir: Path) -> list[Path]:
    """Split a decentralized or federated training state into one owner policy file per microgrid."""
    import jax

    check_carried(trainer)
    out_dir.mkdir(parents=True, exist_ok=True)
    variance = np.asarray(state.stats.m2) / max(float(state.stats.count), 1.0)
    paths = []
    for agent, name in enumerate(env.microgrid_names):
        layers = jax.tree_util.tree_map(lambda leaf, a=agent: np.asarray(leaf[a], np.float64), state.agents.actor)
        dense = layers["params"]["MLP_0"]
        names = sorted(dense, key=lambda key: int(key.split("_")[1]))
        kernels = [dense[k]["kernel"] for k in names]
        if trainer.actor_mask is not None:
            # The actor's input mask (what it may not see), folded into its first layer: the same function.
            kernels[0] = kernels[0] * np.asarray(trainer.actor_mask, np.float64)[:, None]
        if trainer.vertical:
            # The vertical critic's combination, which the actor never reads (its rows are masked to zero).
            kernels[0] = kernels[0][: -trainer.combined_size]
        incremental = env.config.action_mode == "incremental"
        policy = OwnerPolicy(
            **_message_fields(trainer, state, agent),
            **_base_fields(env, agent),
            microgrid=name,
            agent=agent,
            inverters=tuple(env.agent_inverters[agent]),
            kernels=tuple(kernels),
            biases=tuple(dense[k]["bias"] for k in names),
            obs_mean=np.asarray(state.stats.mean[agent], np.float64),
            obs_std=np.sqrt(variance[agent] + NORMALIZE_EPS),
            v_correction_scale_pu=float(env.config.v_correction_scale_pu),
            observe_previous_action=bool(env.config.observe_previous_action),
            action_increment=float(env.config.action_increment) if incremental else 0.0,
            observation_history=int(env.config.observation_history),
            arming_level=float(env.config.arming_level),
            arming_filter_s=float(env.config.arming_filter_s),
            padded_inverters=int(env.max_inverters_per_agent),
        )
        path = out_dir / f"{name}.npz"
        policy.save(path)
        paths.append(path)
    return paths


def _dense_layers(kernels: Sequence[np.ndarray], biases: Sequence[np.ndarray], x: np.ndarray) -> np.ndarray:
    """An MLP's output (jaxmg.rl.networks.MLP): Dense layers with ReLU between them."""
    for k, (w, b) in enumerate(zip(kernels, biases, strict=True)):
        x = x @ w + b
        if k < len(kernels) - 1:
            x = np.maximum(x, 0.0)
    return x


def _layers(variables) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """The kernels and biases of a flax MLP's Dense layers, in order, as float64."""
    dense = variables["params"]["MLP_0"]
    names = sorted(dense, key=lambda key: int(key.split("_")[1]))
    return tuple(np.asarray(dense[k]["kernel"], np.float64) for k in names), tuple(
        np.asarray(dense[k]["bias"], np.float64) for k in names
    )


def _base_fields(env: MicrogridEnv, agent: int) -> dict:
    """An owner's consensus base: its gains, its neighbours and their weights (nothing without a base)."""
    base = env.config.consensus_base
    if base is None:
        return {}
    row, names = base.adjacency[agent], env.microgrid_names
    neighbours = [j for j in range(len(names)) if j != agent and row[j] > 0]
    return {
        "base_error_gain": float(base.error_gain),
        "base_coupling": float(base.consensus_gain),
        "base_neighbours": tuple(names[j] for j in neighbours),
        "base_neighbour_agents": tuple(neighbours),
        "base_weights": tuple(float(row[j]) for j in neighbours),
        "base_late_share": float(base.late_share),
        "base_hold_lost": bool(base.hold_lost),
        "base_dead_band": float(base.dead_band),
        "base_readback_gain": float(base.readback_gain),
    }


def _message_fields(trainer: Trainer, state: TrainState, agent: int) -> dict:
    """An owner's message encoder, neighbours, listening rule and privacy (nothing without messages)."""
    if not trainer.messaging or trainer.communication_graph is None:
        return {}
    import jax

    encoder = jax.tree_util.tree_map(lambda leaf: leaf[agent], state.agents.encoder)
    kernels, biases = _layers(encoder)
    names = trainer.env.microgrid_names
    graph = trainer.communication_graph[agent]
    config = trainer.config
    return {
        "encoder_kernels": kernels,
        "encoder_biases": biases,
        "neighbours": tuple(names[j] for j in range(len(names)) if j != agent and graph[j] > 0),
        "listening": config.message_listening,
        "message_clip_norm": config.message_dp_clip_norm,
        "message_noise_multiplier": config.message_dp_noise_multiplier,
    }


class OwnerController:
    """One owner's controller through an episode, as its federate runs it: from each interval's reading (its
    V / V_ss values, GFM bus first) to the correction it sends, with its memory (its previous correction, its
    earlier readings, its voltage alarm: :mod:`jaxmg.env.arming`, the environment's rule)."""

    def __init__(self, policy: OwnerPolicy | IntegralOwner, control_interval_s: float):
        self.policy = policy
        self.previous = 0.0
        self.past: list[np.ndarray] = []  # the readings before this one, newest first
        self.armed = np.array([policy.arming_level <= 0])
        self.filtered = np.zeros((1, len(policy.inverters)))
        self.alpha = filter_gain(control_interval_s, policy.arming_filter_s)
        # The last correction heard from each of its base's neighbours (0 before a neighbour's first).
        self.last_heard = [0.0] * len(policy.base_neighbours) if isinstance(policy, OwnerPolicy) else []

    def step(
        self,
        reading: np.ndarray,
        heard: np.ndarray | None = None,
        corrections: Sequence[float | None] = (),
        late: Sequence[bool] = (),
        own_link_late: bool = False,
    ) -> float:
        """The correction (a share of the scale in [-1, 1]) sent after this interval's ``reading``, what the
        owner heard from its neighbours in this interval when it listens to messages (:meth:`hear`), and their
        ``corrections`` as they arrived, and which came ``late``, when its policy has a consensus base
        (:meth:`OwnerPolicy.held`; a base that holds lost corrections takes the last one heard for a lost one, as
        late as one that came late), and whether its GFM read back over the last interval another correction than
        the one it sent last (``own_link_late``: its own set-point link late or lossy), where a base with a
        readback gain integrates at that gain."""
        policy = self.policy
        armed, filtered = alarm(
            self.armed, self.filtered, np.reshape(reading, (1, -1, 3)), policy.arming_level, self.alpha
        )
        self.armed, self.filtered = np.asarray(armed), np.asarray(filtered)
        obs = observation(reading, self.previous, policy, self.past)
        if isinstance(policy, OwnerPolicy):
            held = policy.held(reading, self.previous, *self.base_inputs(corrections, late), own_link_late)
            error = (
                float(gfm_bus_error(np.asarray(reading, np.float64)[:PHASES_PER_INVERTER])) if policy.has_base else None
            )
            correction = policy.correction(obs, held, heard, error) if self.armed[0] else 0.0
        else:
            correction = policy.correction(obs, self.previous) if self.armed[0] else 0.0
        self.previous = correction
        self.past = [np.asarray(reading), *self.past][: policy.observation_history - 1]
        return correction

    def base_inputs(
        self, corrections: Sequence[float | None], late: Sequence[bool] = ()
    ) -> tuple[Sequence[float | None], Sequence[bool]]:
        """Its neighbours' ``corrections`` (None: lost) and which came ``late``, as its consensus base couples
        them: as they are, or, when its base holds lost corrections, a lost one replaced by the last one it heard
        from that neighbour and counted late; it remembers what it hears."""
        policy = self.policy
        if not isinstance(policy, OwnerPolicy) or not policy.base_hold_lost or len(corrections) != len(self.last_heard):
            return corrections, late  # (OwnerPolicy.held refuses a count of corrections that is not its neighbours')
        stale = [c is None or (bool(late[k]) if late else False) for k, c in enumerate(corrections)]
        self.last_heard = [self.last_heard[k] if c is None else float(c) for k, c in enumerate(corrections)]
        return list(self.last_heard), stale

    def outgoing(self, age: int, key=None) -> np.ndarray:
        """The message this owner sends for the next interval: about the reading ``age`` intervals old in that
        interval's observation (1, or 2 when late), from the readings it has had (before the first: its steady
        state, V/V_ss = 1, which the environment's first observation holds), clipped and noised with ``key``'s
        draws when its messages are private."""
        from jaxmg.rl.message_privacy import privatize

        policy = self.policy
        if not isinstance(policy, OwnerPolicy) or not policy.message_size:
            raise ValueError(f"{policy.microgrid}: its policy sends no messages")
        steady = np.ones(policy.voltage_width)
        message = policy.message(observation(steady, 0.0, policy, self.past or [steady]), age)
        if policy.message_clip_norm > 0:
            clip, noise = policy.message_clip_norm, policy.message_noise_multiplier
            message = np.asarray(privatize(jnp.asarray(message, jnp.float32), key, clip, noise), np.float64)
        return message

    def hear(self, messages: Sequence[np.ndarray | None]) -> np.ndarray:
        """What the owner hears from its neighbours' ``messages`` (one per neighbour, in the policy's order; None:
        lost), by its listening rule (:data:`jaxmg.rl.messages.LISTENING`): the combined message and the share
        of its neighbours whose messages arrived."""
        from jaxmg.rl.messages import LISTENING

        policy = self.policy
        if not isinstance(policy, OwnerPolicy) or not policy.message_size:
            raise ValueError(f"{policy.microgrid}: its policy listens to no messages")
        size = policy.message_size
        # Row 0 is this owner, which listens to every neighbour (rows 1..) and to nobody else.
        rows = np.stack([np.zeros(size), *[np.zeros(size) if m is None else np.asarray(m) for m in messages]])
        graph = np.zeros((len(rows), len(rows)), np.float32)
        graph[0, 1:] = 1.0
        arrived = np.ones(graph.shape, bool)
        arrived[0, 1:] = [m is not None for m in messages]
        heard = LISTENING[policy.listening](jnp.asarray(rows, jnp.float32), jnp.asarray(graph), jnp.asarray(arrived))
        return np.asarray(heard[0], np.float64)


def observation(
    voltage_ratio: np.ndarray,
    previous_action: float,
    policy: OwnerPolicy | IntegralOwner,
    past: Sequence[np.ndarray] = (),
) -> np.ndarray:
    """The owner's observation: its V/V_ss values (GFM bus first, three phases each; padded with ratios of 1 to
    the policy's reading width, as the environment pads a smaller microgrid), then its ``past`` readings
    (newest first; the policy's ``observation_history - 1`` of them, the first reading standing in for those
    before the episode) [and its previous action]."""
    width = policy.reading_width

    def padded(reading) -> np.ndarray:
        flat = np.asarray(reading, np.float64).reshape(-1)
        return np.concatenate([flat, np.ones(width - flat.shape[0])])

    flat = padded(voltage_ratio)
    earlier = [padded(r) for r in list(past)[: policy.observation_history - 1]]
    earlier += [earlier[-1] if earlier else flat] * (policy.observation_history - 1 - len(earlier))
    readings = np.concatenate([flat, *earlier])
    return np.concatenate([readings, [previous_action]]) if policy.observe_previous_action else readings


__all__ = [
    "IntegralOwner",
    "OwnerController",
    "OwnerPolicy",
    "PolicyFileError",
    "export_integral_owners",
    "export_owner_policies",
    "load_owner",
    "observation",
]
