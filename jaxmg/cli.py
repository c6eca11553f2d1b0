"""The one error boundary of every command-line entry point, and the argument types they share.

Every ``python -m ...`` command builds its parser with :class:`ArgumentParser` and runs its ``main``
through :func:`run`, so a bad flag, a bad data file, a damaged checkpoint or a failed run ends in one
line on stderr, ``error: <flag, or file/field/value>: <why>``, with exit status 2 for bad input and 1 for
a failed run; never a Python traceback.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from jaxmg.errors import InputError, RunError, UsageError

EXIT_BAD_INPUT = 2
EXIT_RUN_FAILED = 1
EXIT_INTERRUPTED = 130


class ArgumentParser(argparse.ArgumentParser):
    """An argparse parser whose errors raise :class:`UsageError` (one line) instead of printing usage."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise UsageError(message)


def _integer(text: str, minimum: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {value}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    return _integer(text, 1)


def non_negative_int(text: str) -> int:
    """An argparse type: an integer >= 0."""
    return _integer(text, 0)


def finite_float(text: str) -> float:
    """An argparse type: a finite real number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text!r}")
    return value


def output_folder(path: Path, flag: str) -> Path:
    """Create ``path`` (and its parents) for writing, or raise a one-line :class:`UsageError` naming ``flag``."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UsageError(f"{flag} {path}: cannot create the folder ({error.strerror or error})") from None
    if not path.is_dir():
        raise UsageError(f"{flag} {path}: not a folder")
    return path


def output_file(path: Path, flag: str) -> Path:
    """Make sure the folder of the file ``path`` exists, or raise a one-line :class:`UsageError`."""
    output_folder(path.parent, flag)
    if path.is_dir():
        raise UsageError(f"{flag} {path}: is a folder, not a file")
    return path


def run(body: Callable[[], int]) -> int:
    """Call ``body()`` and turn the project's errors into one line on stderr and an exit status.

    Each CLI's ``main(argv)`` is ``cli.run(lambda: work(parse_args(argv)))``, so ``main`` returns the exit
    status a shell would see, in-process as well.
    """
    try:
        return body()
    except InputError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RunError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


__all__ = [
    "ArgumentParser",
    "finite_float",
    "non_negative_int",
    "output_file",
    "output_folder",
    "positive_float",
    "positive_int",
    "run",
]
