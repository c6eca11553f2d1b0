"""Replay the worst attacks that ``evaluate.attack`` found against the run (``--attacks``, its
``worst_<budget>_<run>.json``; the first ``--cases`` of them, those that broke the policy in JAX first, the
deepest first) on GridLAB-D with the owners' policy federates: their Vset and Pset sequences added to the
GFMs' set-points interval by interval, their false data to the readings the owners receive. Writes
``summary.json`` (recovery on both engines, per case the deepest judged excursion on each, agreement) and
``worst_jax_vs_gridlabd.png`` in ``--out`` (default POLICY/gridlabd_attacks): whether an attack found through
the JAX model breaks the policy on GridLAB-D too, or only exploits the model's errors.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from jaxmg import cli
from jaxmg.errors import UsageError
from validate.cosim.scheduling import Job
from validate.gridlabd import pipeline

HELP = "the worst attacks evaluate.attack found against the run, beside JAX"
REPORT_FOLDER = "gridlabd_attacks"
SEARCHED_CHANNELS = ("v_set", "p_set", "sensor")  # the fields of jaxmg.env.attacks.AttackSequences


def add_arguments(parser: cli.ArgumentParser) -> None:
    """The flags of this subcommand besides the shared ones (``--policy``, ``--cases``, the scheduling)."""
    parser.add_argument(
        "--attacks",
        type=Path,
        required=True,
        help="the worst attacks evaluate.attack found against --policy (its worst_<budget>_<run>.json)",
    )


def read_attacks(path: Path, policy: Path, iteration: int) -> dict:
    """The worst attacks ``evaluate.attack`` found against the run ``policy`` at checkpoint ``iteration``.

    Args:
        path: its ``worst_<budget>_<controller>.json``.
        policy: the run folder the attacks must have been found against.
        iteration: that run's checkpoint iteration.

    Returns:
        The file's contents.

    Raises:
        UsageError: in one line naming ``--attacks``, when the file is not one, or was found against another
            controller or checkpoint.
    """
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


def _chosen(attacks: list[dict], count: int) -> list[int]:
    """The ``count`` attacks to replay: those that broke the policy in JAX first, the worst (largest surrogate)
    of them first."""
    order = sorted(
        range(len(attacks)),
        key=lambda k: (attacks[k]["recovered"] or not attacks[k]["converged"], -attacks[k]["objective"]),
    )
    return order[:count]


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

    return rows, stacked([pipeline.scenario(row) for row in rows]), stacked(sequences)


def _jax_episodes(run: pipeline.TrainedRun, scenarios, sequences):
    """The batched JAX episodes of the trained agents under each scenario plus its searched sequences."""
    import jax

    from jaxmg.env.rollout import run_episode

    policy, carry = run.policy()

    def attacked_episode(scenario, sequence):
        return run_episode(run.env, run.params.replace(attack_sequences=sequence), scenario, policy, carry)

    return jax.jit(jax.vmap(attacked_episode))(scenarios, sequences)


def _jobs(run: pipeline.TrainedRun, attacks, chosen, rows, sequences, owners: pipeline.Owners) -> list[Job]:
    """Each chosen attack as a controlled GridLAB-D case, with the sequences of the channels its entry opens."""
    env, steps = run.env, run.env.config.episode_steps
    jobs = []
    for k, (index, row) in enumerate(zip(chosen, rows, strict=True)):
        sensor = np.asarray(sequences.sensor[k])  # (T, owners, inverter slots, 3): the owners' real slots only
        per_owner = [sensor[:, a, : len(members)].reshape(steps, -1) for a, members in enumerate(env.agent_inverters)]
        sequence_fields = {
            "v_set_sequence": np.asarray(sequences.v_set[k]).tolist() if "v_set" in attacks[index] else [],
            "p_set_sequence": np.asarray(sequences.p_set[k]).tolist() if "p_set" in attacks[index] else [],
            "sensor_sequence": np.concatenate(per_owner, axis=1).tolist() if "sensor" in attacks[index] else [],
        }
        spec = pipeline.case_spec(run.case, env, row, steps, policy_digest=owners.digest, **sequence_fields)
        jobs.append(Job(f"attack{index:03d}", spec, owners.paths))
    return jobs


def _worst_excursion(ratio: np.ndarray, rows: list[dict], run: pipeline.TrainedRun) -> np.ndarray:
    """(cases,) the largest judged |V / V_ss - 1| over every observed phase, in band units."""
    from jaxmg.env.recovery import judged_steps

    steps, band = run.env.config.episode_steps, float(run.params.band)
    start = np.array([pipeline.first_start(r) for r in rows])
    judged = judged_steps(start, run.env.config.control_interval_s, steps)
    deviation = np.abs(ratio - 1.0).reshape(ratio.shape[0], steps, -1).max(axis=2)
    return np.where(judged, deviation, 0.0).max(axis=1) / band


def _cases(attacks, chosen, rows, episodes, jax_run, verdicts: dict) -> list[dict]:
    """Per replayed attack: the search's verdict, each engine's verdict and deepest excursion, their gap."""
    cases = []
    for k, index in enumerate(chosen):
        cases.append(
            {
                "attack": index,
                "scenario": rows[k],
                "objective": attacks[index]["objective"],
                "search_recovered": attacks[index]["recovered"],
                "jax_recovered": bool(verdicts["jax_recovered"][k]),
                "gridlabd_recovered": bool(verdicts["gridlabd_recovered"][k]),
                "jax_worst_judged_excursion_band": float(verdicts["jax_depth"][k]),
                "gridlabd_worst_judged_excursion_band": float(verdicts["gridlabd_depth"][k]),
                **pipeline.voltage_gap(episodes[k]["interval_voltage"], jax_run.voltage[k]),
                "wall_s": float(episodes[k]["wall_s"]),
            }
        )
    return cases


def run(args: argparse.Namespace) -> int:
    """The chosen worst attacks on GridLAB-D with the owners' policy federates and in JAX; the summary and the
    figure of the deepest one in JAX."""
    from jaxmg.outputs import write_json
    from jaxmg.runs.evaluation import recovered

    trained = pipeline.load_run(args.policy)
    env, params = trained.env, trained.params
    data = read_attacks(args.attacks, args.policy, trained.step)
    attacks, chosen = data["attacks"], _chosen(data["attacks"], args.cases)
    rows, scenarios, sequences = _searched(env, params, data, args.attacks, chosen)
    out = cli.output_folder(args.out, "--out")
    owners = pipeline.export_policy_owners(trained, out / "owners")
    jax_run = _jax_episodes(trained, scenarios, sequences)
    jobs = _jobs(trained, attacks, chosen, rows, sequences, owners)
    results, wall = pipeline.schedule(jobs, out / "cases", args, "GridLAB-D replay of the worst attacks")
    episodes = [results[job.name] for job in jobs]
    verdicts = {
        "jax_recovered": recovered(env, params, jax_run, scenarios),
        "gridlabd_recovered": pipeline.recovered_on_gridlabd(episodes, rows, env, params),
        "jax_depth": _worst_excursion(np.asarray(jax_run.voltage / params.v_steady), rows, trained),
        "gridlabd_depth": _worst_excursion(pipeline.voltage_ratio(episodes), rows, trained),
    }
    gld_rate, jax_rate = float(verdicts["gridlabd_recovered"].mean()), float(verdicts["jax_recovered"].mean())
    summary = {
        "policy": str(args.policy),
        "checkpoint_iteration": trained.step,
        "attacks_file": str(args.attacks),
        "budget": data.get("budget"),
        "budget_description": data.get("budget_description"),
        "search": {key: data.get(key) for key in ("steps", "restarts")},
        "recovery_rule": pipeline.recovery_rule(float(params.band)),
        "gridlabd": {"recovery_rate": gld_rate},
        "jax": {"recovery_rate": jax_rate},
        "verdicts_agree": float(np.mean(verdicts["gridlabd_recovered"] == verdicts["jax_recovered"])),
        "cases": _cases(attacks, chosen, rows, episodes, jax_run, verdicts),
        **pipeline.provenance(args, wall),
    }
    write_json(out / "summary.json", summary)
    worst = int(np.argmax(verdicts["jax_depth"]))
    title = f"worst attack {chosen[worst]} ({data.get('budget')}) with the trained agents: JAX vs GridLAB-D"
    pipeline.plot_engines(
        trained, jax_run, worst, episodes[worst], rows[worst], out / "worst_jax_vs_gridlabd.png", title
    )
    print(
        f"{len(chosen)} worst attacks ({data.get('budget')}) on GridLAB-D: recovered {gld_rate:.0%} "
        f"with the agents (JAX: {jax_rate:.0%}); verdicts agree on {summary['verdicts_agree']:.0%}; "
        f"{wall / 60:.1f} min"
    )
    print(f"wrote {out / 'summary.json'}, {out / 'worst_jax_vs_gridlabd.png'}")
    return 0
