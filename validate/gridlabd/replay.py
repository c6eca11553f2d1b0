"""Replay trained policies on GridLAB-D over HELICS, and measure how closely the JAX model follows GridLAB-D.

    python -m validate.gridlabd --policy ckpt/ [--cases 4] [--workers 2 | --scheduler ADDRESS] [--out DIR] [--seed S]
    python -m validate.gridlabd --policy ckpt/ --suite [--cases-per-family 5] [--families a,b] [--baselines FILE]
    python -m validate.gridlabd --policy ckpt/ --attacks attack/worst_test_magnitude_ckpt.json [--cases 5]
    python -m validate.gridlabd --fidelity [--case CASE] [--workers 2] [--out DIR]

Replay: the test attacks of ``evaluate.policy`` (same distribution, seed and recovery rule) run on GridLAB-D
twice, with every owner's policy federate and without a controller, and in JAX with the same policy. Writes
``summary.json`` (recovery rates and rewards on both engines, per-case agreement, wall times),
``reward_histogram.png``, ``bus_voltages.png`` (GridLAB-D, the median controlled case, with and without the
agents) and ``jax_vs_gridlabd.png`` (the same case on both engines). On GridLAB-D a case's observations are
normalized by the voltages GridLAB-D itself shows before the attack, as an owner would measure them.

Suite (``--suite``): every test family of the evaluation suite (``evaluate.benchmark``; each family's own seed and
faults) whose faults the replay expresses, ``--cases-per-family`` cases each, on GridLAB-D with the owners'
policy federates and with owners running the integral controller (its gain and alarm from ``--baselines``, as in
``evaluate.benchmark``), and in JAX on the same cases. Meter noise is added to the readings the owners receive and
the corrections travel over a link that is late or lossy as the family says (``validate.cosim.protocol``); a
family with other faults (bias, dropout, stuck or spoofed meters) is listed as not replayed. Writes
``suite.json`` (per family and controller: recovery on both engines and whether the verdicts agree, case by
case; the median case's cost by part) and ``suite.md``.

Searched attacks: the worst attacks that ``evaluate.attack`` found against the same run (``--attacks``, its
``worst_<budget>_<run>.json``; those that broke the policy in JAX first, the deepest first) run on GridLAB-D with
the owners' policy federates: their Vset and Pset sequences added to the GFMs' set-points interval by interval,
their false data to the readings the owners receive. Writes ``summary.json`` (recovery on both engines, per case
the deepest judged excursion on each, agreement) and ``worst_jax_vs_gridlabd.png``: whether an attack found
through the JAX model breaks the policy on GridLAB-D too, or only exploits the model's errors.

Fidelity: each no-control attack of the training pool on GridLAB-D beside the JAX model: every node-phase
voltage in the steady state before the attack and in the settled state after it, the GFM P, Q and frequency,
and the observed voltages' trajectories (RMS difference). Writes ``fidelity.json`` and ``fidelity.png``.

Benign events (load and GFL output steps, :mod:`jaxmg.env.events`, the suite's benign families) are not
replayed: the exported GLM holds the loads as fixed ZIP ``load`` objects and the GFLs' ``Pref``/``Qref`` as
constants, and the federate publishes voltages and writes only the GFMs' set-points. Replaying them takes
either a GridLAB-D ``player`` per load (its ``constant_power_A/B/C`` scaled from the event's instant, written
from :func:`jaxmg.env.events.event_inputs_numpy` on the 1 ms grid) or the federate setting the loads'
``constant_power_X`` and the GFLs' ``Pref``/``Qref`` at the switching step, as it sets the attacked Vset now;
until then the unnecessary-action rate is measured on the JAX model only.

GridLAB-D runs 1 ms steps, one core per case, so a replay takes minutes per case; the README's measured
table has the wall times. Every case is a task of Dask distributed (:mod:`validate.cosim.scheduling`): on a
local cluster of ``--workers`` processes, or on the cluster of the scheduler at ``--scheduler``. An interrupted
report resumes: cases already run with the same settings are read back from ``cases/``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import math
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxmg import cli
from jaxmg.errors import UsageError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, Case
from jaxmg.processes import Terminated, interrupt_on_termination
from jaxmg.provenance import git_revision
from validate.cosim.protocol import CaseSpec
from validate.cosim.scheduling import Job, run_cases

WARMUP_S = 1.0
SETTLE_S = 2.5  # after the attack, the voltage loop (slowest mode -6.3 /s) has settled to 1e-6
TRACE_EVERY_STEPS = 10
CASE_TIMEOUT_S = 3600.0
COST_PARTS = ("model_load", "helics_connect", "warmup", "episode")  # a case's cost_s (validate.gridlabd.federate)


def _run_all(jobs: list[Job], out: Path, args: argparse.Namespace, label: str) -> tuple[dict, float]:
    """Every job as a task of Dask distributed (:mod:`validate.cosim.scheduling`): name -> arrays, wall time."""
    return run_cases(jobs, out, workers=args.workers, scheduler=args.scheduler, label=label, timeout_s=CASE_TIMEOUT_S)


def _policy_digest(owners: list[Path]) -> str:
    """The sha256 of the owners' policy files: a report resumes only the cases of the same policy."""
    return hashlib.sha256(b"".join(path.read_bytes() for path in owners)).hexdigest()


def _spec(case: Case, env, scenario: dict, episode_steps: int, **extra) -> CaseSpec:
    from jaxmg.env.attacks import ATTACK_FIELDS

    return CaseSpec(
        case=str(case.folder.resolve()),
        **{key: list(scenario[key]) for key in ATTACK_FIELDS},
        episode_steps=episode_steps,
        control_interval_s=env.config.control_interval_s,
        jax_step_s=env.config.integration_step_s,
        warmup_s=WARMUP_S,
        trace_every_steps=TRACE_EVERY_STEPS,
        agent_inverters=[list(a) for a in env.agent_inverters],
        **extra,
    )


def _scenario(row: dict):
    """One row of :func:`_scenario_rows` as an attack scenario (float32, as the environment holds it)."""
    from jaxmg.env.attacks import scenario_from_row

    return scenario_from_row(row)


def _scenario_rows(scenarios) -> list[dict]:
    """Per scenario of a table, its per-GFM fields as plain lists (``ATTACK_FIELDS``)."""
    from jaxmg.env.attacks import scenario_row

    return [scenario_row(scenarios.take(k)) for k in range(len(scenarios))]


def _first_start(row: dict) -> float:
    """A row's first attack instant over its attacked GFMs (a coordinated attack's first)."""
    return min(s for s, on in zip(row["start_s"], row["attacked"], strict=True) if on)


# --- replay --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class _GridLabDEpisode:
    """A GridLAB-D episode in the shape :func:`jaxmg.plots.gfm_bus_voltages` reads."""

    voltage: np.ndarray  # (T, agents, 3, 3)


def _episode_rewards(env, params, result: dict, scenario: dict) -> np.ndarray:
    """(T, agents) paper eq. (6) on a GridLAB-D episode, against its own pre-attack voltages."""
    import jax
    import jax.numpy as jnp

    from jaxmg.env.attacks import attack_started

    own = params.replace(v_steady=jnp.asarray(result["v_pre"], params.v_steady.dtype))
    voltage = jnp.asarray(result["interval_voltage"], own.v_steady.dtype)
    action = jnp.asarray(result["interval_correction"] / env.config.v_correction_scale_pu, own.v_steady.dtype)
    attacked = attack_started(_scenario(scenario), result["interval_time_s"], env.config.integration_step_s)
    return np.asarray(jax.vmap(env.reward, in_axes=(0, 0, 0, None))(voltage, action, attacked, own))


def replay(args) -> int:
    import jax

    from jaxmg import plots
    from jaxmg.env.controllers import no_control
    from jaxmg.env.recovery import recovered_mask
    from jaxmg.plots import plot_histogram
    from jaxmg.runs import checkpoint as ckpt
    from jaxmg.runs.evaluation import recovered, rollouts
    from jaxmg.runs.trained import load_trained, policy_fn
    from validate.cosim.owner_policy import export_owner_policies

    case, env, params, trainer, state, step = load_trained(args.policy)
    out = cli.output_folder(args.out or args.policy / "gridlabd", "--out")
    owners = export_owner_policies(env, trainer, state, out / "owners")
    scenarios = env.config.test_attacks.sample(args.cases, seed=args.seed)
    rows = _scenario_rows(scenarios)
    controlled_jax = rollouts(env, params, scenarios, *policy_fn(trainer, state))
    uncontrolled_jax = rollouts(env, params, scenarios, *no_control(env))
    steps = env.config.episode_steps
    jobs = []
    digest = _policy_digest(owners)
    for k, row in enumerate(rows):
        jobs.append(Job(f"case{k:03d}_agents", _spec(case, env, row, steps, policy_digest=digest), tuple(owners)))
        jobs.append(Job(f"case{k:03d}_none", _spec(case, env, row, steps)))
    results, wall = _run_all(jobs, out / "cases", args, "GridLAB-D replay")
    interval = env.config.control_interval_s
    band = float(params.band)
    start = np.array([_first_start(r) for r in rows])
    report: dict = {}
    rewards = {}
    for mode in ("agents", "none"):
        episodes = [results[f"case{k:03d}_{mode}"] for k in range(len(rows))]
        ratio = np.stack([e["interval_voltage"] / e["v_pre"] for e in episodes])
        reward = np.stack([_episode_rewards(env, params, e, row) for e, row in zip(episodes, rows, strict=True)])
        rewards[mode] = reward.sum(axis=(1, 2))
        recovered_cases = recovered_mask(ratio, start, interval, band)
        report[mode] = {
            "recovery_rate": float(recovered_cases.mean()),
            "recovered": recovered_cases.tolist(),
            "reward_global": {"mean": float(rewards[mode].mean()), "std": float(rewards[mode].std())},
            "wall_s_per_case": float(np.mean([float(e["wall_s"]) for e in episodes])),
        }
    agreement = []
    for k in range(len(rows)):
        gld = results[f"case{k:03d}_agents"]["interval_voltage"]
        jx = np.asarray(controlled_jax.voltage[k])
        agreement.append(
            {"rms_dv_pu": float(np.sqrt(np.mean((gld - jx) ** 2))), "max_dv_pu": float(np.abs(gld - jx).max())}
        )
    jax_rewards = np.asarray(controlled_jax.reward).sum(axis=(1, 2))
    summary = {
        "policy": str(args.policy),
        "checkpoint_iteration": step,
        "cases": args.cases,
        "seed": env.config.test_attacks.seed if args.seed is None else args.seed,
        "scenarios": rows,
        "recovery_rule": f"inside +-{band:.0%} of the pre-attack voltages from 10 control steps after the attack "
        "to the episode end (evaluate.policy's rule)",
        "gridlabd": {"controller": report["agents"], "no_controller": report["none"]},
        "jax": {
            "controller": {
                "recovery_rate": float(recovered(env, params, controlled_jax, scenarios).mean()),
                "reward_global_mean": float(jax_rewards.mean()),
            },
            "no_controller": {
                "recovery_rate": float(recovered(env, params, uncontrolled_jax, scenarios).mean()),
                "reward_global_mean": float(np.asarray(uncontrolled_jax.reward).sum(axis=(1, 2)).mean()),
            },
        },
        "jax_vs_gridlabd_controlled": agreement,
        "wall_s": wall,
        "workers": args.scheduler or args.workers,
        "git_revision": git_revision(),
    }
    ckpt.write_json(out / "summary.json", summary)
    plot_histogram(rewards["agents"], rewards["none"], out / "reward_histogram.png")
    median = int(np.argsort(rewards["agents"])[len(rows) // 2])
    gld_params = params.replace(v_steady=results[f"case{median:03d}_agents"]["v_pre"])
    labels = [f"bus {case.gfms[g].number}" for g in env.agent_gfm_index]
    plots.gfm_bus_voltages(
        env,
        gld_params,
        [
            ("no controller", _GridLabDEpisode(results[f"case{median:03d}_none"]["interval_voltage"]), ":"),
            ("trained agents", _GridLabDEpisode(results[f"case{median:03d}_agents"]["interval_voltage"]), "-"),
        ],
        _first_start(rows[median]),
        labels,
        out / "bus_voltages.png",
        title=f"GridLAB-D, test case {median}",
    )
    plots.gfm_bus_voltages(
        env,
        params,
        [
            ("JAX", jax.tree_util.tree_map(lambda x: x[median], controlled_jax), ":"),
            ("GridLAB-D", _GridLabDEpisode(results[f"case{median:03d}_agents"]["interval_voltage"]), "-"),
        ],
        _first_start(rows[median]),
        labels,
        out / "jax_vs_gridlabd.png",
        title=f"test case {median} with the trained agents: JAX model vs GridLAB-D",
    )
    a, n = report["agents"], report["none"]
    print(
        f"{args.cases} test cases on GridLAB-D: recovered {a['recovery_rate']:.0%} with the agents, "
        f"{n['recovery_rate']:.0%} without (JAX: {summary['jax']['controller']['recovery_rate']:.0%} / "
        f"{summary['jax']['no_controller']['recovery_rate']:.0%}); mean global reward {a['reward_global']['mean']:.3f} "
        f"vs {n['reward_global']['mean']:.3f}; {wall / 60:.1f} min"
    )
    print(f"wrote {out / 'summary.json'}, reward_histogram.png, bus_voltages.png, jax_vs_gridlabd.png")
    return 0


# --- searched attacks ----------------------------------------------------------------------------------

SEARCHED_CHANNELS = ("v_set", "p_set", "sensor")  # the fields of jaxmg.env.attacks.AttackSequences


def _read_attacks(path: Path, policy: Path, iteration: int) -> dict:
    """The worst attacks ``evaluate.attack`` found against the run ``policy`` (``worst_<budget>_<controller>.json``),
    refused in one line when the file is not one, or was found against another controller or checkpoint."""
    import json

    where = f"--attacks {path}"
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise UsageError(f"{where}: not a worst-attack file of evaluate.attack ({error})") from None
    if not isinstance(data, dict) or not isinstance(data.get("attacks"), list) or not data["attacks"]:
        raise UsageError(
            f"{where}: field 'attacks' is missing or empty (evaluate.attack writes worst_<budget>_<run>.json)"
        )
    if "policy" not in data:
        raise UsageError(f"{where}: field 'policy' is missing: found against {data.get('controller')!r}, not a run")
    if Path(data["policy"]) != policy.resolve() or data.get("checkpoint_iteration") != iteration:
        raise UsageError(
            f"{where}: field 'policy' = {data['policy']} (iteration {data.get('checkpoint_iteration')}): found "
            f"against another run than --policy {policy} (iteration {iteration})"
        )
    return data


def _searched(env, params, data: dict, path: Path, chosen: list[int]):
    """The chosen attacks of a worst-attack file: their scenario rows, and the scenarios and
    :class:`AttackSequences` batched."""
    import jax
    import jax.numpy as jnp

    from jaxmg.env.attacks import AttackSequences

    dtype = params.v_steady.dtype
    zeros = AttackSequences.zeros(
        env.config.episode_steps, params.model.n_gfm, env.n_agents, env.max_inverters_per_agent, dtype
    )
    rows, sequences = [], []
    for k in chosen:
        entry = data["attacks"][k]
        fields = {}
        for channel in SEARCHED_CHANNELS:
            if channel not in entry:
                continue
            value = np.asarray(entry[channel], np.float64)
            expected = getattr(zeros, channel).shape
            if value.shape != expected or not np.all(np.isfinite(value)):
                raise UsageError(
                    f"--attacks {path}: field attacks[{k}].{channel} has shape {value.shape}, expected {expected} "
                    "finite values (the case's episode, GFMs and owners)"
                )
            fields[channel] = jnp.asarray(value, dtype)
        rows.append(entry["scenario"])
        sequences.append(zeros.replace(**fields))

    def stacked(items):
        return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *items)

    return rows, stacked([_scenario(row) for row in rows]), stacked(sequences)


# --- the evaluation suite on GridLAB-D -------------------------------------------------------------------

# The faults of a test family that the replay expresses, and the CaseSpec field each becomes.
REPLAYED_FAULTS = {
    "noise_std": "noise_std",
    "correction_delay": "correction_delay_steps",
    "correction_drop_prob": "correction_drop_prob",
}


def _fault_fields(family, case_index: int) -> dict:
    """A family's faults as CaseSpec fields, with the case's own fault seed (the family's seed and its index)."""
    fields = {REPLAYED_FAULTS[key]: value for key, value in family.faults}
    if "correction_delay_steps" in fields:
        fields["correction_delay_steps"] = int(fields["correction_delay_steps"])
    return fields | {"fault_seed": int(family.attacks.seed) * 1000 + case_index}


def replay_suite(args) -> int:
    """Every test family the replay can express, on GridLAB-D and in JAX, for the trained agents and the integral
    controller: the same cases on both engines (``--cases-per-family`` of each family's own draw)."""
    from jaxmg.env.controllers import integral_controller
    from jaxmg.env.environment import make
    from jaxmg.env.recovery import frequency_inside_band, recovered_mask
    from jaxmg.runs import checkpoint as ckpt
    from jaxmg.runs.baselines import load_gains
    from jaxmg.runs.evaluation import family_inputs, recovered, rollouts
    from jaxmg.runs.trained import load_trained, policy_fn
    from validate.cosim.owner_policy import export_integral_owners, export_owner_policies

    case, env, params, trainer, state, step = load_trained(args.policy)
    gains = dict(load_gains(args.baselines)["integral"])
    unknown = sorted(set(args.families or ()) - {f.name for f in env.config.test_families})
    if unknown:
        raise UsageError(f"--families: no test family {unknown[0]!r} in the case {case.name}")
    absolute_env, absolute_params = make(case, action_mode="absolute")
    integral_env = absolute_env.with_arming_level(gains.pop("arming_level"))
    out = cli.output_folder(args.out or args.policy / "gridlabd_suite", "--out")
    owners = {
        "fedsac": tuple(export_owner_policies(env, trainer, state, out / "owners")),
        "integral": tuple(export_integral_owners(integral_env, gains["gain"], out / "owners_integral")),
    }
    digests = {name: _policy_digest(list(paths)) for name, paths in owners.items()}
    base_hz = case.base.frequency_hz
    families, skipped = [], {}
    for family in env.config.test_families:
        if args.families and family.name not in args.families:
            continue
        other = sorted({key for key, _ in family.faults} - set(REPLAYED_FAULTS))
        if other:
            skipped[family.name] = f"faults the replay does not express: {', '.join(other)}"
            continue
        families.append(family)
    interval, steps = env.config.control_interval_s, env.config.episode_steps
    jobs, jax_verdicts, rows_of = [], {}, {}
    for family in families:
        policy_params, scenarios = family_inputs(params, family, args.cases_per_family)
        integral_params, _ = family_inputs(absolute_params, family, args.cases_per_family)
        controllers = {
            "fedsac": (env, policy_params, policy_fn(trainer, state)),
            "integral": (integral_env, integral_params, integral_controller(integral_env, integral_params, **gains)),
        }
        jax_verdicts[family.name] = {
            name: recovered(e, p, rollouts(e, p, scenarios, *controller), scenarios, family.criterion, base_hz)
            for name, (e, p, controller) in controllers.items()
        }
        rows_of[family.name] = _scenario_rows(scenarios)
        for k, row in enumerate(rows_of[family.name]):
            for name in controllers:
                spec = _spec(case, env, row, steps, policy_digest=digests[name], **_fault_fields(family, k))
                jobs.append(Job(f"{family.name}_{k:03d}_{name}", spec, owners[name]))
    results, wall = _run_all(jobs, out / "cases", args, "GridLAB-D suite")
    band = float(params.band)
    table = {}
    for family in families:
        rows = rows_of[family.name]
        start = np.array([_first_start(r) for r in rows])
        table[family.name] = {"criterion": family.criterion, "faults": dict(family.faults)}
        for name in owners:
            episodes = [results[f"{family.name}_{k:03d}_{name}"] for k in range(len(rows))]
            ratio = np.stack([e["interval_voltage"] / e["v_pre"] for e in episodes])
            also = None
            if family.criterion == "voltage_and_frequency":
                frequency = np.stack([e["interval_frequency"] for e in episodes])
                also = frequency_inside_band(frequency, base_hz, env.config.frequency_band_hz)
            on_gridlabd = recovered_mask(ratio, start, interval, band, also)
            in_jax = np.asarray(jax_verdicts[family.name][name])
            table[family.name][name] = {
                "gridlabd_recovery_rate": float(on_gridlabd.mean()),
                "jax_recovery_rate": float(in_jax.mean()),
                "verdicts_agree": float(np.mean(on_gridlabd == in_jax)),
                "gridlabd_recovered": on_gridlabd.astype(int).tolist(),
                "jax_recovered": in_jax.astype(int).tolist(),
            }
    cost = np.stack([results[job.name]["cost_s"] for job in jobs])
    summary = {
        "policy": str(args.policy),
        "checkpoint_iteration": step,
        "integral_gain": gains["gain"],
        "integral_arming_level": integral_env.config.arming_level,
        "cases_per_family": args.cases_per_family,
        "families": table,
        "skipped_families": skipped,
        "scenarios": rows_of,
        "cases": len(jobs),
        "wall_s": wall,  # of this command; cases read back from an earlier, interrupted one take none
        "case_cost_s_median": dict(zip(COST_PARTS, np.median(cost, axis=0).tolist(), strict=True)),
        "case_wall_s_median": float(np.median([float(results[job.name]["wall_s"]) for job in jobs])),
        "workers": args.scheduler or args.workers,
        "git_revision": git_revision(),
    }
    ckpt.write_json(out / "suite.json", summary)
    lines = [
        f"GridLAB-D vs JAX, {args.cases_per_family} cases per family (recovery rate; verdicts agree)",
        "",
        "| family | FedSAC GridLAB-D | FedSAC JAX | agree | integral GridLAB-D | integral JAX | agree |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, rows in table.items():
        f, i = rows["fedsac"], rows["integral"]
        lines.append(
            f"| {name} | {f['gridlabd_recovery_rate']:.0%} | {f['jax_recovery_rate']:.0%} | {f['verdicts_agree']:.0%} "
            f"| {i['gridlabd_recovery_rate']:.0%} | {i['jax_recovery_rate']:.0%} | {i['verdicts_agree']:.0%} |"
        )
    lines += [f"\nnot replayed: {name} ({why})" for name, why in skipped.items()]
    (out / "suite.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"{len(jobs)} GridLAB-D cases in {wall / 60:.1f} min; wrote {out / 'suite.json'}, {out / 'suite.md'}")
    return 0


def replay_attacks(args) -> int:
    """The worst attacks of ``--attacks`` on GridLAB-D with the owners' policy federates, beside JAX."""
    import jax

    from jaxmg import plots
    from jaxmg.env.recovery import judged_steps, recovered_mask
    from jaxmg.env.rollout import run_episode
    from jaxmg.runs import checkpoint as ckpt
    from jaxmg.runs.evaluation import recovered
    from jaxmg.runs.trained import load_trained, policy_fn
    from validate.cosim.owner_policy import export_owner_policies

    case, env, params, trainer, state, step = load_trained(args.policy)
    data = _read_attacks(args.attacks, args.policy, step)
    attacks = data["attacks"]
    # The attacks that broke the policy in JAX first, the worst (largest surrogate) of them first.
    order = sorted(
        range(len(attacks)),
        key=lambda k: (attacks[k]["recovered"] or not attacks[k]["converged"], -attacks[k]["objective"]),
    )
    chosen = order[: args.cases]
    rows, scenarios, sequences = _searched(env, params, data, args.attacks, chosen)
    out = cli.output_folder(args.out or args.policy / "gridlabd_attacks", "--out")
    owners = export_owner_policies(env, trainer, state, out / "owners")
    policy, carry = policy_fn(trainer, state)

    def attacked_episode(scenario, sequence):
        return run_episode(env, params.replace(attack_sequences=sequence), scenario, policy, carry)

    jax_run = jax.jit(jax.vmap(attacked_episode))(scenarios, sequences)
    jax_recovered = recovered(env, params, jax_run, scenarios)
    steps, interval, band = env.config.episode_steps, env.config.control_interval_s, float(params.band)
    digest = _policy_digest(owners)
    jobs = []
    for k, (index, row) in enumerate(zip(chosen, rows, strict=True)):
        sensor = np.asarray(sequences.sensor[k])  # (T, owners, inverter slots, 3): the owners' real slots only
        per_owner = [sensor[:, a, : len(members)].reshape(steps, -1) for a, members in enumerate(env.agent_inverters)]
        sequence_fields = {
            "v_set_sequence": np.asarray(sequences.v_set[k]).tolist() if "v_set" in attacks[index] else [],
            "p_set_sequence": np.asarray(sequences.p_set[k]).tolist() if "p_set" in attacks[index] else [],
            "sensor_sequence": np.concatenate(per_owner, axis=1).tolist() if "sensor" in attacks[index] else [],
        }
        spec = _spec(case, env, row, steps, policy_digest=digest, **sequence_fields)
        jobs.append(Job(f"attack{index:03d}", spec, tuple(owners)))
    results, wall = _run_all(jobs, out / "cases", args, "GridLAB-D replay of the worst attacks")
    start = np.array([_first_start(r) for r in rows])
    episodes = [results[job.name] for job in jobs]
    ratio = np.stack([e["interval_voltage"] / e["v_pre"] for e in episodes])
    gld_recovered = recovered_mask(ratio, start, interval, band)
    judged = judged_steps(start, interval, steps)

    def worst_excursion(r: np.ndarray) -> np.ndarray:
        """(cases,) the largest judged |V / V_ss - 1| over every observed phase, in band units."""
        deviation = np.abs(r - 1.0).reshape(r.shape[0], steps, -1).max(axis=2)
        return np.where(judged, deviation, 0.0).max(axis=1) / band

    jax_ratio = np.asarray(jax_run.voltage / params.v_steady)
    gld_depth, jax_depth = worst_excursion(ratio), worst_excursion(jax_ratio)
    cases = []
    for k, index in enumerate(chosen):
        gld, jx = episodes[k]["interval_voltage"], np.asarray(jax_run.voltage[k])
        cases.append(
            {
                "attack": index,
                "scenario": rows[k],
                "objective": attacks[index]["objective"],
                "search_recovered": attacks[index]["recovered"],
                "jax_recovered": bool(jax_recovered[k]),
                "gridlabd_recovered": bool(gld_recovered[k]),
                "jax_worst_judged_excursion_band": float(jax_depth[k]),
                "gridlabd_worst_judged_excursion_band": float(gld_depth[k]),
                "rms_dv_pu": float(np.sqrt(np.mean((gld - jx) ** 2))),
                "max_dv_pu": float(np.abs(gld - jx).max()),
                "wall_s": float(episodes[k]["wall_s"]),
            }
        )
    summary = {
        "policy": str(args.policy),
        "checkpoint_iteration": step,
        "attacks_file": str(args.attacks),
        "budget": data.get("budget"),
        "budget_description": data.get("budget_description"),
        "search": {key: data.get(key) for key in ("steps", "restarts")},
        "recovery_rule": f"inside +-{band:.0%} of the pre-attack voltages from 10 control steps after the attack "
        "to the episode end (evaluate.policy's rule)",
        "gridlabd": {"recovery_rate": float(gld_recovered.mean())},
        "jax": {"recovery_rate": float(jax_recovered.mean())},
        "verdicts_agree": float(np.mean(gld_recovered == jax_recovered)),
        "cases": cases,
        "wall_s": wall,
        "workers": args.scheduler or args.workers,
        "git_revision": git_revision(),
    }
    ckpt.write_json(out / "summary.json", summary)
    worst = int(np.argmax(jax_depth))
    plots.gfm_bus_voltages(
        env,
        params,
        [
            ("JAX", jax.tree_util.tree_map(lambda x: x[worst], jax_run), ":"),
            ("GridLAB-D", _GridLabDEpisode(episodes[worst]["interval_voltage"]), "-"),
        ],
        _first_start(rows[worst]),
        [f"bus {case.gfms[g].number}" for g in env.agent_gfm_index],
        out / "worst_jax_vs_gridlabd.png",
        title=f"worst attack {chosen[worst]} ({data.get('budget')}) with the trained agents: JAX vs GridLAB-D",
    )
    print(
        f"{len(chosen)} worst attacks ({data.get('budget')}) on GridLAB-D: recovered {gld_recovered.mean():.0%} "
        f"with the agents (JAX: {jax_recovered.mean():.0%}); verdicts agree on {summary['verdicts_agree']:.0%}; "
        f"{wall / 60:.1f} min"
    )
    print(f"wrote {out / 'summary.json'}, {out / 'worst_jax_vs_gridlabd.png'}")
    return 0


# --- fidelity ------------------------------------------------------------------------------------------


def _attacked_case(case, scenario: dict):
    """``case`` with every attacked GFM's nominal Vset and Pset moved by its full offsets: the settled state of a
    step (or a ramp once it has risen) is a droop steady state."""
    inverters = list(case.inverters)
    for g, on in enumerate(scenario["attacked"]):
        if not on:
            continue
        target = case.gfms[g]
        k = inverters.index(target)
        inverters[k] = dataclasses.replace(
            target,
            p_set_kw=target.p_set_kw + scenario["dp"][g] * target.rating_kva,
            gfm=dataclasses.replace(target.gfm, v_set_pu=target.gfm.v_set_pu + scenario["dv"][g]),
        )
    return dataclasses.replace(case, inverters=tuple(inverters))


def _magnitudes(case, node_phases: list[tuple[str, str]]):
    """Phase magnitudes to compare: line-to-neutral, but line-to-line (over sqrt 3) on a delta secondary,
    whose line-to-neutral voltages depend on where each engine puts its floating neutral."""
    from jaxmg.grid.network import topology

    delta = {x.node_low for x in topology(case).transformers if x.conn_low == "delta"}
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


def fidelity(args) -> int:
    from jaxmg.env.environment import make
    from jaxmg.grid.case import load_case
    from jaxmg.grid.network import build_network
    from jaxmg.runs import checkpoint as ckpt
    from validate.gridlabd.jax_reference import set_point_schedule, steady_node_voltages, trace

    case = load_case(args.case)
    env, params = make(case)
    pool = _scenario_rows(params.scenarios)
    out = cli.output_folder(args.out or Path("fidelity"), "--out")
    interval = env.config.control_interval_s
    node_phases = list(build_network(case).info.node_phases)
    jobs, settle_times = [], []
    for k, row in enumerate(pool):
        on = [g for g, attacked in enumerate(row["attacked"]) if attacked]
        last_rise = max(row["start_s"][g] + row["ramp_s"][g] for g in on)
        settled = last_rise + min(SETTLE_S, min(row["duration_s"][g] for g in on) - interval)
        steps = math.ceil(settled / interval - 1e-9)
        settle_times.append(steps * interval)
        spec = _spec(case, env, row, steps, snapshot_times_s=(0.0, steps * interval))
        jobs.append(Job(f"pool{k}", spec))
    results, wall = _run_all(jobs, out / "cases", args, "GridLAB-D fidelity")
    v_pre_jax, steady = steady_node_voltages(case)
    comparable = _magnitudes(case, node_phases)
    observed = [(inv.node, p) for inv in case.inverters for p in "ABC"]
    obs_index = [node_phases.index(x) for x in observed]
    model = params.model
    cases, traces = [], []
    for k, row in enumerate(pool):
        gld = results[f"pool{k}"]
        v_settled_jax, settled = steady_node_voltages(_attacked_case(case, row))
        pre = np.abs(comparable(gld["snapshots"][0]) - comparable(v_pre_jax))
        post = np.abs(comparable(gld["snapshots"][1]) - comparable(v_settled_jax))
        n_steps = round(settle_times[k] / model.info.dt)
        jax_trace = trace(model, set_point_schedule(model, n_steps, _scenario(row)))
        traces.append(jax_trace)
        stride = round(model.info.dt / (TRACE_EVERY_STEPS * 1e-3))
        gld_v = gld["trace_voltage"][stride - 1 :: stride][:n_steps]
        jax_v = jax_trace.terminal_voltage[: len(gld_v)]
        after = jax_trace.time_s[: len(gld_v)] >= _first_start(row)
        cases.append(
            {
                "scenario": row,
                "settled_at_s": settle_times[k],
                "pre_attack_max_dv_pu": float(pre.max()),
                "pre_attack_observed_max_dv_pu": float(pre[obs_index].max()),
                "settled_max_dv_pu": float(post.max()),
                "settled_observed_max_dv_pu": float(post[obs_index].max()),
                "settled_worst_node_phase": list(node_phases[int(np.argmax(post))]),
                "trajectory_rms_dv_pu": float(np.sqrt(np.mean((gld_v[after] - jax_v[after]) ** 2))),
                "trajectory_max_dv_pu": float(np.abs(gld_v[after] - jax_v[after]).max()),
                "gfm_p_pu": {"jax": settled.p_pu.tolist(), "gridlabd": gld["trace_p"][-1].tolist()},
                "gfm_q_pu": {"jax": settled.q_pu.tolist(), "gridlabd": gld["trace_q"][-1].tolist()},
                "frequency_pu": {"jax": float(settled.frequency_pu), "gridlabd": gld["trace_frequency"][-1].tolist()},
                "pre_attack_gfm_p_pu": {"jax": steady.p_pu.tolist(), "gridlabd": gld["trace_p"][0].tolist()},
                "wall_s": float(gld["wall_s"]),
            }
        )
    worst = {
        key: max(c[key] for c in cases)
        for key in ("pre_attack_max_dv_pu", "settled_max_dv_pu", "trajectory_rms_dv_pu", "trajectory_max_dv_pu")
    }
    report = {
        "case": case.name,
        "node_phases": len(node_phases),
        "stepping": "time-accurate (validate.gridlabd.glm_export.TIME_ACCURATE_CRITERIA): one API step = one 1 ms step",
        "warmup_s": WARMUP_S,
        "worst": worst,
        "cases": cases,
        "wall_s": wall,
        "git_revision": git_revision(),
    }
    out.mkdir(parents=True, exist_ok=True)
    ckpt.write_json(out / "fidelity.json", report)
    _plot_fidelity(case, pool, results, traces, comparable, v_pre_jax, out / "fidelity.png")
    print(
        f"{len(pool)} training-pool attacks, {len(node_phases)} node-phases: max |dV| "
        f"{worst['pre_attack_max_dv_pu']:.2e} pu before the attack, {worst['settled_max_dv_pu']:.2e} pu settled; "
        "observed-voltage trajectories RMS "
        f"<= {worst['trajectory_rms_dv_pu']:.2e} pu (max {worst['trajectory_max_dv_pu']:.2e}); {wall / 60:.1f} min"
    )
    print(f"wrote {out / 'fidelity.json'}, {out / 'fidelity.png'}")
    return 0


def _plot_fidelity(case, pool, results, traces, comparable, v_pre_jax, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(pool) + 1, 1, figsize=(8, 2.2 * (len(pool) + 1)))
    jax_pre = comparable(v_pre_jax)
    axes[0].plot(jax_pre, comparable(results["pool0"]["snapshots"][0]) - jax_pre, ".", markersize=3)
    axes[0].set_xlabel("|V| JAX [pu]")
    axes[0].set_ylabel("GLD - JAX\n[pu]")
    axes[0].set_title(f"pre-attack steady state, {len(v_pre_jax)} node-phases", fontsize=9)
    for k, (ax, row) in enumerate(zip(axes[1:], pool, strict=True)):
        g = row["attacked"].index(True)  # the first attacked GFM's bus
        gfm = case.gfms[g]
        position = [inv.number for inv in case.inverters].index(gfm.number)
        ref = traces[k]
        gld = results[f"pool{k}"]
        for p, phase in enumerate("ABC"):
            ax.plot(gld["trace_time"], gld["trace_voltage"][:, position, p], color=f"C{p}", label=f"{phase} GridLAB-D")
            ax.plot(ref.time_s, ref.terminal_voltage[:, position, p], ":", color=f"C{p}", label=f"{phase} JAX")
        ax.axvline(row["start_s"][g], color="k", linestyle=":", linewidth=1)
        ax.set_ylabel(f"bus {gfm.number}\n|V| [pu]")
        pset = f", Pset {row['dp'][g]:+.0%}" if row["dp"][g] else ""
        ax.set_title(f"GFM {gfm.number} Vset {row['dv'][g]:+.0%}{pset} at {row['start_s'][g]:.1f} s", fontsize=9)
        ax.grid(alpha=0.3)
    axes[1].legend(ncol=3, fontsize=6, loc="lower right")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--policy", type=Path, help="a training output folder (with checkpoints/) to replay")
    parser.add_argument("--fidelity", action="store_true", help="compare JAX and GridLAB-D on the training pool")
    parser.add_argument(
        "--case", default=DEFAULT_ISLANDED_CASE, help="case for --fidelity (a replay uses its checkpoint's)"
    )
    parser.add_argument(
        "--attacks",
        type=Path,
        help="replay the worst attacks evaluate.attack found against --policy (its worst_<budget>_<run>.json) instead",
    )
    parser.add_argument(
        "--cases",
        type=cli.positive_int,
        default=4,
        help="test attacks to replay (each runs twice), or with --attacks the worst attacks (those that broke the "
        "policy in JAX first)",
    )
    parser.add_argument(
        "--workers",
        type=cli.positive_int,
        help="GridLAB-D cases run at once on this machine (a Dask local cluster, one core each; default 2)",
    )
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the cases on the Dask cluster of the scheduler at ADDRESS (e.g. tcp://10.0.0.5:8786) instead; "
        "its workers start from a checkout of this project, one thread each, and see the report folder "
        "(validate.cosim.scheduling)",
    )
    parser.add_argument("--seed", type=int, help="test-case seed (default: the test distribution's own)")
    parser.add_argument(
        "--suite",
        action="store_true",
        help="replay the evaluation suite's test families (evaluate.benchmark) with the agents and the integral "
        "controller, beside JAX on the same cases",
    )
    parser.add_argument(
        "--cases-per-family", type=cli.positive_int, default=5, help="with --suite: cases of each family (default 5)"
    )
    parser.add_argument(
        "--families",
        type=lambda text: tuple(name.strip() for name in text.split(",")),
        help="with --suite: only these test families (comma-separated names)",
    )
    parser.add_argument(
        "--baselines", type=Path, help="with --suite: the integral controller's gain (evaluate.tune_baselines's file)"
    )
    parser.add_argument("--out", type=Path, help="report folder (default: POLICY/gridlabd, or fidelity/)")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked together without writing anything."""
    args = build_parser().parse_args(argv)
    if args.fidelity == (args.policy is not None):
        raise UsageError("give either --policy DIR (replay) or --fidelity")
    if args.scheduler is not None and args.workers is not None:
        raise UsageError("--workers: a --scheduler's cluster has its own workers; give one of the two")
    args.workers = args.workers or 2
    if args.attacks is not None and args.policy is None:
        raise UsageError("--attacks: give the run they were found against with --policy DIR")
    if args.policy is not None:
        from jaxmg.runs.checkpoint import check_run_folder

        check_run_folder(args.policy, "--policy")
    if args.suite and (args.policy is None or args.attacks is not None):
        raise UsageError("--suite: give the run with --policy DIR (and no --attacks)")
    default = "gridlabd_attacks" if args.attacks else "gridlabd_suite" if args.suite else "gridlabd"
    cli.check_output_folder(args.out or (args.policy / default if args.policy else Path("fidelity")), "--out")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: work(parse_args(argv)))


def work(args: argparse.Namespace) -> int:
    """Replay or fidelity; SIGINT, SIGHUP and SIGTERM stop every running case and end with 128 + signum."""
    interrupt_on_termination()
    try:
        if args.fidelity:
            return fidelity(args)
        if args.suite:
            return replay_suite(args)
        return replay_attacks(args) if args.attacks else replay(args)
    except KeyboardInterrupt as interrupt:
        signum = interrupt.signum if isinstance(interrupt, Terminated) else signal.SIGINT
        print(
            f"error: interrupted ({signal.Signals(signum).name}); the running cases' processes were stopped",
            file=sys.stderr,
        )
        return 128 + signum


if __name__ == "__main__":
    sys.exit(main())
