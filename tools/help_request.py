"""Help requests against the consensus rule: secondary voltage control in which only an owner at its limit asks
its neighbours for help, beside the integral and the consensus controllers, always armed and behind the alarm.

    python tools/help_request.py [--draws validation|test] [--error-gain 0.8] [--help-gains 0.4,0.8]
                                 [--coupling 0.3] [--alarm 0.006] [--cases 100] [--case CASE]

The rules (:func:`jaxmg.env.controllers.integral_controller`, :func:`~jaxmg.env.controllers.consensus_controller`
at ``--coupling``, :func:`~jaxmg.env.controllers.help_request_controller` at each of ``--help-gains``), all at
``--error-gain``, each always armed and behind an alarm at ``--alarm`` pu. ``--draws validation`` (the default):
the suite's families drawn from their validation seeds, benign families included, and the validation score
(:func:`evaluate.selection.validation_table`), where a gain is chosen. ``--draws test``: the suite's test cases of
every attack family (:func:`jaxmg.runs.suite.suite_table`), where a chosen gain is measured. It prints one table,
recovery per family (benign: the share of events acted on needlessly).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from jaxmg import cli
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--draws", choices=("validation", "test"), default="validation", help="validation draws or test cases"
    )
    parser.add_argument("--error-gain", type=cli.positive_float, default=0.8, help="every rule's K (default 0.8)")
    parser.add_argument(
        "--help-gains",
        type=cli.number_list(positive=True),
        default=(0.4, 0.8),
        help="help gains of the help-request rule, comma-separated (default 0.4,0.8)",
    )
    parser.add_argument("--coupling", type=cli.positive_float, default=0.3, help="the consensus rule's C (default 0.3)")
    parser.add_argument("--alarm", type=cli.positive_float, default=0.006, help="the alarm's level, pu (default 0.006)")
    parser.add_argument(
        "--cases",
        type=cli.positive_int,
        default=None,
        help="cases per family (default: 100 validation draws, or every test case)",
    )
    parser.add_argument("--case", default=DEFAULT_ISLANDED_CASE, help=f"the case (default {DEFAULT_ISLANDED_CASE})")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def rules(args: argparse.Namespace, case, env, params) -> dict[str, tuple]:
    """``name: (env, params, (policy, carry))`` for every rule, always armed and behind the alarm."""
    from jaxmg.env.controllers import (
        consensus_controller,
        help_request_controller,
        integral_controller,
        microgrid_adjacency,
    )

    if args.alarm >= env.config.band:
        raise cli.UsageError(f"--alarm {args.alarm:g}: must be below the band {env.config.band:g}")
    adjacency, k = microgrid_adjacency(case, env), args.error_gain
    controllers = {}
    for label, level in (("armed", 0.0), (f"alarm {args.alarm:.2%}", args.alarm)):
        armed = env.with_arming_level(level)
        controllers[f"integral, {label}"] = (armed, params, integral_controller(armed, params, gain=k))
        consensus = consensus_controller(armed, params, adjacency, error_gain=k, consensus_gain=args.coupling)
        controllers[f"consensus c {args.coupling:g}, {label}"] = (armed, params, consensus)
        for h in args.help_gains:
            helped = help_request_controller(armed, params, adjacency, error_gain=k, help_gain=h)
            controllers[f"help h {h:g}, {label}"] = (armed, params, helped)
    return controllers


def measure(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from evaluate.selection import table_markdown, validation_scores, validation_table
    from jaxmg.env.environment import make
    from jaxmg.grid.case import load_case
    from jaxmg.runs.suite import suite_table

    case = load_case(args.case)
    env, params = make(case, action_mode="absolute")
    controllers = rules(args, case, env, params)
    if args.draws == "validation":
        table = validation_table(case, controllers, args.cases or 100, draws="suite")
    else:
        table = {}
        for name, (armed, armed_params, controller) in tqdm(controllers.items(), desc="test families", unit="rule"):
            for family, rows in suite_table(armed, armed_params, case, {name: controller}, args.cases).items():
                table.setdefault(family, {}).update(rows)  # one environment per rule: its own alarm level
    print(f"{args.draws} draws, every rule at K {args.error_gain:g}")
    scores = validation_scores(table) if args.draws == "validation" else None
    print(table_markdown(table, list(controllers), scores))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: measure(parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
