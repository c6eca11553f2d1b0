"""Processes that die with the program that started them, and the HELICS plumbing every co-simulation shares.

Every process is started in a session of its own (so a Ctrl-C at the terminal reaches only the program that
started it) and is killed, with its whole process group, when the :class:`ProcessGroup` block is left, whatever
the way out is. A SIGHUP or SIGTERM is an interruption too, once :func:`interrupt_on_termination` is installed.
If the starting program is killed outright (SIGKILL), the kernel kills every child, a HELICS broker included:
each is started through :func:`die_with_parent`. Every PID is written to ``pids.txt`` in the group's folder,
so a test can check that none is left. :class:`ValueFederate` is one HELICS value federate on loopback or at a
broker's address. Used by the GridLAB-D replay (``validate.cosim``) and the federated training
(``train.federated``).
"""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from jaxmg.errors import RunError

_PR_SET_PDEATHSIG = 1


# Run in a bare interpreter between the orchestrator and the command it starts: it has Linux SIGKILL this
# process when its parent dies (the setting survives the exec), checks that the parent is still the one that
# started it (it may have died before the request took effect), then becomes the command, same PID.
_EXEC_DYING_WITH_PARENT = (
    "import ctypes, os, sys\n"
    f"ctypes.CDLL(None, use_errno=True).prctl({_PR_SET_PDEATHSIG}, {int(signal.SIGKILL)}, 0, 0, 0)\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    os._exit(1)\n"
    "os.execvp(sys.argv[2], sys.argv[2:])\n"
)


def die_with_parent(argv: list[str]) -> list[str]:
    """The command line that runs ``argv`` and is killed by the kernel (SIGKILL) when this process dies.

    It serves foreign executables (the HELICS broker) and the Python federates alike, from their first
    instruction on. The kernel ties a child to the *thread* that started it: start it from a thread that
    outlives it. A wrapper process rather than a ``preexec_fn``: a ``preexec_fn`` runs Python in a child forked
    from a multithreaded parent (the replay holds JAX's threads), which can deadlock. Linux only; elsewhere
    ``argv`` as it is.
    """
    if not sys.platform.startswith("linux"):
        return list(argv)
    return [sys.executable, "-S", "-c", _EXEC_DYING_WITH_PARENT, str(os.getpid()), *argv]


class Terminated(KeyboardInterrupt):
    """SIGHUP or SIGTERM, handled as a Ctrl-C: every running case's processes are killed on the way out."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _terminated(signum: int, frame: object) -> None:
    raise Terminated(signum)


def interrupt_on_termination() -> None:
    """In the main thread: make SIGHUP (the terminal closed) and SIGTERM raise :class:`Terminated`."""
    for signum in (signal.SIGHUP, signal.SIGTERM):
        signal.signal(signum, _terminated)


# A HELICS zmq broker binds its port and the one after it, and hands each federate's core ports of its own after
# those: a case needs a block of free ports, not one.
PORT_BLOCK = 32
_EPHEMERAL_RANGE = Path("/proc/sys/net/ipv4/ip_local_port_range")
_LOWEST_PORT = 10_000


def free_port(block: int = PORT_BLOCK) -> int:
    """A port of 127.0.0.1 that is free with the ``block - 1`` after it, below the kernel's ephemeral range.

    The kernel gives every outgoing connection a port of its ephemeral range; a broker there sees the ports
    after its own taken by other programs' connections at any moment, and a federate's core then fails to
    bind. Below that range only programs that ask for a port get one. Falls back to a port the kernel picks
    where the range leaves no room.
    """
    try:
        ephemeral_low = int(_EPHEMERAL_RANGE.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        ephemeral_low = 32_768  # Linux's default
    candidates = range(_LOWEST_PORT, ephemeral_low - block)
    pick = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(100 if len(candidates) else 0):
        start = pick.choice(candidates)
        if all(_bindable(port) for port in range(start, start + block)):
            return start
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _bindable(port: int) -> bool:
    with socket.socket() as sock:
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


class ProcessGroup:
    """Processes of one case; all of them are killed when the ``with`` block is left."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.processes: dict[str, subprocess.Popen] = {}
        self._logs: list = []

    def __enter__(self) -> ProcessGroup:
        self.folder.mkdir(parents=True, exist_ok=True)
        (self.folder / "pids.txt").write_text("")
        return self

    def start(self, name: str, argv: list[str], *, stdout=None) -> subprocess.Popen:
        log = open(self.folder / f"{name}.log", "w")  # noqa: SIM115 - closed in __exit__
        self._logs.append(log)
        # The kernel ties a child's death to the thread that started it: each case's processes are started
        # and killed by the one thread that runs the case, which outlives them.
        process = subprocess.Popen(
            die_with_parent(argv),
            stdout=log if stdout is None else stdout,
            stderr=log,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=os.environ | {"PYTHONUNBUFFERED": "1"},
            text=True,
        )
        self.processes[name] = process
        with open(self.folder / "pids.txt", "a") as pids:
            pids.write(f"{process.pid} {name}\n")
        return process

    def __exit__(self, *exc) -> None:
        for process in self.processes.values():
            if process.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGKILL)
        for process in self.processes.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=10)
        for log in self._logs:
            log.close()

    def log_tail(self, name: str, lines: int = 15) -> str:
        path = self.folder / f"{name}.log"
        text = path.read_text(errors="replace").replace("\r", "\n") if path.exists() else ""
        kept = [line for line in text.splitlines() if line.strip()]
        return "\n".join(kept[-lines:])


def broker_executable() -> str:
    """The broker binary itself. The ``helics_broker`` that the wheel puts on PATH is a Python script that runs
    the binary as a child of its own, so a kill of the script's process would leave the broker running."""
    try:
        from helics.bin import BIN_DIR
    except ImportError:
        raise RunError("helics_broker not found: install the helics wheel (pip install helics)") from None
    path = Path(BIN_DIR) / "helics_broker"
    if not path.is_file():
        raise RunError(f"{path}: the helics wheel has no helics_broker binary there")
    return str(path)


class ValueFederate:
    """A zmq value federate connected to ``broker`` (``tcp://HOST:PORT``); ``helics`` is imported on first use,
    so a process that never joins a co-simulation does not load it. Leaving its ``with`` block disconnects and
    frees the federate and closes the library, whatever the way out is."""

    def __init__(self, name: str, broker: str, timeout_s: float, interface: str = "tcp://127.0.0.1") -> None:
        import helics

        self.h = helics
        info = helics.helicsCreateFederateInfo()
        helics.helicsFederateInfoSetCoreTypeFromString(info, "zmq")
        helics.helicsFederateInfoSetCoreInitString(
            info, f"--federates=1 --broker_address={broker} --local_interface={interface} --timeout={timeout_s}s"
        )
        self.fed = helics.helicsCreateValueFederate(name, info)

    def __enter__(self) -> ValueFederate:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        self.close()

    def publish(self, key: str, kind: Literal["double", "vector"], units: str = "pu") -> Any:
        data_type = self.h.HELICS_DATA_TYPE_DOUBLE if kind == "double" else self.h.HELICS_DATA_TYPE_VECTOR
        return self.h.helicsFederateRegisterGlobalPublication(self.fed, key, data_type, units)

    def subscribe(self, key: str, units: str = "pu") -> Any:
        return self.h.helicsFederateRegisterSubscription(self.fed, key, units)

    def enter(self) -> None:
        self.h.helicsFederateEnterExecutingMode(self.fed)

    def request_time(self, time_s: float) -> float:
        return self.h.helicsFederateRequestTime(self.fed, time_s)

    def updated(self, subscription: Any) -> bool:
        return bool(self.h.helicsInputIsUpdated(subscription))

    def get_double(self, subscription: Any) -> float:
        return float(self.h.helicsInputGetDouble(subscription))

    def get_vector(self, subscription: Any) -> list[float]:
        return list(self.h.helicsInputGetVector(subscription))

    def send_double(self, publication: Any, value: float) -> None:
        self.h.helicsPublicationPublishDouble(publication, float(value))

    def send_vector(self, publication: Any, values: list[float]) -> None:
        self.h.helicsPublicationPublishVector(publication, [float(v) for v in values])

    def close(self) -> None:
        h = self.h
        h.helicsFederateDisconnect(self.fed)
        h.helicsFederateFree(self.fed)
        h.helicsCloseLibrary()


__all__ = [
    "ProcessGroup",
    "Terminated",
    "ValueFederate",
    "broker_executable",
    "die_with_parent",
    "free_port",
    "interrupt_on_termination",
]
