"""The evaluation suite: every held-out family of a case, for every controller, in one table.

    python -m evaluate.benchmark [--policy ckpt/ ...] [--external MODULE:FACTORY ...] [--baselines baselines.json]
                                 [--cases N] [--draws test|confirmation] [--out suite/]

The families are the case's ``[test_families.<name>]`` tables (``environment.toml``): each draws its
attacks from a seed of its own, never a training or tuning seed. The controllers are the grid without
control, the local integral controller (its gain from ``--baselines``, the file ``evaluate.tune_baselines``
writes from training draws, else the defaults), the distributed consensus controller (likewise) and
each trained policy given with ``--policy``, and each third-party policy given with ``--external`` (a plain
function of the observations, :mod:`jaxmg.runs.external`). Per family
and controller the suite reports the recovery rate (the paper's rule: inside the band from 10 control steps
after the attack, a coordinated attack's first, to the episode's end, which also judges an attack withdrawn
inside the episode after its withdrawal; a family with ``criterion = "voltage_and_frequency"`` must also bring
every GFM's frequency inside ``[evaluation] frequency_band_hz``), the mean global episode reward, the time
outside the band after the attack, the control steps until the band is re-entered for good, the largest
voltage deviation, the largest frequency deviation and the mean |action| before the attack (corrections
nothing called for). One normalised score per controller is the mean over families of ``(recovery - recovery
without control) / (1 - recovery without control)``: 0 is no control, 1 is perfect (a family that the grid
survives without control does not count, nor one out of every controller's reach, below).

Every controller here acts on the GFMs' Vset alone (the agents' action, the baselines' corrections). A family
that falsifies Pset and is judged by its frequency is out of their reach: a Pset offset moves the frequency
through the P-f droop, which no Vset correction cancels without leaving the voltage band. The report lists
those families (``vset_out_of_reach``) beside their figures.

Benign families (``[benign_families.<name>]``, :mod:`jaxmg.env.events`): episodes without any attack, only
a load step or a GFL output step that the droops absorb inside the band by themselves. Every correction
there is unnecessary (the paper's invalid-action penalty charges it), so per family and controller the
suite reports the unnecessary-action rate (the share of episodes in which the correction ever exceeds
:data:`UNNECESSARY_CORRECTION_PU`), the mean |correction| and the mean global episode reward, in a table
of its own (``benign`` in ``suite.json``, a second table in ``suite.md``).

With ``--draws confirmation`` every family is drawn again from a seed no other draw uses (``evaluate.draws``):
the one independent check of a value that was read off the test draws. Look at it once; a choice made on it
would need yet another draw.

Writes ``suite.json``, ``suite.md`` and ``suite_recovery.png`` (a heat map of the recovery rates).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from evaluate.draws import confirmation_families
from jaxmg import cli, outputs
from jaxmg.env.attacks import TestFamily
from jaxmg.env.controllers import plain_policy
from jaxmg.env.environment import EnvParams, MicrogridEnv, make
from jaxmg.env.events import BenignFamily, load_benign_families
from jaxmg.env.recovery import RECOVERY_STEPS
from jaxmg.errors import UsageError
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, Case, load_case
from jaxmg.runs import checkpoint as ckpt
from jaxmg.runs.baselines import baseline_controllers, load_gains
from jaxmg.runs.evaluation import family_inputs
from jaxmg.runs.external import check_spec, load_external_policy
from jaxmg.runs.suite import (
    UNNECESSARY_CORRECTION_PU,
    benign_table,
    normalised_scores,
    out_of_vset_reach,
    recoverability,
    suite_table,
)
from jaxmg.runs.trained import (
    check_case_of_runs,
    load_trained,
    message_channel,
    on_message_links,
    policy_fn,
)

DRAWS = ("test", "confirmation")  # which draws of the families the suite judges (--draws)

# --- physical recoverability: the clairvoyant oracle on the cases no controller recovered ------------------


def recoverability_line(family: str, row: dict) -> str:
    """The line the suite prints of one family's :func:`jaxmg.runs.suite.recoverability` (``row``)."""
    by_controllers = row["recovered_by_a_controller_rate"]
    if row["oracle"] == "skipped":
        return (
            f"{family}: recoverable: not known, the oracle was skipped (--oracle-steps 0); "
            f"a controller recovered {by_controllers:.1%}"
        )
    if row["oracle"] == "not needed":
        return f"{family}: recoverable 100.0% (a controller recovered every case; no oracle search needed)"
    return (
        f"{family}: recoverable {row['recoverable_rate']:.1%} (oracle recovered {row['oracle_recovered']} "
        f"of the {row['oracle_searched']} cases no controller did)"
    )


def _recoverable_cell(row: dict) -> str:
    by_controllers = f"{row['recovered_by_a_controller_rate']:.1%}"
    if row["oracle"] == "skipped":
        return f"not searched ({by_controllers} by a controller, the oracle skipped)"
    searched = f"{row['oracle_recovered']} of {row['oracle_searched']} searched"
    return f"{row['recoverable_rate']:.1%} ({by_controllers} + {searched})"


def recoverability_markdown(recoverable: dict[str, dict], steps: int) -> str:
    """The recoverability table of ``suite.md``: per family the recoverable share and each controller's recovery
    of the recoverable cases; with the oracle skipped (``steps`` 0), the share some controller recovered and no
    recoverable share."""
    if not recoverable:
        return ""
    controllers = list(next(iter(recoverable.values()))["recovery_of_recoverable"])
    lines = ["", "## Physically recoverable cases and each controller's share of them", ""]
    lines.append("| family | recoverable (by a controller + by the oracle alone) | " + " | ".join(controllers) + " |")
    lines.append("|---" * (len(controllers) + 2) + "|")
    for family, row in recoverable.items():
        rates = row["recovery_of_recoverable"]
        cells = ["-" if rates[c] is None else f"{rates[c]:.1%}" for c in controllers]
        lines.append(f"| {family} | {_recoverable_cell(row)} | " + " | ".join(cells) + " |")
    if steps == 0:
        note = (
            "The clairvoyant oracle was skipped (--oracle-steps 0): whether the cases no controller recovered are "
            "recoverable is not known, so no recoverable share is given for a family that has any, only the share "
            "some controller recovered."
        )
    else:
        note = (
            f"A case is recoverable when some controller recovers it or the clairvoyant oracle does ({steps} "
            "gradient steps through the grid, 2 restarts, on the cases no controller recovered: the best open-loop "
            "corrections of all owners within their authority, knowing the attack in advance; jaxmg.env.oracle). A "
            "case the oracle misses is beyond every controller as far as a local search can tell, not proven so."
        )
    return "\n".join([*lines, "", note]) + "\n"


# --- benign families: the unnecessary-action rate ---------------------------------------------------------


def benign_markdown(table: dict[str, dict[str, dict]]) -> str:
    """The benign families' table of ``suite.md`` (empty when the case has none)."""
    if not table:
        return ""
    controllers = list(next(iter(table.values())).keys())
    lines = ["", "## Benign events (no attack): unnecessary actions", ""]
    lines.append("| family | " + " | ".join(controllers) + " |")
    lines.append("|---" * (len(controllers) + 1) + "|")
    for family, rows in table.items():
        cells = [
            f"{r['unnecessary_action_rate']:.1%} act, {r['mean_abs_correction_pu']:.2e} pu, r {r['mean_reward']:.3f}"
            for r in (rows[name] for name in controllers)
        ]
        lines.append(f"| {family} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Cells: share of episodes in which the correction ever exceeds {UNNECESSARY_CORRECTION_PU:g} pu (a tenth "
        "of the band), mean |correction| over steps and agents, mean global episode reward (every correction is "
        "charged as invalid: no attack ever starts).",
    ]
    return "\n".join(lines) + "\n"


def markdown(
    table: dict[str, dict[str, dict]], scores: dict[str, float | None], header: str, out_of_reach: Sequence[str] = ()
) -> str:
    lines = [f"# Evaluation suite: {header}", ""]
    controllers = list(next(iter(table.values())).keys())
    lines.append("| family | " + " | ".join(controllers) + " |")
    lines.append("|---" * (len(controllers) + 1) + "|")
    for family, rows in table.items():
        cells = []
        for name in controllers:
            row = rows[name]
            steps = row["steps_to_reenter_band"]
            cells.append(
                f"{row['recovery_rate']:.1%} rec, {row['time_outside_band_s']:.2f} s out, "
                f"{'-' if steps is None else f'{steps:.1f}'} steps, r {row['mean_reward']:.2f}"
            )
        lines.append(f"| {family} | " + " | ".join(cells) + " |")
    lines.append("| **normalised score** | " + " | ".join(_score(scores[c]) for c in controllers) + " |")
    lines += [
        "",
        "Cells: recovery rate, mean time outside the band after the attack, mean control steps from the attack "
        "until the band is re-entered for good (over the cases that re-enter), mean global episode reward.",
    ]
    if out_of_reach:
        lines += [
            "",
            f"Out of every Vset-only controller's reach (Pset attacks judged by their frequency; left out of the "
            f"normalised score): {', '.join(out_of_reach)}.",
        ]
    return "\n".join(lines) + "\n"


def _score(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def plot_heatmap(table: dict[str, dict[str, dict]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    families = list(table)
    controllers = list(next(iter(table.values())).keys())
    rates = np.array([[table[f][c]["recovery_rate"] * 100 for c in controllers] for f in families])
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(controllers), 1.2 + 0.5 * len(families)))
    image = ax.imshow(rates, cmap="RdYlGn", vmin=0, vmax=100, aspect="auto")
    for i in range(len(families)):
        for j in range(len(controllers)):
            ax.text(j, i, f"{rates[i, j]:.0f}", ha="center", va="center", fontsize=9)
    ax.set_xticks(range(len(controllers)), controllers, rotation=20, ha="right", fontsize=8)
    ax.set_yticks(range(len(families)), families, fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.colorbar(image, ax=ax, label="recovered test attacks [%]")
    fig.tight_layout()
    outputs.save_figure(fig, path)
    plt.close(fig)


EXTERNAL_PREFIX = "external "  # the name of an --external controller starts with it


def add_controller_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags that name the controllers to compare: ``--policy`` runs, ``--case``, ``--baselines``."""
    parser.add_argument("--policy", type=Path, action="append", default=[], help="a training run (repeatable)")
    parser.add_argument(
        "--case", help=f"the case, when no --policy gives one (default {DEFAULT_ISLANDED_CASE}; with --policy: its own)"
    )
    parser.add_argument("--baselines", type=Path, help="tuned baseline gains (evaluate.tune_baselines's JSON)")
    parser.add_argument(
        "--external",
        metavar="MODULE:FACTORY",
        action="append",
        default=[],
        help="a third-party policy (repeatable): FACTORY(env, params) in MODULE or PATH.py returns a plain "
        "function from the observations (n_agents, size) to the corrections (n_agents,) (jaxmg.runs.external)",
    )
    add_message_link_arguments(parser)


def add_message_link_arguments(parser: cli.ArgumentParser) -> None:
    """``--message-loss`` and ``--message-late``: the faults of the message links of communicating runs (their
    learned messages, and the corrections a consensus base hears from the neighbours)."""
    parser.add_argument(
        "--message-loss",
        type=cli.probability,
        default=0.0,
        help="runs whose owners send messages or run a consensus base: probability that a message (a "
        "neighbour's correction) is lost (default 0)",
    )
    parser.add_argument(
        "--message-late",
        type=cli.probability,
        default=0.0,
        help="runs whose owners send messages or run a consensus base: probability that a sender's messages "
        "(corrections) arrive one interval late (1: always; default 0)",
    )


def check_controller_arguments(args: argparse.Namespace) -> None:
    """Checks the flags of :func:`add_controller_arguments` (writing nothing); the gains go to ``args.gains``."""
    for policy in args.policy:
        ckpt.check_run_folder(policy, "--policy")
    for spec in args.external:
        check_spec(spec, "--external")
    check_case_of_runs(args.case, args.policy)
    args.gains = load_gains(args.baselines)


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    add_controller_arguments(parser)
    parser.add_argument("--cases", type=cli.positive_int, help="cases per family (default: each family's own)")
    parser.add_argument(
        "--families",
        type=cli.name_list(None, "family"),
        help="only these test or benign families, comma-separated (default: all of the case's)",
    )
    parser.add_argument("--out", type=Path, default=Path("suite"), help="report folder (default suite/)")
    parser.add_argument(
        "--draws",
        choices=DRAWS,
        default="test",
        help="test: each family's test draws (default); confirmation: the same families drawn from seeds "
        "nothing else uses (evaluate.draws), the one check of a choice made with the test draws in sight",
    )
    parser.add_argument(
        "--oracle-steps",
        type=cli.non_negative_int,
        default=100,
        help="gradient steps of the clairvoyant oracle on the cases no controller recovered (0: skip; default 100)",
    )
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without writing anything."""
    args = build_parser().parse_args(argv)
    check_controller_arguments(args)
    cli.check_output_folder(args.out, "--out")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: benchmark(parse_args(argv)))


def load_controllers(args: argparse.Namespace) -> tuple[Case, MicrogridEnv, EnvParams, dict]:
    """The case, its absolute-action environment and the controllers named by :func:`add_controller_arguments`:
    the baselines, then every ``--policy`` run (all trained on one case), as ``name: (env, params, (policy,
    carry))``."""
    trained = [(policy, *load_trained(policy)) for policy in args.policy]
    if trained:
        case = trained[0][1]
        if any(run[1].folder.resolve() != case.folder.resolve() for run in trained):
            raise UsageError("--policy: the runs were trained on different cases; a comparison needs one case")
    else:
        case = load_case(args.case or DEFAULT_ISLANDED_CASE)
    # The baselines send absolute corrections: they run in the case's own environment; a trained policy runs
    # in the environment it was trained in (its action mode).
    env, params = make(case, action_mode="absolute")
    controllers = baseline_controllers(case, env, params, args.gains)
    channel = message_channel(args)
    for policy, _, policy_env, policy_params, trainer, state, _ in trained:
        talks = "+messages" if trainer.messaging else "+vertical" if trainer.vertical else ""
        name = f"{policy.name} ({trainer.config.learners}+{trainer.config.aggregator}{talks})"
        policy_env = on_message_links(policy_env, channel)  # a consensus base's corrections travel as messages do
        controllers[name] = (policy_env, policy_params, policy_fn(trainer, state, channel))
    for spec in args.external:
        where, name = check_spec(spec, "--external")
        act = load_external_policy(spec, env, params)
        label = Path(where).stem if where.endswith(".py") else where.rsplit(".", 1)[-1]
        controllers[f"{EXTERNAL_PREFIX}{label}:{name}"] = (env, params, plain_policy(act))
    return case, env, params, controllers


def chosen_families(
    case: Case, env: MicrogridEnv, names: Sequence[str] | None
) -> tuple[tuple[TestFamily, ...], tuple[BenignFamily, ...]]:
    """The case's test and benign families, or those named by ``--families`` (an unknown name is refused in one
    line listing the case's families)."""
    families, benign = env.config.test_families, load_benign_families(case)
    if not families:
        raise UsageError(f"--case {case.name}: its environment.toml has no [test_families.<name>] tables")
    if names is None:
        return families, benign
    known = [f.name for f in families] + [f.name for f in benign]
    unknown = [name for name in names if name not in known]
    if unknown:
        listed = ", ".join(known)
        raise UsageError(f"--families {','.join(unknown)}: not a family of case {case.name} (it has {listed})")
    families = tuple(f for f in families if f.name in names)
    if not families:
        raise UsageError(f"--families {','.join(names)}: names no test family (only benign ones)")
    return families, tuple(f for f in benign if f.name in names)


def run_families(case: Case, controllers: dict, families: Sequence[TestFamily], cases: int | None) -> dict:
    """``{family: {controller: figures}}`` (:func:`jaxmg.runs.suite.suite_table`), each controller in its own
    environment on the same draws (each family's own seed). A long compile is not silence: one line up front,
    then one line per controller and family done, flushed."""
    print(
        f"compiling and running the suite: {len(families)} families x {len(controllers)} controllers "
        "(the first family of each controller compiles its programs)",
        flush=True,
    )
    table: dict[str, dict[str, dict]] = {family.name: {} for family in families}
    done, total = 0, len(families) * len(controllers)
    for name, (controller_env, controller_params, controller) in controllers.items():
        for family in families:
            started = time.perf_counter()
            rows = suite_table(controller_env, controller_params, case, {name: controller}, cases, families=[family])
            table[family.name].update(rows[family.name])
            done += 1
            print(
                f"[{done}/{total}] {name} on {family.name}: recovered {rows[family.name][name]['recovery_rate']:.1%}"
                f" ({time.perf_counter() - started:.0f} s)",
                flush=True,
            )
    for family, rows in table.items():
        best = max(rows.items(), key=lambda item: item[1]["recovery_rate"])
        print(f"{family}: best {best[0]} {best[1]['recovery_rate']:.1%}", flush=True)
    return table


def recoverability_table(env, params, case: Case, families, table: dict, args: argparse.Namespace) -> dict:
    """Per family, :func:`jaxmg.runs.suite.recoverability` of the cases in ``table``, one line printed each."""
    if args.oracle_steps > 0:
        print(f"searching with the oracle the cases no controller recovered ({len(families)} families)", flush=True)
    recoverable = {}
    for family in families:
        _, scenarios = family_inputs(params, family, args.cases)
        recoverable[family.name] = recoverability(
            env, params, family, scenarios, table[family.name], case.base.frequency_hz, args.oracle_steps
        )
        print(recoverability_line(family.name, recoverable[family.name]), flush=True)
    return recoverable


def benchmark(args: argparse.Namespace) -> int:
    case, env, params, controllers = load_controllers(args)
    families, benign_families = chosen_families(case, env, args.families)
    if args.draws == "confirmation":
        families, benign_families = confirmation_families(case, env, families, benign_families)
    out = cli.output_folder(args.out, "--out")
    table = run_families(case, controllers, families, args.cases)
    out_of_reach = [f.name for f in families if out_of_vset_reach(f)]
    scores = normalised_scores(table, skip=out_of_reach)
    recoverable = recoverability_table(env, params, case, families, table, args)
    if benign_families:
        print(f"running the benign families: {len(benign_families)} x {len(controllers)} controllers", flush=True)
    benign = benign_table(controllers, benign_families, args.cases)
    header = f"case {case.name}, recovery rule: inside +-{float(params.band):.0%} from {RECOVERY_STEPS} steps after"
    if env.config.frequency_band_hz is not None:
        header += f" (and +-{env.config.frequency_band_hz:g} Hz where a family's criterion says so)"
    header += f"; {args.draws} draws"
    report = {
        "case": case.name,
        "draws": args.draws,
        "families": {
            f.name: {
                "seed": f.attacks.seed,
                "cases": args.cases or f.cases,
                "faults": dict(f.faults),
                "shape": f.attacks.shape,
                "attacked_gfms": f.attacks.attacked_gfms,
                "criterion": f.criterion,
            }
            for f in families
        },
        "frequency_band_hz": env.config.frequency_band_hz,
        "vset_out_of_reach": out_of_reach,
        "table": table,
        "normalised_score": scores,
        "recoverable": recoverable,
        "oracle_steps": args.oracle_steps,
        "oracle": "skipped" if args.oracle_steps == 0 else "searched",
        "benign": {
            "threshold_pu": UNNECESSARY_CORRECTION_PU,
            "families": {f.name: {"seed": f.events.seed, "cases": args.cases or f.cases} for f in benign_families},
            "table": benign,
        },
        "git_revision": ckpt.git_revision(),
    }
    outputs.write_json(out / "suite.json", report)
    text = markdown(table, scores, header, out_of_reach) + recoverability_markdown(recoverable, args.oracle_steps)
    text += benign_markdown(benign)
    outputs.write_text(out / "suite.md", text)
    plot_heatmap(table, out / "suite_recovery.png", f"{case.name}: recovery per family and controller")
    print(text)
    print(f"wrote {out / 'suite.json'}, {out / 'suite.md'}, {out / 'suite_recovery.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
