"""The one error boundary of every command-line entry point, and the argument types they share.

Every ``python -m ...`` command builds its parser with :class:`ArgumentParser` and runs its ``main``
through :func:`run`, so a bad flag, a bad data file, a damaged checkpoint or a failed run ends in one
line on stderr, ``error: <flag, or file/field/value>: <why>``, with exit status 2 for bad input and 1 for
a failed run; never a Python traceback.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

from jaxmg import outputs
from jaxmg.errors import InputError, RunError, UsageError

EXIT_BAD_INPUT = 2
EXIT_RUN_FAILED = 1
EXIT_INTERRUPTED = 130


def help_summary(docstring: str | None) -> str | None:
    """What ``--help`` shows of a command's module docstring: its first paragraph, and the indented usage lines
    right after it if there are any. The rest of the docstring is the module's documentation (pydoc, the API
    reference), not the command line's help."""
    if not docstring:
        return docstring
    paragraphs = [p for p in docstring.strip("\n").split("\n\n") if p.strip()]
    kept = paragraphs[:1]
    if len(paragraphs) > 1 and paragraphs[1].startswith("    "):
        kept.append(paragraphs[1])
    return "\n\n".join(kept)


class ArgumentParser(argparse.ArgumentParser):
    """An argparse parser whose errors raise :class:`UsageError` (one line) instead of printing usage, and whose
    description is the summary of the docstring it is given (:func:`help_summary`)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        kwargs["description"] = help_summary(kwargs.get("description"))
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise UsageError(message)

    def parse_known_args(self, args=None, namespace=None):
        namespace, extras = super().parse_known_args(args, namespace)
        # Python 3.11's argparse turns a '--' given as a one-value argument's value into an empty list (and
        # appends that list for an action="append" argument).
        for action in self._actions:
            value = getattr(namespace, action.dest, None)
            appended = isinstance(action, argparse._AppendAction) and isinstance(value, list) and [] in value
            if action.nargs is None and ((action.default != [] and value == []) or appended):
                if action.option_strings:
                    self.error(f"argument {'/'.join(action.option_strings)}: expected one argument")
                self.error(f"the following arguments are required: {action.dest}")
        return namespace, extras


def integer(text: str) -> int:
    """An argparse type: an integer."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def _integer(text: str, minimum: int) -> int:
    value = integer(text)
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


def non_negative_float(text: str) -> float:
    """An argparse type: a finite number >= 0."""
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {text!r}")
    return value


def probability(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    value = finite_float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text!r}")
    return value


def name_list(choices: tuple[str, ...] | None, noun: str = "name") -> Callable[[str], tuple[str, ...]]:
    """An argparse type: comma-separated, distinct, non-empty names out of ``choices`` (any names if None, for
    names only known once the case is read; ``noun`` names one in errors)."""

    def parse(text: str) -> tuple[str, ...]:
        chosen = tuple(name.strip() for name in text.split(","))
        for name in chosen:
            if not name:
                raise argparse.ArgumentTypeError(f"an empty {noun} in {text!r}")
            if choices is not None and name not in choices:
                raise argparse.ArgumentTypeError(f"{name!r} is not one of {', '.join(choices)}")
        if len(set(chosen)) != len(chosen):
            article = "an" if noun[:1] in "aeiou" else "a"
            raise argparse.ArgumentTypeError(f"{article} {noun} is named twice in {text!r}")
        return chosen

    return parse


def number_list(*, positive: bool = False, infinite: bool = False) -> Callable[[str], tuple[float, ...]]:
    """An argparse type: comma-separated numbers, at least one, each non-negative (positive if ``positive``)
    and finite (``inf`` allowed if ``infinite``), e.g. ``0.02,0.1,inf``."""
    kind = ("positive" if positive else "non-negative") + ("" if infinite else " and finite")

    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(part) for part in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got {text!r}") from None
        if not all(v >= 0 and not (positive and v == 0) and (infinite or math.isfinite(v)) for v in values):
            raise argparse.ArgumentTypeError(f"must be {kind}, got {text!r}")  # NaN fails v >= 0
        return values

    return parse


def output_folder(path: Path, flag: str) -> Path:
    """Create ``path`` (and its parents) for writing and claim it for this command (:func:`jaxmg.outputs.claim`:
    one owner per folder until the command ends), or raise a one-line :class:`UsageError` naming ``flag``."""
    return outputs.claim(_make_folder(path, flag), flag)


def _make_folder(path: Path, flag: str) -> Path:
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (OSError, ValueError) as error:  # ValueError: an embedded NUL
        why = getattr(error, "strerror", None) or error
        raise UsageError(f"{flag} {path}: cannot create the folder ({why})") from None
    if not path.is_dir():
        raise UsageError(f"{flag} {path}: not a folder")
    return path


def output_file(path: Path, flag: str) -> Path:
    """Make sure the folder of the file ``path`` exists, or raise a one-line :class:`UsageError`."""
    _make_folder(path.parent, flag)
    if _exists(path, flag) and path.is_dir():
        raise UsageError(f"{flag} {path}: is a folder, not a file")
    return path


def writable_output_file(path: Path, flag: str) -> Path:
    """Make sure the file ``path`` can be written, or raise a one-line :class:`UsageError` naming ``flag``.

    Its folder is created if need be (:func:`output_file`), then a file is created and removed beside it
    under the temporary name that :mod:`jaxmg.outputs` writes it through (:func:`jaxmg.outputs.temporary_name`;
    the final rename needs no more than that). A command calls this before its work, so that a target it
    could never write (``/proc/x.png``, a read-only file system) ends it at once instead of after the work.
    """
    output_file(path, flag)
    _probe(path, flag)
    return path


def _probe(path: Path, flag: str) -> None:
    """Create and remove the temporary that :mod:`jaxmg.outputs` writes ``path`` through, in its existing
    folder: what a permission check cannot foresee (a file system that takes no new files) fails here."""
    probe = outputs.temporary_name(path)
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644))
        probe.unlink()
    except (OSError, ValueError) as error:  # ValueError: an embedded NUL
        why = outputs.describe_os_error(error) if isinstance(error, OSError) else error
        raise UsageError(f"{flag} {path}: cannot write a file in {path.parent} ({why})") from None


def _exists(path: Path, flag: str) -> bool:
    try:
        return path.exists()
    except (OSError, ValueError) as error:  # a name too long, an embedded NUL
        raise UsageError(f"{flag} {path}: not a usable path ({error})") from None


def check_output_folder(path: Path, flag: str) -> Path:
    """Check, without creating anything, that :func:`output_folder` could make ``path``: it is a folder, or
    its nearest existing parent is a writable folder. Else raise a one-line :class:`UsageError`.

    ``parse_args`` calls this (it writes nothing); the command's work calls :func:`output_folder`, which
    still reports what a read-only check cannot foresee (``/proc/x``).
    """
    if _exists(path, flag):
        if not path.is_dir():
            raise UsageError(f"{flag} {path}: not a folder")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UsageError(f"{flag} {path}: cannot write in the folder (permission denied)")
        return path
    parent = path.parent
    while not _exists(parent, flag) and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{flag} {path}: cannot create the folder ({parent} is not a folder)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: cannot create the folder (permission denied in {parent})")
    return path


def check_output_file(path: Path, flag: str) -> Path:
    """The counterpart of :func:`writable_output_file` that leaves nothing behind (see
    :func:`check_output_folder`): where the file's folder exists, the probe file is created and removed at
    once; a folder still to be made is checked as :func:`check_output_folder` checks it."""
    if _exists(path, flag) and path.is_dir():
        raise UsageError(f"{flag} {path}: is a folder, not a file")
    check_output_folder(path.parent, flag)
    if path.parent.is_dir():
        _probe(path, flag)
    return path


DISTRIBUTION = "jaxmg-microgrids"  # the name pip installs the project by (pyproject.toml)


def missing_modules(modules: Sequence[str]) -> list[str]:
    """Those of the top-level ``modules`` that cannot be imported here (found without importing them)."""
    return [name for name in modules if importlib.util.find_spec(name) is None]


def extra_hint(extra: str) -> str:
    """How to install the optional dependencies ``extra`` of pyproject.toml."""
    return f"pip install '{DISTRIBUTION}[{extra}]'"


def require_extra(command: str, extra: str, modules: Sequence[str]) -> None:
    """Raise a one-line :class:`UsageError` if any of ``modules`` (the optional dependencies ``extra``) is not
    installed, naming ``command``, what is missing and how to install it. A command calls this before any work,
    so a missing dependency is said at once, not after minutes of work that needed none of it."""
    missing = missing_modules(modules)
    if missing:
        raise UsageError(f"{command}: needs {', '.join(missing)} (the optional extra {extra!r}): {extra_hint(extra)}")


def one_line(text: str) -> str:
    """``text`` with its line breaks and other unprintable characters escaped, as ``repr`` writes them."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def run(body: Callable[[], int]) -> int:
    """Call ``body()`` and turn the project's errors into one line on stderr and an exit status.

    Each CLI's ``main(argv)`` is ``cli.run(lambda: work(parse_args(argv)))``, so ``main`` returns the exit
    status a shell would see, in-process as well. An ``OSError`` that no command turned into an
    :class:`jaxmg.outputs.OutputError` of its own still ends in one line naming its path; the output folders
    the command claimed are released when it ends.
    """
    claimed = outputs.held()
    try:
        return body()
    except InputError as error:  # one line, whatever the input held (argparse repeats unknown tokens raw)
        print(f"error: {one_line(str(error))}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RunError as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except OSError as error:
        where = f"{error.filename}: " if error.filename else ""
        print(f"error: {where}{outputs.describe_os_error(error)}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        for folder in outputs.held() - claimed:
            outputs.release(folder)


__all__ = [
    "ArgumentParser",
    "check_output_file",
    "check_output_folder",
    "extra_hint",
    "finite_float",
    "help_summary",
    "integer",
    "missing_modules",
    "non_negative_int",
    "one_line",
    "output_file",
    "output_folder",
    "positive_float",
    "positive_int",
    "probability",
    "require_extra",
    "run",
    "writable_output_file",
]
