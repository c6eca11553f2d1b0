"""Compare the two engines on every no-control attack of the case's training pool, GridLAB-D beside the JAX
model: every node-phase voltage in the steady state before the attack and in the settled state after it, the
GFM P, Q and frequency, and the observed voltages' trajectories (RMS difference). Writes ``fidelity.json`` and
``fidelity.png`` in ``--out`` (default ./fidelity).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from jaxmg import cli, outputs
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, Case
from validate.cosim.scheduling import Job
from validate.gridlabd import pipeline

HELP = "JAX against GridLAB-D on the training pool's attacks, node-phase by node-phase"
REPORT_FOLDER = "fidelity"


def add_arguments(parser: cli.ArgumentParser) -> None:
    """The flags of this subcommand besides the shared scheduling ones."""
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE, help=f"the case (default {DEFAULT_ISLANDED_CASE})")


def _attacked_case(case: Case, row: dict) -> Case:
    """``case`` with every attacked GFM's nominal Vset and Pset moved by its full offsets: the settled state of a
    step (or a ramp once it has risen) is a droop steady state."""
    inverters = list(case.inverters)
    for g, on in enumerate(row["attacked"]):
        if not on:
            continue
        target = case.gfms[g]
        k = inverters.index(target)
        inverters[k] = dataclasses.replace(
            target,
            p_set_kw=target.p_set_kw + row["dp"][g] * target.rating_kva,
            gfm=dataclasses.replace(target.gfm, v_set_pu=target.gfm.v_set_pu + row["dv"][g]),
        )
    return dataclasses.replace(case, inverters=tuple(inverters))


def _magnitudes(case: Case, node_phases: list[tuple[str, str]]) -> Callable[[np.ndarray], np.ndarray]:
    """Phase magnitudes to compare: line-to-neutral, but line-to-line (over sqrt 3) on a delta secondary,
    whose line-to-neutral voltages depend on where each engine puts its floating neutral."""
    from jaxmg.grid.network import topology

    # An imported feeder's transformers are exported wye-wye (validate.gridlabd.glm_imported): no delta side.
    delta = set() if case.imported else {x.node_low for x in topology(case).transformers if x.conn_low == "delta"}
    rows = {key: k for k, key in enumerate(node_phases)}
    pairs = [
        (rows[(node, p)], rows[(node, q)])
        for node in sorted(delta)
        for p, q in ("AB", "BC", "CA")
        if (node, p) in rows and (node, q) in rows
    ]

    def magnitudes(v: np.ndarray) -> np.ndarray:
        out = np.abs(v)
        for i, j in pairs:
            out[i] = abs(v[i] - v[j]) / math.sqrt(3.0)
        return out

    return magnitudes


def _jobs(case: Case, env, pool: list[dict]) -> tuple[list[Job], list[float]]:
    """Each pool attack as an uncontrolled case that ends once it has settled (``SETTLE_S`` after its last
    rise, within its shortest attack), with snapshots of every node-phase at the start and the end; and each
    case's settling instant."""
    interval = env.config.control_interval_s
    jobs, settle_times = [], []
    for k, row in enumerate(pool):
        on = [g for g, attacked in enumerate(row["attacked"]) if attacked]
        last_rise = max(row["start_s"][g] + row["ramp_s"][g] for g in on)
        settled = last_rise + min(pipeline.SETTLE_S, min(row["duration_s"][g] for g in on) - interval)
        steps = math.ceil(settled / interval - 1e-9)
        settle_times.append(steps * interval)
        spec = pipeline.case_spec(case, env, row, steps, snapshot_times_s=(0.0, steps * interval))
        jobs.append(Job(f"pool{k}", spec))
    return jobs, settle_times


@dataclasses.dataclass(frozen=True)
class _Reference:
    """What every pool case is compared against: the JAX pre-attack state and how to read the node-phases."""

    case: Case
    model: Any
    node_phases: list[tuple[str, str]]
    comparable: Callable[[np.ndarray], np.ndarray]  # :func:`_magnitudes` of the case
    v_pre: np.ndarray  # the JAX pre-attack node-phase voltages
    steady: Any  # the JAX pre-attack GFM outputs
    observed: list[int]  # the rows of the inverters' node-phases


def _reference(case: Case, params) -> _Reference:
    """The JAX side of the comparison that does not depend on the attack."""
    from jaxmg.grid.network import build_network
    from validate.gridlabd.glm_export import exported_node_phases
    from validate.gridlabd.jax_reference import steady_node_voltages

    network = build_network(case)
    node_phases = exported_node_phases(case, network.info.node_phases)
    v_all, steady = steady_node_voltages(case, network)
    v_pre = v_all[[network.info.node_phase_index[key] for key in node_phases]]
    observed = [node_phases.index((inv.node, p)) for inv in case.inverters for p in "ABC"]
    return _Reference(case, params.model, node_phases, _magnitudes(case, node_phases), v_pre, steady, observed)


def _compare(ref: _Reference, row: dict, gld: dict, settle_time: float) -> tuple[dict, object]:
    """One pool case on both engines: the report's entry and the JAX trace (1 ms steps)."""
    from validate.gridlabd.jax_reference import set_point_schedule, steady_node_voltages, trace

    comparable, model = ref.comparable, ref.model
    v_settled_jax, settled = steady_node_voltages(_attacked_case(ref.case, row))
    pre = np.abs(comparable(gld["snapshots"][0]) - comparable(ref.v_pre))
    post = np.abs(comparable(gld["snapshots"][1]) - comparable(v_settled_jax))
    n_steps = round(settle_time / model.info.dt)
    jax_trace = trace(model, set_point_schedule(model, n_steps, pipeline.scenario(row)))
    gld_v = pipeline.at_integration_steps(gld["trace_voltage"], model.info.dt)[:n_steps]
    jax_v = jax_trace.terminal_voltage[: len(gld_v)]
    after = jax_trace.time_s[: len(gld_v)] >= pipeline.first_start(row)
    entry = {
        "scenario": row,
        "settled_at_s": settle_time,
        "pre_attack_max_dv_pu": float(pre.max()),
        "pre_attack_observed_max_dv_pu": float(pre[ref.observed].max()),
        "settled_max_dv_pu": float(post.max()),
        "settled_observed_max_dv_pu": float(post[ref.observed].max()),
        "settled_worst_node_phase": list(ref.node_phases[int(np.argmax(post))]),
        "trajectory_rms_dv_pu": float(np.sqrt(np.mean((gld_v[after] - jax_v[after]) ** 2))),
        "trajectory_max_dv_pu": float(np.abs(gld_v[after] - jax_v[after]).max()),
        "gfm_p_pu": {"jax": settled.p_pu.tolist(), "gridlabd": gld["trace_p"][-1].tolist()},
        "gfm_q_pu": {"jax": settled.q_pu.tolist(), "gridlabd": gld["trace_q"][-1].tolist()},
        "frequency_pu": {"jax": float(settled.frequency_pu), "gridlabd": gld["trace_frequency"][-1].tolist()},
        "pre_attack_gfm_p_pu": {"jax": ref.steady.p_pu.tolist(), "gridlabd": gld["trace_p"][0].tolist()},
        "wall_s": float(gld["wall_s"]),
    }
    return entry, jax_trace


def run(args: argparse.Namespace) -> int:
    """The training pool on GridLAB-D and in JAX; ``fidelity.json`` and ``fidelity.png``."""
    from jaxmg.env.environment import make
    from jaxmg.grid.case import load_case
    from jaxmg.outputs import write_json
    from jaxmg.provenance import git_revision

    case = load_case(args.case)
    env, params = make(case)
    pool = pipeline.scenario_rows(params.scenarios)
    out = cli.output_folder(args.out, "--out")
    jobs, settle_times = _jobs(case, env, pool)
    results, wall = pipeline.schedule(jobs, out / "cases", args, "GridLAB-D fidelity")
    ref = _reference(case, params)
    compared = [_compare(ref, row, results[f"pool{k}"], settle_times[k]) for k, row in enumerate(pool)]
    cases = [entry for entry, _ in compared]
    worst = {
        key: max(c[key] for c in cases)
        for key in ("pre_attack_max_dv_pu", "settled_max_dv_pu", "trajectory_rms_dv_pu", "trajectory_max_dv_pu")
    }
    report = {
        "case": case.name,
        "node_phases": len(ref.node_phases),
        "stepping": "time-accurate (validate.gridlabd.glm_export.TIME_ACCURATE_CRITERIA): one API step = one 1 ms step",
        "warmup_s": pipeline.WARMUP_S,
        "worst": worst,
        "cases": cases,
        "wall_s": wall,
        "git_revision": git_revision(),
    }
    write_json(out / "fidelity.json", report)
    _plot(ref, pool, results, [jax_trace for _, jax_trace in compared], out / "fidelity.png")
    print(
        f"{len(pool)} training-pool attacks, {len(ref.node_phases)} node-phases: max |dV| "
        f"{worst['pre_attack_max_dv_pu']:.2e} pu before the attack, {worst['settled_max_dv_pu']:.2e} pu settled; "
        "observed-voltage trajectories RMS "
        f"<= {worst['trajectory_rms_dv_pu']:.2e} pu (max {worst['trajectory_max_dv_pu']:.2e}); {wall / 60:.1f} min"
    )
    print(f"wrote {out / 'fidelity.json'}, {out / 'fidelity.png'}")
    return 0


def _plot(ref: _Reference, pool: list[dict], results: dict, traces: list, path: Path) -> None:
    """The pre-attack gap over every node-phase, then each pool case's attacked GFM bus on both engines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    case = ref.case
    fig, axes = plt.subplots(len(pool) + 1, 1, figsize=(8, 2.2 * (len(pool) + 1)))
    jax_pre = ref.comparable(ref.v_pre)
    axes[0].plot(jax_pre, ref.comparable(results["pool0"]["snapshots"][0]) - jax_pre, ".", markersize=3)
    axes[0].set_xlabel("|V| JAX [pu]")
    axes[0].set_ylabel("GLD - JAX\n[pu]")
    axes[0].set_title(f"pre-attack steady state, {len(ref.v_pre)} node-phases", fontsize=9)
    for k, (ax, row) in enumerate(zip(axes[1:], pool, strict=True)):
        g = row["attacked"].index(True)  # the first attacked GFM's bus
        gfm = case.gfms[g]
        position = [inv.number for inv in case.inverters].index(gfm.number)
        jax_trace, gld = traces[k], results[f"pool{k}"]
        for p, phase in enumerate("ABC"):
            ax.plot(gld["trace_time"], gld["trace_voltage"][:, position, p], color=f"C{p}", label=f"{phase} GridLAB-D")
            ax.plot(
                jax_trace.time_s, jax_trace.terminal_voltage[:, position, p], ":", color=f"C{p}", label=f"{phase} JAX"
            )
        ax.axvline(row["start_s"][g], color="k", linestyle=":", linewidth=1)
        ax.set_ylabel(f"bus {gfm.number}\n|V| [pu]")
        pset = f", Pset {row['dp'][g]:+.0%}" if row["dp"][g] else ""
        ax.set_title(f"GFM {gfm.number} Vset {row['dv'][g]:+.0%}{pset} at {row['start_s'][g]:.1f} s", fontsize=9)
        ax.grid(alpha=0.3)
    axes[1].legend(ncol=3, fontsize=6, loc="lower right")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    outputs.save_figure(fig, path, dpi=110)
    plt.close(fig)
