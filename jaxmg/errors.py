"""The project's error types: bad input a user can fix, and runs that failed for a reason of their own.

Every command-line entry point turns them into one line on stderr (:func:`jaxmg.cli.run`): ``InputError``
exits with status 2, ``RunError`` with status 1. Their messages name the file, field and value, or the
flag, and say why.
"""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad input (a data file, a flag, a checkpoint, a policy file) that the user can correct."""


class UsageError(InputError):
    """A command-line flag with a value the command cannot use: ``<flag>: <why>``."""


class RunError(RuntimeError):
    """A run that could not finish (e.g. a co-simulation past its time limit); its message says why."""


class DataError(InputError):
    """A network-data file holds a value the model cannot use.

    ``row`` is the 1-based line number in the file (the CSV header is line 1), or ``None`` for
    errors that concern a whole file or a TOML key.
    """

    def __init__(self, file: str | Path, row: int | None, field: str, value: object, reason: str):
        self.file = str(file)
        self.row = row
        self.field = field
        self.value = value
        self.reason = reason
        where = f"{self.file}" + (f", row {row}" if row is not None else "")
        super().__init__(f"{where}, field '{field}', value {value!r}: {reason}")
