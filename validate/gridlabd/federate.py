"""The GridLAB-D process of a replay: one attack case on GridLAB-D, optionally a HELICS federate.

    python -m validate.gridlabd.federate SPEC.json OUT.npz

``SPEC.json`` (a :class:`validate.cosim.protocol.CaseSpec`, written by the orchestrator) names the case, the whole
attack scenario, the episode timing, the warm-up and, for a controlled case, the HELICS broker and the microgrids
whose owners answer. Each control interval the federate publishes every owner's observed phase voltages (per unit,
its GFM bus first; three per inverter of the owner) on ``gridlabd/<MG>/voltage`` and receives the owner's Vset
correction from ``<MG>/v_correction``, late by whole intervals or lost when the spec has
communication faults (:class:`OwnerExchange`); without HELICS the corrections are zero (the no-controller replay).
The spec's meter noise is added to the readings the owners receive. The GFM set-points are then nominal +
correction + attack (Vset) and nominal + attack (Pset), through the case's set-point limiter (paper eqs. 3-5), and
written to GridLAB-D when they change. The attack's offsets come from
:func:`jaxmg.env.attacks.set_point_offsets_numpy`, the environment's own rule; a searched attack's sequences (the
spec's ``*_sequence`` fields) add to them per interval, and its false data to the readings the owners receive.

The exchange's timing is :mod:`validate.cosim.protocol`'s: each owner acts on the voltages at the interval's
start, as in the JAX environment. Stdout carries the progress lines; GridLAB-D's own messages go to stderr.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxmg import cli, outputs
from jaxmg.processes import ValueFederate
from validate.cosim.protocol import HANDSHAKE_S, HANDSHAKE_TRIES, PROGRESS, CaseSpec


def agent_voltages(terminal_voltage: np.ndarray, agents: list[list[int]]) -> np.ndarray:
    """(n_inverters, 3) terminal magnitudes -> (n_agents, largest microgrid's inverters, 3), as the environment
    lays them out: a smaller microgrid's padding reads 1 (its own steady state, so a ratio of 1)."""
    out = np.ones((len(agents), max(len(a) for a in agents), terminal_voltage.shape[-1]))
    for k, members in enumerate(agents):
        out[k, : len(members)] = terminal_voltage[members]
    return out


class OwnerExchange:
    """The GridLAB-D side of the HELICS exchange with the owners' policy federates (:mod:`validate.cosim.protocol`):
    their voltages out, their corrections in, over a link that delays the corrections by whole intervals and
    loses them with the spec's probability (the environment's communication faults)."""

    def __init__(self, spec: CaseSpec) -> None:
        config = spec.helics
        self.fed = ValueFederate("gridlabd", config["broker"], config["timeout_s"])
        self.microgrids = list(config["microgrids"])
        self.widths = spec.topic_widths()
        if len(self.widths) != len(self.microgrids):
            raise ValueError(
                f"spec helics.microgrids: {len(self.microgrids)} owners for {len(self.widths)} agent_inverters"
            )
        self.pubs = [self.fed.publish(f"gridlabd/{mg}/voltage", "vector") for mg in self.microgrids]
        # what each GFM held over the interval before, read back by an owner whose base integrates by it
        self.readback = [self.fed.publish(f"gridlabd/{mg}/applied_correction", "double") for mg in self.microgrids]
        self.subs = [self.fed.subscribe(f"{mg}/v_correction") for mg in self.microgrids]
        self.delay = spec.correction_delay_steps
        self.drop_prob = spec.correction_drop_prob
        self.fault_seed = spec.fault_seed
        self.in_flight: list[list[tuple[int, float]]] = [[] for _ in self.microgrids]  # (sent for, pu)
        self.held = np.zeros(len(self.microgrids))  # the correction each GFM applies until a newer one arrives
        self.sent_at = np.full(len(self.microgrids), -1)  # the interval each held correction was sent for
        self.fed.enter()

    def exchange(self, interval: int, interval_start_s: float, voltages: list[np.ndarray]) -> np.ndarray:
        """Publish each owner's voltages and return the corrections the GFMs apply over this interval.

        HELICS may grant a time before every owner's answer has arrived (the owners run in parallel and
        are scheduled by the OS), so the federate asks for later handshake times until each owner has
        answered, at most ``HANDSHAKE_TRIES`` of them, well inside the interval. The link then delivers what
        is due: each correction ``correction_delay_steps`` intervals after it was sent, unless it is lost."""
        fed = self.fed
        if interval_start_s > 0:
            fed.request_time(interval_start_s)
        for pub, v, width in zip(self.pubs, voltages, self.widths, strict=True):
            fed.send_vector(pub, list(np.reshape(v, width)))
        for pub, held in zip(self.readback, self.held, strict=True):
            fed.send_double(pub, float(held))
        sent: dict[str, float] = {}
        for k in range(2, HANDSHAKE_TRIES + 2):
            fed.request_time(interval_start_s + k * HANDSHAKE_S)
            for mg, sub in zip(self.microgrids, self.subs, strict=True):
                if mg not in sent and fed.updated(sub):
                    sent[mg] = fed.get_double(sub)
            if len(sent) == len(self.microgrids):
                break
        else:
            missing = [mg for mg in self.microgrids if mg not in sent]
            raise RuntimeError(f"owner {missing[0]} sent no correction for the interval at {interval_start_s:.3f} s")
        for k, mg in enumerate(self.microgrids):
            self.in_flight[k].append((interval, sent[mg]))
            due = [m for m in self.in_flight[k] if m[0] + self.delay <= interval]
            self.in_flight[k] = [m for m in self.in_flight[k] if m[0] + self.delay > interval]
            for sent_for, correction in sorted(due):
                if sent_for > self.sent_at[k] and not self._lost(k, sent_for):
                    self.held[k], self.sent_at[k] = correction, sent_for
        return self.held.copy()

    def _lost(self, owner: int, sent_for: int) -> bool:
        """Whether the link loses owner ``owner``'s correction for interval ``sent_for``: a draw of its own per
        owner and interval from the case's fault seed, so a case replays identically wherever it runs."""
        if not self.drop_prob:
            return False
        return bool(np.random.default_rng([self.fault_seed, owner, sent_for]).random() < self.drop_prob)

    def close(self) -> None:
        self.fed.close()


def _gfm_fields(obs) -> dict[str, np.ndarray]:
    """The GFM quantities kept at every trace point and every interval end."""
    return {"p": obs.gfm_p, "q": obs.gfm_q, "frequency": obs.gfm_frequency, "emf": obs.gfm_emf}


class _SetPoints:
    """The GFMs' (Vset, Pset) as the federate drives them: nominal + correction + attack (Vset) and nominal +
    attack (Pset), through the case's set-point limiter (paper eqs. 3-5), written to GridLAB-D when they change."""

    def __init__(self, case, grid) -> None:
        gfms = case.gfms
        self.nominal = np.array([[g.gfm.v_set_pu, g.p_set_kw / g.rating_kva] for g in gfms])  # (n_gfm, 2)
        self.low = np.array([[g.gfm.v_set_min_pu, g.gfm.p_set_min_pu] for g in gfms])
        self.high = np.array([[g.gfm.v_set_max_pu, g.gfm.p_set_max_pu] for g in gfms])
        self.written = self.nominal.copy()
        self.writers = (grid.set_v_set, grid.set_p_set)

    def apply(self, correction: np.ndarray, dv: np.ndarray, dp: np.ndarray) -> None:
        """Drive every GFM at ``correction`` (Vset, per GFM) plus the attack's offsets ``dv`` and ``dp``."""
        target = np.clip(self.nominal + np.stack([correction + dv, dp], axis=-1), self.low, self.high)
        for k, which in zip(*np.nonzero(np.abs(target - self.written) > 1e-12), strict=True):
            self.writers[which](int(k), float(target[k, which]))
        self.written = target


class _Episode:
    """One case's episode on a warmed-up grid, interval by interval, and the arrays it keeps: per interval end,
    per trace point (every ``trace_every_steps`` 1 ms steps) and at the spec's snapshot instants."""

    def __init__(self, spec: CaseSpec, case, grid, node_phases: list) -> None:
        from validate.gridlabd.grid import STEP_S

        self.spec, self.grid, self.node_phases = spec, grid, node_phases
        self.agents = [list(a) for a in spec.agent_inverters]
        self.n_gfm = len(case.gfms)
        self.owner_gfm = np.array(
            [next(k for k, g in enumerate(case.gfms) if g.number == case.inverters[a[0]].number) for a in self.agents]
        )
        self.steps_per_interval = round(spec.control_interval_s / STEP_S)
        self.searched = [spec.sequence(name, self.n_gfm) for name in ("v_set_sequence", "p_set_sequence")]
        widths = spec.topic_widths()
        self.false_data = np.split(spec.sequence("sensor_sequence", sum(widths)), np.cumsum(widths)[:-1], axis=1)
        self.set_points = _SetPoints(case, grid)
        self.noise = np.random.default_rng(spec.fault_seed)
        self.sent_at: list[np.ndarray] = []  # per interval, per owner: the interval its applied correction was sent for
        self.first = grid.observe()
        self.record: dict[str, list] = {k: [] for k in ("voltage", "correction", "p", "q", "frequency", "emf")}
        self.trace: dict[str, list] = {k: [] for k in ("time", "voltage", "emf", "frequency", "p", "q")}
        self.snapshots, self.snapshot_times = [], list(spec.snapshot_times_s)
        self.voltage_now = self.first.terminal_voltage
        if self.snapshot_times and self.snapshot_times[0] <= 0.0:
            self.snapshots.append(grid.all_node_voltages(node_phases))
            self.snapshot_times.pop(0)

    def readings(self, n: int) -> list[np.ndarray]:
        """What each owner receives at the start of interval ``n``: its voltages at the last interval's end, with
        that interval's false data and meter noise on every reading after the first (each owner's reference,
        taken before the attack, as it would average its meter over the steady state), both in units of the
        owner's own pre-attack voltages (it divides by them, as the environment's offsets act on V / V_ss)."""
        readings = [self.voltage_now[a] for a in self.agents]
        if n == 0:
            return readings
        noise_std, reference = self.spec.noise_std, self.first.terminal_voltage
        return [
            v + (np.reshape(fake[n - 1], v.shape) + noise_std * self.noise.standard_normal(v.shape)) * reference[a]
            for v, fake, a in zip(readings, self.false_data, self.agents, strict=True)
        ]

    def interval(self, n: int, owners: OwnerExchange | None) -> None:
        """Control interval ``n``: the owners' corrections (none without HELICS), then its 1 ms steps under the
        attack's offsets (the rule's per step, a searched sequence's held over the interval, as in the
        environment), then the interval's end."""
        from jaxmg.env.attacks import set_point_offsets_numpy
        from validate.gridlabd.grid import STEP_S

        spec, grid = self.spec, self.grid
        correction = np.zeros(self.n_gfm)
        if owners is not None:
            correction[self.owner_gfm] = owners.exchange(n, n * spec.control_interval_s, self.readings(n))
            self.sent_at.append(owners.sent_at.copy())
        times = (n * self.steps_per_interval + np.arange(self.steps_per_interval)) * STEP_S
        dv, dp = set_point_offsets_numpy(spec, times, spec.jax_step_s, self.n_gfm)
        dv, dp = dv + self.searched[0][n], dp + self.searched[1][n]
        for s in range(self.steps_per_interval):
            self.set_points.apply(correction, dv[s], dp[s])
            grid.step()
            if (s + 1) % spec.trace_every_steps == 0:
                obs = grid.observe()
                for key, value in (_gfm_fields(obs) | {"time": obs.time_s, "voltage": obs.terminal_voltage}).items():
                    self.trace[key].append(value)
            if self.snapshot_times and grid.time_s >= self.snapshot_times[0] - 1e-9:
                self.snapshots.append(grid.all_node_voltages(self.node_phases))
                self.snapshot_times.pop(0)
        obs = grid.observe()
        self.voltage_now = obs.terminal_voltage
        voltage = agent_voltages(self.voltage_now, self.agents)
        fields = _gfm_fields(obs) | {"voltage": voltage, "correction": correction[self.owner_gfm]}
        for key, value in fields.items():
            self.record[key].append(value)

    def arrays(self) -> dict[str, np.ndarray]:
        """The episode's arrays, as :func:`run` returns them (without the timings)."""
        spec, agents = self.spec, self.agents
        result = {f"interval_{k}": np.array(v) for k, v in self.record.items()}
        result |= {f"trace_{k}": np.array(v) for k, v in self.trace.items()}
        result["v_pre"] = agent_voltages(self.first.terminal_voltage, agents)
        result["interval_correction_sent_for"] = np.array(self.sent_at, np.int64).reshape(-1, len(agents))
        result["attack_window_s"] = np.array(spec.attack_window())
        result["interval_time_s"] = (np.arange(spec.episode_steps) + 1) * spec.control_interval_s
        empty = np.zeros((0, len(self.node_phases)), complex)
        result["snapshots"] = np.array(self.snapshots) if self.snapshots else empty
        result["snapshot_times_s"] = np.array(spec.snapshot_times_s)
        return result


def run(spec: CaseSpec, workdir: Path) -> dict[str, np.ndarray]:
    """One case on GridLAB-D in ``workdir``: load, connect to the owners (a controlled case), warm up, run the
    episode, printing a progress line per interval.

    Returns:
        The episode's arrays (``interval_*``, ``trace_*``, ``v_pre``, the snapshots...), its wall time and
        ``cost_s``: where that time went (model load, HELICS connection, warm-up, episode).
    """
    from jaxmg.grid.case import load_case
    from jaxmg.grid.network import build_network
    from validate.gridlabd.glm_export import exported_node_phases
    from validate.gridlabd.grid import GridLabDGrid
    from validate.gridlabd.jax_reference import gfm_terminal_phasors

    wall = time.perf_counter()
    case = load_case(spec.case)
    node_phases = [] if not spec.snapshot_times_s else exported_node_phases(case, build_network(case).info.node_phases)
    total_s = spec.episode_steps * spec.control_interval_s
    grid = GridLabDGrid(
        case,
        gfm_terminal_phasors(case),
        workdir,
        duration_s=spec.warmup_s + total_s + 0.1,
        time_accurate=spec.time_accurate,
    )
    loaded = time.perf_counter()
    owners = OwnerExchange(spec) if spec.helics else None
    connected = time.perf_counter()
    try:
        grid.start(spec.warmup_s, write_grid_s=spec.jax_step_s)
        warmed = time.perf_counter()
        episode = _Episode(spec, case, grid, node_phases)
        for n in range(spec.episode_steps):
            episode.interval(n, owners)
            print(f"{PROGRESS} {(n + 1) * spec.control_interval_s:.3f}", flush=True)
    finally:
        if owners is not None:
            owners.close()
    result = episode.arrays()
    finished = time.perf_counter()
    result["wall_s"] = np.array(finished - wall)
    # Where a case's wall time goes: model load (case, GLM export, GridLAB-D's load and initial power flow),
    # the HELICS connection (waits for the owners' processes to start), the warm-up, and the episode itself.
    result["cost_s"] = np.array([loaded - wall, connected - loaded, warmed - connected, finished - warmed])
    result["gld_steps"] = np.array(grid.steps)
    result["gld_time"] = np.array(grid.gld_time)
    return result


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("spec", type=Path, help="the case (JSON, written by validate.cosim.orchestrator)")
    parser.add_argument("out", type=Path, help="where to write the episode's arrays (npz)")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The arguments, checked without writing anything; ``spec`` holds the case spec read from its file."""
    args = build_parser().parse_args(argv)
    cli.check_output_file(args.out, "out")
    args.spec = CaseSpec.read(args.spec)  # a missing or bad file: SpecError, one line
    args.spec.check_faults()
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: simulate(parse_args(argv)))


def simulate(args: argparse.Namespace) -> int:
    cli.writable_output_file(args.out, "out")
    result = run(args.spec, args.out.with_suffix("") / "gridlabd")
    outputs.write_npz(args.out, **result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
