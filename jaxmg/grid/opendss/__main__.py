"""Import an OpenDSS feeder (its entry ``.dss`` file) into a jaxmg feeder folder.

    python -m jaxmg.grid.opendss PATH/Master.dss --out network_data/<name> [--kva 1000] [--overwrite]

The folder holds the feeder's tables and its standard case (``case.toml``); ``python -m validate.opendss
imported --case <folder>`` compares its power flow with OpenDSS's. See :mod:`jaxmg.grid.opendss`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from jaxmg import cli
from jaxmg.errors import UsageError
from jaxmg.grid.opendss import import_feeder


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(prog="python -m jaxmg.grid.opendss", description=__doc__)
    parser.add_argument("source", type=Path, help="the OpenDSS entry file (its redirects resolve from its folder)")
    parser.add_argument("--out", type=Path, required=True, help="the feeder folder to write (its name names the case)")
    parser.add_argument("--kva", type=cli.positive_float, default=1000.0, help="three-phase power base of the case")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing folder at --out")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The flags, checked without writing anything."""
    args = build_parser().parse_args(argv)
    if args.out.exists() and not args.overwrite:
        raise UsageError(f"--out {args.out}: exists (pass --overwrite to replace it)")
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {args.out}: not a folder")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: _main(parse_args(argv)))


def _main(args: argparse.Namespace) -> int:
    summary = import_feeder(args.source, args.out, kva=args.kva, overwrite=args.overwrite)
    for message in summary.warnings:
        print(f"warning: {message}", file=sys.stderr)
    print(
        f"{summary.folder}: {summary.n_nodes} nodes, {summary.n_elements} elements, {summary.n_loads} loads "
        f"(OpenDSS converged in {summary.opendss_iterations} iterations)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
