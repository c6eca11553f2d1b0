"""What the orchestrator and every federate of a replay agree on: the case spec, the exchange's timing and
progress line, and how a child process is tied to the orchestrator's life. A leaf: it imports no federate.

HELICS time is episode time in seconds. Observations of interval ``n`` are published at ``n T``; each owner
answers at a handshake step of :data:`HANDSHAKE_S` or a few later (at most :data:`HANDSHAKE_TRIES`), and the
GridLAB-D federate reads the answers before it simulates the interval. Its stdout carries one
``PROGRESS <episode seconds>`` line per interval for the orchestrator's progress bar.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from jaxmg.errors import InputError

HANDSHAKE_S = 1e-3
HANDSHAKE_TRIES = 40  # handshake times per interval (40 ms of HELICS time, inside the 100 ms interval)
PROGRESS = "PROGRESS"
PHASES_PER_INVERTER = 3  # an owner observes every phase of each of its inverters' terminals
_PR_SET_PDEATHSIG = 1


class SpecError(InputError):
    """A case spec file that cannot be read."""


@dataclass(frozen=True)
class CaseSpec:
    """One replay case: the case, its whole attack scenario, the episode timing and, if controlled, HELICS."""

    case: str  # the case's folder, resolved (a user's own case loads from anywhere), or a name of the data root
    gfm_index: int  # attacked GFM, position among the GFMs (a spec written as `gfm` before the rename is refused)
    dv: float  # Vset offset, pu
    dp: float  # Pset offset, pu of rating
    start_s: float
    duration_s: float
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
        Path(path).write_text(json.dumps(data, indent=1))

    def topic_widths(self) -> list[int]:
        """Per owner, the values of its voltage topic: every phase of each of its inverters."""
        return [PHASES_PER_INVERTER * len(inverters) for inverters in self.agent_inverters]

    def attack_window(self) -> tuple[float, float]:
        """On and off instants of the attack, as the one attack rule places them on the JAX integration grid."""
        from jaxmg.env.attacks import set_point_offsets_numpy

        dt = self.jax_step_s
        grid = np.arange(int(np.ceil((self.start_s + self.duration_s) / dt)) + 2) * dt
        marker, _ = set_point_offsets_numpy(dataclasses.replace(self, dv=1.0), grid, dt, self.gfm_index + 1)
        on = np.flatnonzero(marker[:, self.gfm_index])
        if on.size == 0:
            return float("nan"), float("nan")
        return float(grid[on[0]]), float(grid[on[-1] + 1])


# Run in a bare interpreter between the orchestrator and the command it starts: it has Linux SIGKILL this
# process when its parent dies (the setting survives the exec), checks that the parent is still the one that
# started it (it may have died before the request took effect), then becomes the command, same PID.
_EXEC_DYING_WITH_PARENT = (
    "import ctypes, os, sys\n"
    f"ctypes.CDLL(None, use_errno=True).prctl({_PR_SET_PDEATHSIG}, {int(signal.SIGKILL)}, 0, 0, 0)\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    os._exit(1)\n"
    "os.execvp(sys.argv[2], sys.argv[2:])\n"
)


def die_with_parent(argv: list[str]) -> list[str]:
    """The command line that runs ``argv`` and is killed by the kernel (SIGKILL) when this process dies.

    It serves foreign executables (the HELICS broker) and the Python federates alike, from their first
    instruction on. The kernel ties a child to the *thread* that started it: start it from a thread that
    outlives it. A wrapper process rather than a ``preexec_fn``: a ``preexec_fn`` runs Python in a child forked
    from a multithreaded parent (the replay holds JAX's threads), which can deadlock. Linux only; elsewhere
    ``argv`` as it is.
    """
    if not sys.platform.startswith("linux"):
        return list(argv)
    return [sys.executable, "-S", "-c", _EXEC_DYING_WITH_PARENT, str(os.getpid()), *argv]


__all__ = [
    "HANDSHAKE_S",
    "HANDSHAKE_TRIES",
    "PHASES_PER_INVERTER",
    "PROGRESS",
    "CaseSpec",
    "SpecError",
    "die_with_parent",
]
