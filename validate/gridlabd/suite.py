"""Replay every test family of the evaluation suite (``evaluate.benchmark``; each family's own seed and faults)
whose faults the replay expresses, ``--cases-per-family`` cases each, on GridLAB-D with the owners' policy
federates and with owners running the integral controller (its gain and alarm from ``--baselines``, as in
``evaluate.benchmark``), and in JAX on the same cases. Meter noise is added to the readings the owners receive
and the corrections travel over a link that is late or lossy as the family says (``validate.cosim.protocol``);
a family with other faults (bias, dropout, stuck or spoofed meters) is listed as not replayed. A communicating
policy's messages, and the corrections its owners' consensus base hears from their neighbours, travel over links
that ``--message-loss`` and ``--message-late`` make lossy or late, on both engines (each engine draws its own
losses: the rates agree, not the draws). Writes
``suite.json`` (per family and controller: recovery on both engines and whether the verdicts agree, case by
case; the median case's cost by part) and ``suite.md`` in ``--out`` (default POLICY/gridlabd_suite).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from jaxmg import cli, outputs
from jaxmg.errors import UsageError
from jaxmg.grid.case import Case
from jaxmg.runs.trained import message_channel, on_message_links
from validate.cosim.scheduling import Job
from validate.gridlabd import pipeline

HELP = "the evaluation suite's test families, the agents and the integral controller, beside JAX"
REPORT_FOLDER = "gridlabd_suite"
CONTROLLERS = ("fedsac", "integral")

# The faults of a test family that the replay expresses, and the CaseSpec field each becomes.
REPLAYED_FAULTS = {
    "noise_std": "noise_std",
    "correction_delay": "correction_delay_steps",
    "correction_drop_prob": "correction_drop_prob",
}


def add_arguments(parser: cli.ArgumentParser) -> None:
    """The flags of this subcommand besides the shared ones (``--policy``, the scheduling)."""
    parser.add_argument("--cases-per-family", type=cli.positive_int, default=5, help="cases of each family (default 5)")
    parser.add_argument(
        "--families",
        type=lambda text: tuple(name.strip() for name in text.split(",")),
        help="only these test families (comma-separated names)",
    )
    parser.add_argument(
        "--baselines", type=Path, help="the integral controller's gain (evaluate.tune_baselines's file)"
    )
    parser.add_argument(
        "--jax-case",
        help="judge the integral controller in JAX on this case instead (a calibrated model of the policy's "
        "case, validate.gridlabd calibrate); GridLAB-D always runs the policy's case",
    )
    parser.add_argument(
        "--controllers",
        type=cli.name_list(CONTROLLERS, "controller"),
        default=CONTROLLERS,
        help=f"the controllers replayed, comma-separated (default {','.join(CONTROLLERS)})",
    )
    # The message links' flags of evaluate.benchmark (a command package of its own, so declared here again).
    parser.add_argument(
        "--message-loss",
        type=cli.probability,
        default=0.0,
        help="a policy whose owners send messages or run a consensus base: probability that a message (a "
        "neighbour's correction) is lost (default 0)",
    )
    parser.add_argument(
        "--message-late",
        type=cli.probability,
        default=0.0,
        help="a policy whose owners send messages or run a consensus base: probability that an owner's message "
        "(correction) is one interval older (1: always; default 0)",
    )


def _fault_fields(family, case_index: int) -> dict:
    """A family's faults as CaseSpec fields, with the case's own fault seed (the family's seed and its index)."""
    fields = {REPLAYED_FAULTS[key]: value for key, value in family.faults}
    if "correction_delay_steps" in fields:
        fields["correction_delay_steps"] = int(fields["correction_delay_steps"])
    return fields | {"fault_seed": int(family.attacks.seed) * 1000 + case_index}


def _families(env, chosen: tuple[str, ...] | None) -> tuple[list, dict[str, str]]:
    """The test families to replay (``--families``, else all), and those left out with why."""
    families, skipped = [], {}
    for family in env.config.test_families:
        if chosen and family.name not in chosen:
            continue
        other = sorted({key for key, _ in family.faults} - set(REPLAYED_FAULTS))
        if other:
            skipped[family.name] = f"faults the replay does not express: {', '.join(other)}"
            continue
        families.append(family)
    return families, skipped


@dataclasses.dataclass(frozen=True)
class IntegralBaseline:
    """The integral controller at ``--baselines``'s gain and alarm, in the case's absolute-action environment."""

    env: Any
    params: Any
    gains: dict  # integral_controller's keyword arguments; the alarm is the environment's arming level


def integral_baseline(case: Case, baselines: Path | None) -> IntegralBaseline:
    """The integral controller of ``baselines`` (``evaluate.tune_baselines``'s file; ``None``: its defaults) in
    ``case``'s absolute-action environment, behind the file's alarm."""
    from jaxmg.env.environment import make
    from jaxmg.runs.baselines import load_gains

    gains = dict(load_gains(baselines)["integral"])
    absolute_env, absolute_params = make(case, action_mode="absolute")
    return IntegralBaseline(absolute_env.with_arming_level(gains.pop("arming_level")), absolute_params, gains)


def _owners(run: pipeline.TrainedRun, integral: IntegralBaseline, out: Path) -> dict[str, pipeline.Owners]:
    """Per controller, the owners' files: the agents' actors and the integral controller's gain and alarm."""
    from validate.cosim.owner_policy import export_integral_owners

    return {
        "fedsac": pipeline.export_policy_owners(run, out / "owners"),
        "integral": pipeline.Owners.of(
            export_integral_owners(integral.env, integral.gains["gain"], out / "owners_integral")
        ),
    }


def _jax_family(
    run: pipeline.TrainedRun, integral: IntegralBaseline, family, count: int, channel
) -> tuple[list[dict], dict]:
    """``count`` cases of ``family``'s own draw: their scenario rows, and per controller the JAX verdicts by the
    family's criterion (the agents' messages over ``channel``)."""
    from jaxmg.env.controllers import integral_controller
    from jaxmg.runs.evaluation import family_inputs, recovered, rollouts

    policy_params, scenarios = family_inputs(run.params, family, count)
    integral_params, _ = family_inputs(integral.params, family, count)
    controllers = {
        "fedsac": (on_message_links(run.env, channel), policy_params, run.policy(channel)),
        "integral": (
            integral.env,
            integral_params,
            integral_controller(integral.env, integral_params, **integral.gains),
        ),
    }
    base_hz = run.case.base.frequency_hz
    verdicts = {
        name: recovered(e, p, rollouts(e, p, scenarios, *controller), scenarios, family.criterion, base_hz)
        for name, (e, p, controller) in controllers.items()
    }
    return pipeline.scenario_rows(scenarios), verdicts


def _jobs(
    run: pipeline.TrainedRun,
    family,
    rows: list[dict],
    owners: dict[str, pipeline.Owners],
    args: argparse.Namespace,
) -> list[Job]:
    """Each case of ``family`` once per controller of ``args``, with the family's faults and the messages' links."""
    steps = run.env.config.episode_steps
    links = {"message_loss": args.message_loss, "message_late": args.message_late}
    jobs = []
    for k, row in enumerate(rows):
        for name in args.controllers:
            fields = {"policy_digest": owners[name].digest, **_fault_fields(family, k), **links}
            spec = pipeline.case_spec(run.case, run.env, row, steps, **fields)
            jobs.append(Job(f"{family.name}_{k:03d}_{name}", spec, owners[name].paths))
    return jobs


def _family_verdicts(
    run: pipeline.TrainedRun, family, results: dict, rows: list[dict], in_jax: dict, controllers: tuple
) -> dict:
    """Per controller, ``family``'s recovery on both engines and whether the verdicts agree, case by case."""
    from jaxmg.env.recovery import frequency_inside_band

    entry: dict = {"criterion": family.criterion, "faults": dict(family.faults)}
    for name in controllers:
        episodes = [results[f"{family.name}_{k:03d}_{name}"] for k in range(len(rows))]
        also = None
        if family.criterion == "voltage_and_frequency":
            frequency = np.stack([e["interval_frequency"] for e in episodes])
            also = frequency_inside_band(frequency, run.case.base.frequency_hz, run.env.config.frequency_band_hz)
        on_gridlabd = pipeline.recovered_on_gridlabd(episodes, rows, run.env, run.params, also)
        jax_recovered = np.asarray(in_jax[name])
        entry[name] = {
            "gridlabd_recovery_rate": float(on_gridlabd.mean()),
            "jax_recovery_rate": float(jax_recovered.mean()),
            "verdicts_agree": float(np.mean(on_gridlabd == jax_recovered)),
            "gridlabd_recovered": on_gridlabd.astype(int).tolist(),
            "jax_recovered": jax_recovered.astype(int).tolist(),
        }
    return entry


def _markdown(table: dict, skipped: dict[str, str], cases_per_family: int, controllers: tuple) -> list[str]:
    """``suite.md``'s lines: one row per family, then the families not replayed."""
    titles = {"fedsac": "FedSAC", "integral": "integral"}
    header = "".join(f" {titles[c]} GridLAB-D | {titles[c]} JAX | agree |" for c in controllers)
    lines = [
        f"GridLAB-D vs JAX, {cases_per_family} cases per family (recovery rate; verdicts agree)",
        "",
        "| family |" + header,
        "|---" * (1 + 3 * len(controllers)) + "|",
    ]
    for name, rows in table.items():
        cells = "".join(
            f" {r['gridlabd_recovery_rate']:.0%} | {r['jax_recovery_rate']:.0%} | {r['verdicts_agree']:.0%} |"
            for r in (rows[c] for c in controllers)
        )
        lines.append(f"| {name} |" + cells)
    return lines + [f"\nnot replayed: {name} ({why})" for name, why in skipped.items()]


def run(args: argparse.Namespace) -> int:
    """Every test family the replay expresses, on GridLAB-D and in JAX, for the trained agents and the integral
    controller: the same cases on both engines; ``suite.json`` and ``suite.md``."""
    from jaxmg.grid.case import load_case
    from jaxmg.outputs import write_json

    if args.message_loss >= 1:
        raise UsageError(f"--message-loss {args.message_loss:g}: must be below 1, as a replay's case spec takes it")
    trained = pipeline.load_run(args.policy)
    if args.jax_case is not None and "fedsac" in args.controllers:
        raise UsageError("--jax-case: judges the integral controller only; pass --controllers integral")
    integral = integral_baseline(trained.case if args.jax_case is None else load_case(args.jax_case), args.baselines)
    unknown = sorted(set(args.families or ()) - {f.name for f in trained.env.config.test_families})
    if unknown:
        raise UsageError(f"--families: no test family {unknown[0]!r} in the case {trained.case.name}")
    channel = message_channel(args)
    if channel is not None and not trained.trainer.messaging and trained.env.config.consensus_base is None:
        raise UsageError(
            f"--message-loss, --message-late: the owners of --policy {args.policy} send no messages and run no "
            "consensus base"
        )
    out = cli.output_folder(args.out, "--out")
    owners = _owners(trained, integral, out)
    families, skipped = _families(trained.env, args.families)
    jobs, rows_of, in_jax = [], {}, {}
    for family in families:
        rows_of[family.name], in_jax[family.name] = _jax_family(
            trained, integral, family, args.cases_per_family, channel
        )
        jobs += _jobs(trained, family, rows_of[family.name], owners, args)
    results, wall = pipeline.schedule(jobs, out / "cases", args, "GridLAB-D suite")
    table = {
        f.name: _family_verdicts(trained, f, results, rows_of[f.name], in_jax[f.name], args.controllers)
        for f in families
    }
    cost = np.stack([results[job.name]["cost_s"] for job in jobs])
    summary = {
        "policy": str(args.policy),
        "checkpoint_iteration": trained.step,
        "integral_gain": integral.gains["gain"],
        "integral_arming_level": integral.env.config.arming_level,
        "jax_case": args.jax_case or trained.case.name,
        "cases_per_family": args.cases_per_family,
        "message_loss": args.message_loss,
        "message_late": args.message_late,
        "families": table,
        "skipped_families": skipped,
        "scenarios": rows_of,
        "cases": len(jobs),
        "case_cost_s_median": dict(zip(pipeline.COST_PARTS, np.median(cost, axis=0).tolist(), strict=True)),
        "case_wall_s_median": float(np.median([float(results[job.name]["wall_s"]) for job in jobs])),
        **pipeline.provenance(args, wall),  # wall_s: of this command; cases read back from an earlier one take none
    }
    write_json(out / "suite.json", summary)
    lines = _markdown(table, skipped, args.cases_per_family, args.controllers)
    outputs.write_text(out / "suite.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"{len(jobs)} GridLAB-D cases in {wall / 60:.1f} min; wrote {out / 'suite.json'}, {out / 'suite.md'}")
    return 0
