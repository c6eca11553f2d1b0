"""The GridLAB-D process of a replay: one attack case on GridLAB-D, optionally a HELICS value federate.

    python -m validate.gridlabd.federate SPEC.json OUT.npz

``SPEC.json`` (written by :mod:`validate.cosim.orchestrator`) names the case, the attack, the episode timing, the
warm-up and, for a controlled case, the HELICS broker and the microgrids whose owners answer. Each control interval
the federate publishes every owner's 9 observed phase voltages (per unit, its GFM bus first) on
``gridlabd/<MG>/voltage`` and reads back the owner's Vset correction from ``<MG>/v_correction``; without
HELICS the corrections are zero (the no-controller replay). The GFM set-point is then nominal + correction +
attack, through the case's set-point limiter (paper eqs. 3-5), written to GridLAB-D when it changes.

HELICS time is episode time in seconds: observations of interval ``n`` are published at ``n T``; each owner
answers a handshake step ``d`` = 1 ms or a few later, and the federate reads the answers before it simulates
the interval, so each owner acts on the voltages at the interval's start, as in the JAX environment. Stdout carries one
``PROGRESS <episode seconds>`` line per interval for the orchestrator's progress bar; GridLAB-D's own messages
go to stderr.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

HANDSHAKE_S = 1e-3
HANDSHAKE_TRIES = 40  # handshake times per interval (40 ms of HELICS time, inside the 100 ms interval)
PROGRESS = "PROGRESS"


@dataclass(frozen=True)
class CaseSpec:
    case: str
    gfm: int  # attacked GFM, position among the GFMs
    dv: float
    start_s: float
    duration_s: float
    episode_steps: int
    control_interval_s: float
    jax_step_s: float  # the JAX integration step: the attack switches on at its grid, as in the environment
    warmup_s: float
    trace_every_steps: int
    agent_inverters: list[list[int]]
    time_accurate: bool = True
    snapshot_times_s: tuple[float, ...] = ()  # episode times at which every node-phase voltage is read
    helics: dict[str, Any] | None = None  # {"broker": address, "microgrids": [...], "timeout_s": s}
    policy_digest: str = ""  # sha256 of the owners' policy files: a report resumes only the same policy's cases

    @classmethod
    def read(cls, path: Path) -> CaseSpec:
        data = json.loads(Path(path).read_text())
        data["snapshot_times_s"] = tuple(data.get("snapshot_times_s", ()))
        return cls(**data)

    def write(self, path: Path) -> None:
        data = dict(self.__dict__)
        data["snapshot_times_s"] = list(self.snapshot_times_s)
        Path(path).write_text(json.dumps(data, indent=1))

    def attack_window(self) -> tuple[float, float]:
        """On and off instants on the JAX integration grid (the step nearest the instant, half a step of slack)."""
        dt = self.jax_step_s
        on = np.ceil((self.start_s - 0.5 * dt) / dt - 1e-9) * dt
        off = np.ceil((self.start_s + self.duration_s - 0.5 * dt) / dt - 1e-9) * dt
        return float(on), float(off)


class _Helics:
    """The GridLAB-D side of the HELICS exchange."""

    def __init__(self, config: dict[str, Any]) -> None:
        import helics as h

        self.h = h
        info = h.helicsCreateFederateInfo()
        h.helicsFederateInfoSetCoreTypeFromString(info, "zmq")
        h.helicsFederateInfoSetCoreInitString(
            info,
            f"--federates=1 --broker_address={config['broker']} --local_interface=tcp://127.0.0.1 "
            f"--timeout={config['timeout_s']}s",
        )
        self.fed = h.helicsCreateValueFederate("gridlabd", info)
        self.microgrids = list(config["microgrids"])
        self.pubs = [
            h.helicsFederateRegisterGlobalPublication(
                self.fed, f"gridlabd/{mg}/voltage", h.HELICS_DATA_TYPE_VECTOR, "pu"
            )
            for mg in self.microgrids
        ]
        self.subs = [
            h.helicsFederateRegisterSubscription(self.fed, f"{mg}/v_correction", "pu") for mg in self.microgrids
        ]
        h.helicsFederateEnterExecutingMode(self.fed)

    def exchange(self, interval_start_s: float, voltages: np.ndarray) -> np.ndarray:
        """Publish each owner's 9 voltages and return the owners' corrections for this interval.

        HELICS may grant a time before every owner's answer has arrived (the owners run in parallel and
        are scheduled by the OS), so the federate asks for later handshake times until each owner has
        answered, at most ``HANDSHAKE_TRIES`` of them, well inside the interval."""
        h = self.h
        if interval_start_s > 0:
            h.helicsFederateRequestTime(self.fed, interval_start_s)
        for pub, v in zip(self.pubs, voltages, strict=True):
            h.helicsPublicationPublishVector(pub, [float(x) for x in v.reshape(-1)])
        corrections: dict[str, float] = {}
        for k in range(2, HANDSHAKE_TRIES + 2):
            h.helicsFederateRequestTime(self.fed, interval_start_s + k * HANDSHAKE_S)
            for mg, sub in zip(self.microgrids, self.subs, strict=True):
                if mg not in corrections and h.helicsInputIsUpdated(sub):
                    corrections[mg] = h.helicsInputGetDouble(sub)
            if len(corrections) == len(self.microgrids):
                return np.array([corrections[mg] for mg in self.microgrids])
        missing = [mg for mg in self.microgrids if mg not in corrections]
        raise RuntimeError(f"owner {missing[0]} sent no correction for the interval at {interval_start_s:.3f} s")

    def close(self) -> None:
        h = self.h
        h.helicsFederateDisconnect(self.fed)
        h.helicsFederateFree(self.fed)
        h.helicsCloseLibrary()


def _gfm_fields(obs) -> dict[str, np.ndarray]:
    """The GFM quantities kept at every trace point and every interval end."""
    return {"p": obs.gfm_p, "q": obs.gfm_q, "frequency": obs.gfm_frequency, "emf": obs.gfm_emf}


def run(spec: CaseSpec, workdir: Path) -> dict[str, np.ndarray]:
    from jaxmg.grid.case import load_case
    from jaxmg.grid.network import build_network
    from validate.gridlabd.grid import STEP_S, GridLabDGrid
    from validate.gridlabd.jax_reference import gfm_terminal_phasors

    wall = time.perf_counter()
    case = load_case(spec.case)
    node_phases = [] if not spec.snapshot_times_s else list(build_network(case).info.node_phases)
    total_s = spec.episode_steps * spec.control_interval_s
    grid = GridLabDGrid(
        case,
        gfm_terminal_phasors(case),
        workdir,
        duration_s=spec.warmup_s + total_s + 0.1,
        time_accurate=spec.time_accurate,
    )
    helics = _Helics(spec.helics) if spec.helics else None
    try:
        grid.start(spec.warmup_s, write_grid_s=spec.jax_step_s)
        agents = np.array(spec.agent_inverters)
        gfms = case.gfms
        v_nominal = np.array([g.gfm.v_set_pu for g in gfms])
        v_min = np.array([g.gfm.v_set_min_pu for g in gfms])
        v_max = np.array([g.gfm.v_set_max_pu for g in gfms])
        owner_gfm = np.array(
            [next(k for k, g in enumerate(gfms) if g.number == case.inverters[a[0]].number) for a in agents]
        )
        on_s, off_s = spec.attack_window()
        steps_per_interval = round(spec.control_interval_s / STEP_S)
        written = v_nominal.copy()
        first = grid.observe()
        record: dict[str, list] = {k: [] for k in ("voltage", "correction", "p", "q", "frequency", "emf")}
        trace: dict[str, list] = {k: [] for k in ("time", "voltage", "emf", "frequency", "p", "q")}
        snapshots, snapshot_times = [], list(spec.snapshot_times_s)
        voltage_now = first.terminal_voltage
        if snapshot_times and snapshot_times[0] <= 0.0:
            snapshots.append(grid.all_node_voltages(node_phases))
            snapshot_times.pop(0)
        for n in range(spec.episode_steps):
            t0 = n * spec.control_interval_s
            correction = np.zeros(len(gfms))
            if helics is not None:
                owner_correction = helics.exchange(t0, voltage_now[agents])
                correction[owner_gfm] = owner_correction
            for s in range(steps_per_interval):
                t = t0 + s * STEP_S
                attack = np.where((np.arange(len(gfms)) == spec.gfm) & (on_s - 1e-9 <= t < off_s - 1e-9), spec.dv, 0.0)
                target = np.clip(v_nominal + correction + attack, v_min, v_max)
                for k in np.flatnonzero(np.abs(target - written) > 1e-12):
                    grid.set_v_set(int(k), float(target[k]))
                written = target
                grid.step()
                if (s + 1) % spec.trace_every_steps == 0:
                    obs = grid.observe()
                    for key, value in (
                        _gfm_fields(obs) | {"time": obs.time_s, "voltage": obs.terminal_voltage}
                    ).items():
                        trace[key].append(value)
                if snapshot_times and grid.time_s >= snapshot_times[0] - 1e-9:
                    snapshots.append(grid.all_node_voltages(node_phases))
                    snapshot_times.pop(0)
            obs = grid.observe()
            voltage_now = obs.terminal_voltage
            fields = _gfm_fields(obs) | {"voltage": voltage_now[agents], "correction": correction[owner_gfm]}
            for key, value in fields.items():
                record[key].append(value)
            print(f"{PROGRESS} {(n + 1) * spec.control_interval_s:.3f}", flush=True)
    finally:
        if helics is not None:
            helics.close()
    result = {f"interval_{k}": np.array(v) for k, v in record.items()}
    result |= {f"trace_{k}": np.array(v) for k, v in trace.items()}
    result["v_pre"] = first.terminal_voltage[agents]
    result["interval_time_s"] = (np.arange(spec.episode_steps) + 1) * spec.control_interval_s
    result["snapshots"] = np.array(snapshots) if snapshots else np.zeros((0, len(node_phases)), complex)
    result["snapshot_times_s"] = np.array(spec.snapshot_times_s)
    result["wall_s"] = np.array(time.perf_counter() - wall)
    result["gld_steps"] = np.array(grid.steps)
    result["gld_time"] = np.array(grid.gld_time)
    return result


def main(argv: list[str] | None = None) -> int:
    import argparse

    from validate.cosim.orchestrator import die_with_parent

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("spec", type=Path, help="the case (JSON, written by validate.cosim.orchestrator)")
    parser.add_argument("out", type=Path, help="where to write the episode's arrays (npz)")
    args = parser.parse_args(argv)
    die_with_parent()
    result = run(CaseSpec.read(args.spec), args.out.with_suffix("") / "gridlabd")
    tmp = args.out.with_name(args.out.name + ".tmp.npz")
    np.savez(tmp, **result)
    tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
