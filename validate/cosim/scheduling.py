"""Replay cases as tasks of Dask distributed, on this machine or on a cluster.

``workers=N`` starts a :class:`distributed.LocalCluster` of N worker processes with one thread each (a case
runs GridLAB-D on one core); ``scheduler="tcp://HOST:8786"`` submits to a scheduler that is already running,
with workers started on other machines. The scheduler and the workers unpickle the tasks, so they import this
project: start them from a checkout of the same revision, with its root on ``PYTHONPATH``::

    PYTHONPATH=$PWD dask scheduler --host HOST                                 # once
    PYTHONPATH=$PWD dask worker tcp://HOST:8786 --nthreads 1 --nworkers 16     # on each machine

Why Dask rather than Ray: a case is a plain Python function over files, the local cluster and a remote
scheduler are one API, and the workers need nothing beyond ``pip install distributed`` (Ray brings its own
object store and raylet daemons, which a replay does not use).

One task is one case (:func:`validate.cosim.orchestrator.run_case`: its broker on a port of its own, the
GridLAB-D federate and the owners' federates, all killed when the case ends in any way). The report folder
must be on a file system that every worker sees (a cluster's shared home): each task writes its case's arrays
there, and a case already there with the same spec is read back instead of run, so an interrupted report
resumes. A task reports its episode time as a Dask event (:data:`PROGRESS_TOPIC`), and one progress bar sums
every worker's. If one case fails, a Dask :class:`distributed.Event` stops the running ones within a second,
the waiting ones are cancelled, and the error names the case.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from validate.cosim.orchestrator import CosimError, run_case
from validate.cosim.protocol import CaseSpec, SpecError

PROGRESS_TOPIC = "jaxmg-replay-progress"
STOP_GRACE_S = 15.0  # after a failure or Ctrl-C, how long the running cases get to kill their processes


@dataclass(frozen=True)
class Job:
    """One replay case: its name (its files in the report's ``cases/``), its spec and, if controlled, the owners'
    policy files (validate.cosim.owner_policy; absent: the owners' federates are not started)."""

    name: str
    spec: CaseSpec
    owners: tuple[Path, ...] | None = None


class _Progress:
    """One tqdm bar over the simulated seconds of every case, with the cases done as its postfix."""

    def __init__(self, cases: int, total_s: float, label: str) -> None:
        from tqdm import tqdm

        self.bar = tqdm(
            total=round(total_s, 3),
            desc=label,
            dynamic_ncols=True,
            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.1f}/{total:.1f} simulated s "
            "[{elapsed}<{remaining}{postfix}]",
        )
        self.cases, self.done = cases, 0
        self.lock = threading.Lock()
        self.seen: dict[str, float] = {}
        self.bar.set_postfix_str(f"cases 0/{cases}")

    def advance(self, case: str, episode_s: float) -> None:
        """A case has simulated ``episode_s``; a case that a lost worker restarts counts once."""
        with self.lock:
            before = self.seen.get(case, 0.0)
            if episode_s > before:
                # Rounded sums of 0.1 s steps can pass the total by a hair; tqdm would warn about that.
                self.bar.update(min(round(episode_s - before, 3), max(self.bar.total - self.bar.n, 0.0)))
                self.seen[case] = episode_s

    def on_event(self, event: tuple[float, dict]) -> None:
        _, message = event
        self.advance(message["case"], float(message["episode_s"]))

    def case_done(self, case: str, episode_s: float) -> None:
        self.advance(case, episode_s)
        with self.lock:
            self.done += 1
            self.bar.set_postfix_str(f"cases {self.done}/{self.cases}")

    def close(self) -> None:
        self.bar.close()


def finished(path: Path, spec: CaseSpec) -> dict | None:
    """A case's earlier result when it ran the same spec (GridLAB-D is slow: an interrupted report resumes)."""
    spec_path = path.with_suffix("") / "spec.json"
    if not (path.is_file() and spec_path.is_file()):
        return None
    try:
        earlier = dataclasses.replace(CaseSpec.read(spec_path), helics=None)
    except (SpecError, TypeError):  # written by an older version (other fields): run the case again
        return None
    if earlier != dataclasses.replace(spec, helics=None):
        return None
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


class _StopFlag:
    """Whether a running case must stop, read as ``run_case`` reads a flag: the report's stop
    :class:`distributed.Event` is set, or this task is no longer wanted (cancelled, or its client is gone, even
    killed outright: the scheduler then releases its tasks), or the scheduler is unreachable. The case's processes
    are then killed as on any other stop, so a lost client leaves nothing running on the workers."""

    def __init__(self, name: str) -> None:
        from distributed import Event, get_worker

        self.event = Event(name)
        self.worker = get_worker()
        self.key = self.worker.get_current_task()

    def is_set(self) -> bool:
        task = self.worker.state.tasks.get(self.key)
        if task is None or task.state in ("cancelled", "released", "forgotten"):
            return True
        try:
            return bool(self.event.is_set())
        except Exception:  # the scheduler is unreachable: nobody will collect this case's result
            return True


def _run_task(job: Job, out: Path, stop_name: str, timeout_s: float) -> dict[str, np.ndarray]:
    """One case, in a Dask worker."""
    stop = _StopFlag(stop_name)
    if stop.is_set():
        raise CosimError(f"{job.name}: stopped before it started")

    def progress(episode_s: float) -> None:
        stop.worker.log_event(PROGRESS_TOPIC, {"case": job.name, "episode_s": episode_s})

    return run_case(
        job.spec,
        out,
        owner_policies=list(job.owners) if job.owners else None,
        timeout_s=timeout_s,
        on_progress=progress,
        stop=stop,
    )


@contextlib.contextmanager
def client_for(workers: int, scheduler: str | None) -> Iterator:
    """A Dask client: of a scheduler already running at ``scheduler``, else of a local cluster of ``workers``
    single-thread worker processes (closed on the way out)."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="30s")
        except OSError as error:
            raise CosimError(f"--scheduler {scheduler}: no Dask scheduler answers there ({error})") from None
        with client:
            if not client.scheduler_info().get("workers"):
                client.wait_for_workers(1, timeout=60)
            yield client
        return
    with (
        LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


def run_cases(
    jobs: list[Job],
    folder: Path,
    *,
    workers: int,
    scheduler: str | None = None,
    label: str,
    timeout_s: float,
) -> tuple[dict[str, dict[str, np.ndarray]], float]:
    """Run every job (``folder/<name>.npz`` each) as a Dask task: name -> result arrays, and the wall time.
    Cases already in ``folder`` with the same spec are read back. Raises :class:`CosimError` from the first case
    that fails, after stopping the others."""
    from distributed import Event, as_completed, wait

    started = time.perf_counter()
    seconds = sum(job.spec.episode_steps * job.spec.control_interval_s for job in jobs)
    progress = _Progress(len(jobs), seconds, label)
    results: dict[str, dict[str, np.ndarray]] = {}
    try:
        pending = []
        for job in jobs:
            earlier = finished(folder / f"{job.name}.npz", job.spec)
            if earlier is None:
                pending.append(job)
            else:
                results[job.name] = earlier
                progress.case_done(job.name, job.spec.episode_steps * job.spec.control_interval_s)
        if not pending:
            return results, time.perf_counter() - started
        folder.mkdir(parents=True, exist_ok=True)
        with client_for(workers, scheduler) as client:
            client.subscribe_topic(PROGRESS_TOPIC, progress.on_event)
            report = uuid.uuid4().hex[:12]
            stop = Event(f"jaxmg-stop-{report}", client=client)
            futures = {
                client.submit(
                    _run_task,
                    job,
                    folder / f"{job.name}.npz",
                    f"jaxmg-stop-{report}",
                    timeout_s,
                    key=f"replay-{job.name}-{report}",
                    pure=False,
                ): job
                for job in pending
            }
            try:
                for future, result in as_completed(futures, with_results=True):
                    job = futures[future]
                    results[job.name] = result
                    progress.case_done(job.name, job.spec.episode_steps * job.spec.control_interval_s)
            except BaseException as error:
                stop.set()  # the running cases kill their processes within a second; the waiting ones never start
                with contextlib.suppress(Exception):
                    wait(list(futures), timeout=STOP_GRACE_S)
                client.cancel(list(futures))
                if isinstance(error, RuntimeError) and "deserialization" in str(error):
                    raise CosimError(
                        f"the Dask scheduler {scheduler or '(local)'} cannot import this project: start the "
                        "scheduler and its workers with the checkout's root on PYTHONPATH"
                    ) from None
                raise
            finally:
                client.unsubscribe_topic(PROGRESS_TOPIC)
        return results, time.perf_counter() - started
    finally:
        progress.close()


__all__ = ["PROGRESS_TOPIC", "Job", "client_for", "finished", "run_cases"]
