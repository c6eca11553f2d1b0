"""Errors raised on bad input data: each names the file, row, field and offending value."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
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
