"""Run one replay case as processes: a HELICS broker, the GridLAB-D federate and one federate per owner.

The processes are a :class:`jaxmg.processes.ProcessGroup`: each is killed, with its whole process group, when
the case ends, fails, times out or is interrupted, and by the kernel if the orchestrator is killed outright.
Every PID is written to ``pids.txt`` in the case folder, so a test can check that none is left.
"""

from __future__ import annotations

import queue
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Protocol

import numpy as np

from jaxmg.errors import RunError
from jaxmg.processes import ProcessGroup, broker_executable, free_port
from validate.cosim.protocol import PROGRESS, CaseSpec

HELICS_TIMEOUT_S = 60.0


class StopFlag(Protocol):
    """What ``run_case`` polls, once a second, to stop early: a :class:`threading.Event` or a Dask event."""

    def is_set(self) -> bool: ...


class CosimError(RunError):
    """A replay case failed: a process exited with an error, or the case ran past its time limit."""


def start_owners(group: ProcessGroup, spec: CaseSpec, owner_policies: list[Path]) -> CaseSpec:
    """Start a case's HELICS broker, on a port of its own, and one policy federate per owner policy file; returns
    ``spec`` with the broker's address and the microgrids for the GridLAB-D federate."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    group.start(
        "broker",
        [
            broker_executable(),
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
    for path in owner_policies:
        group.start(
            f"owner_{path.stem}",
            [
                sys.executable,
                "-m",
                "validate.cosim.policy_federate",
                str(path),
                "--broker",
                address,
                "--steps",
                str(spec.episode_steps),
                "--interval",
                str(spec.control_interval_s),
                "--timeout",
                f"{HELICS_TIMEOUT_S:g}",
                "--fault-seed",
                str(spec.fault_seed),
                "--message-loss",
                repr(spec.message_loss),
                "--message-late",
                repr(spec.message_late),
            ],
        )
    return spec


def run_case(
    spec: CaseSpec,
    out: Path,
    *,
    owner_policies: list[Path] | None = None,
    timeout_s: float,
    on_progress: Callable[[float], None] | None = None,
    stop: StopFlag | None = None,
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
            spec = start_owners(group, spec, owner_policies)
        spec_path = folder / "spec.json"
        spec.write(spec_path)
        gld = group.start(
            "gridlabd",
            [sys.executable, "-m", "validate.gridlabd.federate", str(spec_path), str(out)],
            stdout=subprocess.PIPE,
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


__all__ = ["CosimError", "run_case", "start_owners"]
