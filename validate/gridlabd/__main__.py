"""Replay trained policies on GridLAB-D over HELICS, and measure how closely the JAX model follows GridLAB-D.

    python -m validate.gridlabd replay --policy RUN [--cases 4] [--seed S] [--workers 2 | --scheduler ADDR] [--out DIR]
    python -m validate.gridlabd suite --policy RUN [--cases-per-family 5] [--families a,b] [--baselines FILE] ...
    python -m validate.gridlabd attacks --policy RUN --attacks attack/worst_test_magnitude_RUN.json [--cases 4] ...
    python -m validate.gridlabd fidelity [--case CASE] [--workers 2 | --scheduler ADDR] [--out DIR]
    python -m validate.gridlabd calibrate [--case CASE] [--excitations 8] [--steps 12] ... [--out DIR]

Each subcommand runs its cases on GridLAB-D (1 ms steps, one core per case, minutes per case) as tasks of Dask
distributed, on a local cluster of ``--workers`` processes or on the cluster of the scheduler at
``--scheduler``, and the same cases in JAX, and writes its report in ``--out``; an interrupted report resumes
from the cases already in its ``cases/`` (:mod:`validate.gridlabd.pipeline`). ``SUBCOMMAND --help`` says what
each one replays and writes.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from jaxmg import cli
from jaxmg.errors import UsageError
from jaxmg.processes import Terminated, interrupt_on_termination
from validate.gridlabd import attacks, calibrate, fidelity, replay, suite

# Subcommand name -> its module (``HELP``, ``REPORT_FOLDER``, ``add_arguments``, ``run``) and the shared flags it
# takes besides the scheduling ones: ``policy`` (it replays a trained run, and its report folder defaults under
# the run's), ``cases`` (how many cases it replays).
SUBCOMMANDS = {
    "replay": (replay, ("policy", "cases")),
    "suite": (suite, ("policy",)),
    "attacks": (attacks, ("policy", "cases")),
    "fidelity": (fidelity, ()),
    "calibrate": (calibrate, ()),
}
DEFAULT_WORKERS = 2


def _scheduling_flags() -> cli.ArgumentParser:
    """The flags every subcommand shares: where its cases run and where its report goes."""
    parent = cli.ArgumentParser(add_help=False)
    parent.add_argument(
        "--workers",
        type=cli.positive_int,
        help=f"GridLAB-D cases run at once on this machine (a Dask local cluster, one core each; default "
        f"{DEFAULT_WORKERS})",
    )
    parent.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run the cases on the Dask cluster of the scheduler at ADDRESS (e.g. tcp://10.0.0.5:8786) instead; "
        "its workers start from a checkout of this project, one thread each, and see the report folder "
        "(validate.cosim.scheduling)",
    )
    parent.add_argument("--out", type=Path, help="report folder (default: the subcommand's, in its description)")
    return parent


def _run_flags() -> cli.ArgumentParser:
    """The flag of the subcommands that replay a trained run."""
    parent = cli.ArgumentParser(add_help=False)
    parent.add_argument("--policy", type=Path, required=True, help="a training output folder (with checkpoints/)")
    return parent


def _cases_flag() -> cli.ArgumentParser:
    """The flag of the subcommands that replay a number of cases (test attacks, or worst attacks)."""
    parent = cli.ArgumentParser(add_help=False)
    parent.add_argument(
        "--cases", type=cli.positive_int, default=4, help="cases to replay (default 4; the description says which)"
    )
    return parent


def build_parser() -> cli.ArgumentParser:
    """The command line: one subparser per :data:`SUBCOMMANDS` entry over the shared flags."""
    top = cli.ArgumentParser(prog="python -m validate.gridlabd", description=__doc__)
    commands = top.add_subparsers(dest="command", required=True, metavar="{" + ",".join(SUBCOMMANDS) + "}")
    shared = {"policy": _run_flags(), "cases": _cases_flag()}
    scheduling = _scheduling_flags()
    for name, (module, flags) in SUBCOMMANDS.items():
        parents = [*(shared[flag] for flag in flags), scheduling]
        sub = commands.add_parser(
            name, parents=parents, description=module.__doc__, help=module.HELP, allow_abbrev=False
        )
        module.add_arguments(sub)
    return top


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked together without writing anything; ``--workers`` and ``--out`` get their defaults."""
    args = build_parser().parse_args(argv)
    if args.scheduler is not None and args.workers is not None:
        raise UsageError("--workers: a --scheduler's cluster has its own workers; give one of the two")
    args.workers = args.workers or DEFAULT_WORKERS
    module, flags = SUBCOMMANDS[args.command]
    replays_a_run = "policy" in flags
    if replays_a_run:
        from jaxmg.runs.checkpoint import check_run_folder

        check_run_folder(args.policy, "--policy")
    if args.out is None:
        args.out = args.policy / module.REPORT_FOLDER if replays_a_run else Path(module.REPORT_FOLDER)
    cli.check_output_folder(args.out, "--out")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: work(parse_args(argv)))


def work(args: argparse.Namespace) -> int:
    """The subcommand's report; SIGINT, SIGHUP and SIGTERM stop every running case and end with 128 + signum."""
    interrupt_on_termination()
    try:
        return SUBCOMMANDS[args.command][0].run(args)
    except KeyboardInterrupt as interrupt:
        signum = interrupt.signum if isinstance(interrupt, Terminated) else signal.SIGINT
        print(
            f"error: interrupted ({signal.Signals(signum).name}); the running cases' processes were stopped",
            file=sys.stderr,
        )
        return 128 + signum


if __name__ == "__main__":  # Dask's spawned workers import this module again
    sys.exit(main())
