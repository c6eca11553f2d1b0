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

from jaxmg import cli
from jaxmg.processes import ValueFederate
from validate.cosim.protocol import HANDSHAKE_S, HANDSHAKE_TRIES, PROGRESS, CaseSpec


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


def run(spec: CaseSpec, workdir: Path) -> dict[str, np.ndarray]:
    from jaxmg.env.attacks import set_point_offsets_numpy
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
    loaded = time.perf_counter()
    owners = OwnerExchange(spec) if spec.helics else None
    connected = time.perf_counter()
    try:
        grid.start(spec.warmup_s, write_grid_s=spec.jax_step_s)
        warmed = time.perf_counter()
        agents = [list(a) for a in spec.agent_inverters]
        gfms = case.gfms
        nominal = np.array([[g.gfm.v_set_pu, g.p_set_kw / g.rating_kva] for g in gfms])  # (n_gfm, Vset/Pset)
        low = np.array([[g.gfm.v_set_min_pu, g.gfm.p_set_min_pu] for g in gfms])
        high = np.array([[g.gfm.v_set_max_pu, g.gfm.p_set_max_pu] for g in gfms])
        owner_gfm = np.array(
            [next(k for k, g in enumerate(gfms) if g.number == case.inverters[a[0]].number) for a in agents]
        )
        steps_per_interval = round(spec.control_interval_s / STEP_S)
        searched_v, searched_p = (spec.sequence(name, len(gfms)) for name in ("v_set_sequence", "p_set_sequence"))
        widths = spec.topic_widths()
        false_data = np.split(spec.sequence("sensor_sequence", sum(widths)), np.cumsum(widths)[:-1], axis=1)
        written = nominal.copy()
        noise = np.random.default_rng(spec.fault_seed)
        sent_at: list[np.ndarray] = []  # per interval, per owner: the interval its applied correction was sent for
        writers = (grid.set_v_set, grid.set_p_set)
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
            if owners is not None:
                # False data on the reading taken at the last interval's end, in units of the owner's own
                # pre-attack voltages (it divides by them, as the environment's offsets act on V / V_ss).
                # Meter noise likewise, on every reading after the first (each owner's reference, taken before the
                # attack, as it would average its meter over the steady state).
                readings = [voltage_now[a] for a in agents]
                if n > 0:
                    readings = [
                        v
                        + (np.reshape(fake[n - 1], v.shape) + spec.noise_std * noise.standard_normal(v.shape))
                        * first.terminal_voltage[a]
                        for v, fake, a in zip(readings, false_data, agents, strict=True)
                    ]
                correction[owner_gfm] = owners.exchange(n, t0, readings)
                sent_at.append(owners.sent_at.copy())
            times = (n * steps_per_interval + np.arange(steps_per_interval)) * STEP_S
            dv, dp = set_point_offsets_numpy(spec, times, spec.jax_step_s, len(gfms))
            dv, dp = dv + searched_v[n], dp + searched_p[n]  # held over the interval, as in the environment
            for s in range(steps_per_interval):
                offset = np.stack([correction + dv[s], dp[s]], axis=-1)
                target = np.clip(nominal + offset, low, high)
                for k, which in zip(*np.nonzero(np.abs(target - written) > 1e-12), strict=True):
                    writers[which](int(k), float(target[k, which]))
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
        if owners is not None:
            owners.close()
    result = {f"interval_{k}": np.array(v) for k, v in record.items()}
    result |= {f"trace_{k}": np.array(v) for k, v in trace.items()}
    result["v_pre"] = first.terminal_voltage[agents]
    result["interval_correction_sent_for"] = np.array(sent_at, np.int64).reshape(-1, len(agents))
    result["attack_window_s"] = np.array(spec.attack_window())
    result["interval_time_s"] = (np.arange(spec.episode_steps) + 1) * spec.control_interval_s
    result["snapshots"] = np.array(snapshots) if snapshots else np.zeros((0, len(node_phases)), complex)
    result["snapshot_times_s"] = np.array(spec.snapshot_times_s)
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
    result = run(args.spec, args.out.with_suffix("") / "gridlabd")
    tmp = args.out.with_name(args.out.name + ".tmp.npz")
    np.savez(tmp, **result)
    tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
