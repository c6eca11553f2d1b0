"""What the orchestrator and every federate of a replay agree on: the case spec, the exchange's timing and
progress line, and how a child process is tied to the orchestrator's life. A leaf: it imports no federate.

HELICS time is episode time in seconds. Observations of interval ``n`` are published at ``n T``; each owner
answers with its correction on ``<MG>/v_correction`` at a handshake step of :data:`HANDSHAKE_S` or a few later
(at most :data:`HANDSHAKE_TRIES`), and the GridLAB-D federate reads the answers before it simulates the interval.
A case with communication faults then holds each correction back ``correction_delay_steps`` intervals and loses
it with ``correction_drop_prob``, each loss drawn from the spec's ``fault_seed`` per owner and interval; an owner
whose correction is lost or not yet due keeps its last one in force, as a GFM does in the JAX environment.
Owners whose policies send learned messages publish them on ``<MG>/message`` at :data:`MESSAGE_SLOT_S` into
each interval, and read their neighbours' at the next interval's handshake: one interval late, as in training.
The messages' links fail as the environment's :class:`jaxmg.rl.messages.MessageChannel` does: a sender's message
is about the reading one interval older with ``message_late`` (:func:`message_is_late`, per sender and interval),
and a receiver loses a neighbour's message with ``message_loss`` (:func:`message_is_lost`, per receiver,
neighbour and interval), each drawn from the spec's ``fault_seed``. Owners on a consensus base controller publish
the corrections they sent on ``<MG>/shared_correction`` at the same slot, over links that fail by the same draws.
The GridLAB-D federate's stdout carries one ``PROGRESS <episode seconds>`` line per interval for the
orchestrator's progress bar.

Why the GridLAB-D federate applies the link faults rather than HELICS's own delay and random-drop filters (which
act on endpoint messages only): with HELICS 3.6.1 every arrangement tried on this exchange deadlocked its time
coordination (one owner, one endpoint, 30 intervals). A destination filter on the receiving federate hung its next
time request at the first message it dropped, and at the first message it delayed past the sender's next one; a
source filter on the sender hung at entry to executing mode; a filter registered by a federate of its own left the
messages undelayed. And carrying the corrections as messages at all (without filters) livelocked one suite case in
about twenty (the broker and the federates spinning inside a time request for minutes), which the value exchange
never did in hundreds of cases.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from jaxmg import outputs
from jaxmg.errors import InputError

HANDSHAKE_S = 1e-3
HANDSHAKE_TRIES = 40  # handshake times per interval (40 ms of HELICS time, inside the 100 ms interval)
# When, after the start of an interval, an owner publishes its message for the next one: after every handshake
# time, so that no owner reads a neighbour's message of the same interval (HELICS delivers a value only to a
# federate granted a time after it was sent).
MESSAGE_SLOT_S = (HANDSHAKE_TRIES + 5) * HANDSHAKE_S
PROGRESS = "PROGRESS"
PHASES_PER_INVERTER = 3  # an owner observes every phase of each of its inverters' terminals


class SpecError(InputError):
    """A case spec file that cannot be read."""


@dataclass(frozen=True)
class CaseSpec:
    """One replay case: the case, its whole attack scenario, the episode timing and, if controlled, HELICS."""

    case: str  # the case's folder, resolved (a user's own case loads from anywhere), or a name of the data root
    # The attack, per GFM (lists in the GFMs' order, :data:`jaxmg.env.attacks.ATTACK_FIELDS`): a spec written
    # before attacks were per GFM (one `gfm_index`) is refused, and its case runs again.
    attacked: list[bool]
    dv: list[float]  # Vset offsets, pu
    dp: list[float]  # Pset offsets, pu of rating
    start_s: list[float]
    duration_s: list[float]
    ramp_s: list[float]  # rise times (0: a step)
    period_s: list[float]  # on/off periods (0: constant)
    episode_steps: int
    control_interval_s: float
    jax_step_s: float  # the JAX integration step: the attack switches on at its grid, as in the environment
    warmup_s: float
    trace_every_steps: int
    agent_inverters: list[list[int]]  # per owner: its inverters' positions, its GFM first
    time_accurate: bool = True
    snapshot_times_s: tuple[float, ...] = ()  # episode times at which every node-phase voltage is read
    helics: dict[str, Any] | None = None  # {"broker": address, "microgrids": [...], "timeout_s": s}
    policy_digest: str = ""  # sha256 of the owners' policy files: a report resumes only the same policy's cases
    # A searched attack (jaxmg.env.attacks.AttackSequences), added to the scenario's offsets; empty: none.
    v_set_sequence: list[list[float]] = dataclasses.field(default_factory=list)  # per interval, per GFM, pu
    p_set_sequence: list[list[float]] = dataclasses.field(default_factory=list)  # per interval, per GFM, pu
    # Per interval, per owner: false data on the V / V_ss of its reading at the interval's end, per phase.
    sensor_sequence: list[list[list[float]]] = dataclasses.field(default_factory=list)
    # Measurement and communication faults (jaxmg.env.environment.Faults, as a test family sets them): Gaussian
    # noise on every reading the owners receive after their first (pu of V / V_ss, per phase and interval), and the
    # corrections' link: late by whole intervals, or lost with a probability; every draw from `fault_seed`.
    noise_std: float = 0.0
    fault_seed: int = 0
    correction_delay_steps: int = 0
    correction_drop_prob: float = 0.0
    # The messages' links of owners that send learned messages (message_is_late, message_is_lost).
    message_loss: float = 0.0
    message_late: float = 0.0

    @classmethod
    def read(cls, path: Path) -> CaseSpec:
        try:
            data = json.loads(Path(path).read_text())
        except (OSError, ValueError) as error:
            raise SpecError(f"{path}: not a case spec ({error})") from None
        fields = {f.name for f in dataclasses.fields(cls)}
        required = {f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING}
        if not isinstance(data, dict) or set(data) - fields or required - set(data):
            problem = sorted((required - set(data)) or (set(data) - fields)) if isinstance(data, dict) else data
            raise SpecError(f"{path}: field {problem} is missing or unknown")
        data["snapshot_times_s"] = tuple(data.get("snapshot_times_s", ()))
        return cls(**data)

    def write(self, path: Path) -> None:
        data = dict(self.__dict__)
        data["snapshot_times_s"] = list(self.snapshot_times_s)
        outputs.write_text(Path(path), json.dumps(data, indent=1))

    def sequence(self, name: str, width: int) -> np.ndarray:
        """The searched attack's field ``name`` as an (episode_steps, width) array; zeros where it is empty."""
        values = getattr(self, name)
        if not values:
            return np.zeros((self.episode_steps, width))
        try:
            array = np.asarray(values, np.float64).reshape(len(values), -1)
        except ValueError:
            array = None
        if array is None or array.shape != (self.episode_steps, width) or not np.all(np.isfinite(array)):
            raise SpecError(f"spec field {name}: must be {self.episode_steps} finite rows of {width} values")
        return array

    def check_faults(self) -> None:
        """The fault fields' ranges, naming the field."""
        checks = (
            ("noise_std", self.noise_std >= 0 and np.isfinite(self.noise_std)),
            ("correction_delay_steps", _whole(self.correction_delay_steps)),
            ("correction_drop_prob", 0.0 <= self.correction_drop_prob < 1.0),
            ("message_loss", 0.0 <= self.message_loss < 1.0),
            ("message_late", 0.0 <= self.message_late <= 1.0),
        )
        for name, ok in checks:
            if not ok:
                raise SpecError(f"spec field {name}: {getattr(self, name)!r} is out of range")

    def topic_widths(self) -> list[int]:
        """Per owner, the values of its voltage topic: every phase of each of its inverters."""
        return [PHASES_PER_INVERTER * len(inverters) for inverters in self.agent_inverters]

    @classmethod
    def attack_fields(cls, scenario: Any) -> dict[str, list]:
        """A spec's attack fields from one :class:`jaxmg.env.attacks.AttackScenario` (plain per-GFM lists)."""
        from jaxmg.env.attacks import scenario_row

        return scenario_row(scenario)

    def attack_window(self) -> tuple[float, float]:
        """First on and last off instant of the attack over its GFMs, as the one attack rule places them on the
        JAX integration grid (a ramp's or a square wave's window, not its pulses)."""
        from jaxmg.env.attacks import set_point_offsets_numpy

        dt = self.jax_step_s
        attacked = np.asarray(self.attacked, bool)
        end = float(np.max(np.asarray(self.start_s) + np.asarray(self.duration_s), initial=0.0))
        grid = np.arange(int(np.ceil(end / dt)) + 2) * dt
        zeros = [0.0] * attacked.size
        window = dataclasses.replace(self, dv=attacked.astype(float).tolist(), ramp_s=zeros, period_s=zeros)
        marker, _ = set_point_offsets_numpy(window, grid, dt, attacked.size)
        on = np.flatnonzero(np.any(marker != 0.0, axis=1))
        if on.size == 0:
            return float("nan"), float("nan")
        return float(grid[on[0]]), float(grid[on[-1] + 1])


# Separate streams of a case's fault seed for the two kinds of message fault.
_LATE_STREAM, _LOSS_STREAM = 1, 2


def message_is_late(fault_seed: int, sender: int, interval: int, probability: float) -> bool:
    """Whether owner ``sender``'s message heard in ``interval`` is about the reading two intervals before it (one
    interval older than on time), with ``probability``."""
    rng = np.random.default_rng([fault_seed, _LATE_STREAM, sender, interval])
    return bool(probability > 0 and rng.random() < probability)


def message_is_lost(fault_seed: int, receiver: int, neighbour: int, interval: int, probability: float) -> bool:
    """Whether owner ``receiver`` loses the message for ``interval`` of its ``neighbour``-th neighbour (in its policy
    file's order), with ``probability``."""
    rng = np.random.default_rng([fault_seed, _LOSS_STREAM, receiver, neighbour, interval])
    return bool(probability > 0 and rng.random() < probability)


def _whole(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


__all__ = [
    "HANDSHAKE_S",
    "HANDSHAKE_TRIES",
    "MESSAGE_SLOT_S",
    "PHASES_PER_INVERTER",
    "PROGRESS",
    "CaseSpec",
    "SpecError",
    "message_is_late",
    "message_is_lost",
]
