"""Run one replay case as processes: a HELICS broker, the GridLAB-D federate and one federate per owner.

Every process is started in a session of its own (so a Ctrl-C at the terminal reaches only the orchestrator)
and is killed, with its whole process group, when the case ends, fails, times out or is interrupted: the
:class:`ProcessGroup` context manager does it on the way out, whatever the way out is. A SIGHUP or SIGTERM
is an interruption too, once :func:`interrupt_on_termination` is installed. If the orchestrator is killed
outright (SIGKILL), the kernel kills every child, the HELICS broker included: each is started with
:func:`validate.cosim.protocol.die_with_parent`. Every PID is written to ``pids.txt`` in the case folder, so a
test can check that none is left.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from jaxmg.errors import RunError
from validate.cosim.protocol import PROGRESS, CaseSpec, die_with_parent

HELICS_TIMEOUT_S = 60.0


class CosimError(RunError):
    """A replay case failed: a process exited with an error, or the case ran past its time limit."""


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


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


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


def _broker_executable() -> str:
    """The broker binary itself. The ``helics_broker`` that the wheel puts on PATH is a Python script that runs
    the binary as a child of its own, so a kill of the script's process would leave the broker running."""
    try:
        from helics.bin import BIN_DIR
    except ImportError:
        raise CosimError("helics_broker not found: install the helics wheel (pip install helics)") from None
    path = Path(BIN_DIR) / "helics_broker"
    if not path.is_file():
        raise CosimError(f"{path}: the helics wheel has no helics_broker binary there")
    return str(path)


def run_case(
    spec: CaseSpec,
    out: Path,
    *,
    owner_policies: list[Path] | None = None,
    timeout_s: float,
    on_progress: Callable[[float], None] | None = None,
    stop: threading.Event | None = None,
) -> dict[str, np.ndarray]:
    """Run ``spec`` on GridLAB-D, with the owners' policy federates if ``owner_policies`` is given.

    Writes ``out`` (npz, atomically) and returns its arrays; ``on_progress`` receives the episode time
    after each control interval. Raises :class:`CosimError` on any failure, after ``timeout_s``, or as soon as
    ``stop`` is set (another case of the same report failed).
    """
    out = Path(out)
    folder = out.with_suffix("")
    deadline = time.monotonic() + timeout_s
    with ProcessGroup(folder) as group:
        if owner_policies:
            port = free_port()
            address = f"tcp://127.0.0.1:{port}"
            group.start(
                "broker",
                [
                    _broker_executable(),
                    "-f",
                    str(1 + len(owner_policies)),
                    "--coretype=zmq",
                    "--local_interface=tcp://127.0.0.1",
                    f"--port={port}",
                    f"--timeout={HELICS_TIMEOUT_S:g}s",
                ],
            )
            microgrids = [path.stem for path in owner_policies]
            spec = replace(spec, helics={"broker": address, "microgrids": microgrids, "timeout_s": HELICS_TIMEOUT_S})
        spec_path = folder / "spec.json"
        spec.write(spec_path)
        gld = group.start(
            "gridlabd",
            [sys.executable, "-m", "validate.gridlabd.federate", str(spec_path), str(out)],
            stdout=subprocess.PIPE,
        )
        for path in owner_policies or []:
            group.start(
                f"owner_{path.stem}",
                [
                    sys.executable,
                    "-m",
                    "validate.cosim.policy_federate",
                    str(path),
                    "--broker",
                    spec.helics["broker"],
                    "--steps",
                    str(spec.episode_steps),
                    "--interval",
                    str(spec.control_interval_s),
                    "--timeout",
                    f"{HELICS_TIMEOUT_S:g}",
                ],
            )
        lines: queue.Queue[str | None] = queue.Queue()

        def pump() -> None:
            for line in gld.stdout:
                lines.put(line)
            lines.put(None)

        threading.Thread(target=pump, daemon=True).start()
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise CosimError(f"{folder.name}: past its {timeout_s:g} s limit; processes killed")
            if stop is not None and stop.is_set():
                raise CosimError(f"{folder.name}: stopped")
            try:
                line = lines.get(timeout=min(remaining, 1.0))
            except queue.Empty:
                failed = [n for n, p in group.processes.items() if p.poll() not in (None, 0)]
                if failed:
                    raise CosimError(
                        f"{folder.name}: {failed[0]} exited with {group.processes[failed[0]].poll()}:\n"
                        + group.log_tail(failed[0])
                    ) from None
                continue
            if line is None:
                break
            if line.startswith(PROGRESS) and on_progress is not None:
                on_progress(float(line.split()[1]))
        code = gld.wait(timeout=max(1.0, deadline - time.monotonic()))
        if code != 0:
            raise CosimError(f"{folder.name}: GridLAB-D federate exited with {code}:\n" + group.log_tail("gridlabd"))
        for name, process in group.processes.items():
            if name == "gridlabd":
                continue
            try:
                code = process.wait(timeout=max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                raise CosimError(f"{folder.name}: {name} did not finish") from None
            if code != 0 and name != "broker":
                raise CosimError(f"{folder.name}: {name} exited with {code}:\n" + group.log_tail(name))
    with np.load(out) as data:
        return {key: data[key] for key in data.files}


__all__ = ["CosimError", "ProcessGroup", "Terminated", "free_port", "interrupt_on_termination", "run_case"]
