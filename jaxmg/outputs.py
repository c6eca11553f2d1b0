"""Writing a command's outputs so that nothing is lost: one owner per output folder, and files that appear
whole or not at all.

**One owner per folder.** :func:`claim` takes an exclusive lock on ``FOLDER/.jaxmg.lock`` (``fcntl.flock``,
not inherited by child processes) and writes the owner into it: PID, host, command and start time. A second
command that claims the same folder while the first runs is refused in one line naming the holder. The
kernel drops the lock when its process dies, however it dies, so a lock file that still names an owner but
is not locked is the stale lock of a process that was killed: it is reported and taken over. :func:`release`
empties the file and unlocks it; the file itself stays (deleting it would let a third process lock a new file
while a second still waits on the old one). :func:`jaxmg.cli.run` releases every folder its command claimed.

**Whole files.** :func:`atomic` gives a temporary name beside the target, in the same folder so that the
final rename is atomic, and renames it onto the target only once it is written and flushed to disk; a
failure or a kill leaves the previous file (if any) untouched. A failure removes its temporary; the
temporaries of a writer that was killed are removed by the next :func:`claim` of their folder. A
write that fails for a reason of the system's (a full disk, a read-only file system) is an
:class:`OutputError`: one line naming the path and what is left as it was.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import json
import os
import socket
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from jaxmg.errors import RunError, UsageError

LOCK_NAME = ".jaxmg.lock"
TEMPORARY_SUFFIX = ".tmp"

_held: dict[Path, int] = {}  # resolved folder -> the file descriptor holding its lock


class OutputError(RunError):
    """An output that could not be written (a full disk, a read-only file system): the path and why."""


def describe_os_error(error: OSError) -> str:
    """A short reason for ``error``: ``the disk is full`` for ENOSPC/EDQUOT, else its strerror."""
    if error.errno in (errno.ENOSPC, errno.EDQUOT):
        return "the disk is full"
    return error.strerror or str(error)


# --- one owner per folder ---------------------------------------------------------------------------------


def _holder_text(fd: int) -> str:
    os.lseek(fd, 0, os.SEEK_SET)
    return os.read(fd, 4096).decode("utf-8", "replace").strip()


def _describe_holder(text: str) -> str:
    try:
        holder = json.loads(text)
        return f"PID {holder['pid']} on host {holder['host']} (started {holder['started']}: {holder['command']})"
    except (ValueError, KeyError, TypeError):
        return f"an unreadable lock ({text[:60]!r})"


def claim(folder: Path, flag: str) -> Path:
    """Make this process the one owner of the existing folder ``folder`` until :func:`release` or its exit.

    Claiming a folder this process already holds is a no-op. A folder held by another live process is a
    one-line :class:`UsageError` naming ``flag`` and the holder; a stale lock (its process is gone) is noted
    on stderr and taken over.

    Args:
        folder: the output folder (it must exist).
        flag: the command-line flag that named it, for messages.

    Returns:
        ``folder``.
    """
    key = folder.resolve()
    if key in _held:
        return folder
    try:
        fd = os.open(key / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as error:
        raise UsageError(f"{flag} {folder}: cannot lock the folder ({describe_os_error(error)})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder_text(fd)
        os.close(fd)
        raise UsageError(
            f"{flag} {folder}: in use by {_describe_holder(holder)}; wait for it to end or choose another {flag}"
        ) from None
    previous = _holder_text(fd)
    if previous:
        print(
            f"note: {flag} {folder}: a stale lock of {_describe_holder(previous)}, which is no longer running: "
            "taking the folder over",
            file=sys.stderr,
        )
    owner = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:200],
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(owner) + "\n").encode(), 0)
    except OSError:
        pass  # a full disk: the lock holds all the same, only the holder's name is missing
    _held[key] = fd
    _remove_stale_temporaries(key)
    return folder


def _remove_stale_temporaries(folder: Path) -> None:
    """Remove the temporaries of :func:`atomic` that a killed writer left in ``folder`` (the folder is now this
    process's: no other writer can be using them)."""
    for path in folder.rglob(f".*{TEMPORARY_SUFFIX}"):
        parts = path.name[1:].rsplit(".", 2)  # NAME, PID, "tmp"
        if len(parts) == 3 and parts[1].isdigit() and int(parts[1]) != os.getpid():
            with contextlib.suppress(OSError):
                path.unlink()


def held() -> frozenset[Path]:
    """The folders this process holds, resolved."""
    return frozenset(_held)


def release(folder: Path) -> None:
    """Give up this process's claim on ``folder`` (nothing if it holds none)."""
    fd = _held.pop(folder.resolve(), None)
    if fd is None:
        return
    with contextlib.suppress(OSError):
        os.ftruncate(fd, 0)
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


# --- whole files ------------------------------------------------------------------------------------------


def temporary_name(path: Path) -> Path:
    """The hidden temporary beside ``path`` that :func:`atomic` writes first (unique to this process)."""
    return path.with_name(f".{path.name}.{os.getpid()}{TEMPORARY_SUFFIX}")


@contextlib.contextmanager
def atomic(path: Path) -> Iterator[Path]:
    """A temporary path to write ``path``'s content to; on leaving, it is flushed and renamed onto ``path``.

    An exception inside (or a failing write) removes the temporary and leaves ``path`` as it was; an
    ``OSError`` becomes a one-line :class:`OutputError` naming ``path``.
    """
    temporary = temporary_name(path)
    try:
        yield temporary
        fd = os.open(temporary, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(temporary, path)
    except OSError as error:
        with contextlib.suppress(OSError):
            temporary.unlink(missing_ok=True)
        kept = "its previous version is intact" if path.exists() else "nothing of it was written"
        raise OutputError(f"cannot write {path} ({describe_os_error(error)}); {kept}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            temporary.unlink(missing_ok=True)
        raise


def write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` whole or not at all (:func:`atomic`)."""
    with atomic(path) as temporary:
        temporary.write_text(text)


def write_json(path: Path, data: Any) -> None:
    """Write ``data`` as indented, key-sorted JSON to ``path``, whole or not at all (:func:`atomic`)."""
    write_text(path, json.dumps(data, indent=2, sort_keys=True))


def write_npz(path: Path, **arrays: Any) -> None:
    """Write ``arrays`` as an uncompressed NumPy ``.npz`` archive to ``path``, whole or not at all."""
    import numpy as np

    with atomic(path) as temporary, temporary.open("wb") as handle:
        np.savez(handle, **arrays)  # a file object: savez would add .npz to a name


def save_figure(fig: Any, path: Path, dpi: int = 120) -> None:
    """Save the matplotlib figure ``fig`` to ``path`` (format from its suffix), whole or not at all."""
    with atomic(path) as temporary:
        fig.savefig(temporary, dpi=dpi, format=path.suffix.lstrip(".") or None)


__all__ = [
    "LOCK_NAME",
    "OutputError",
    "atomic",
    "claim",
    "describe_os_error",
    "held",
    "release",
    "save_figure",
    "temporary_name",
    "write_json",
    "write_npz",
    "write_text",
]
