"""GridLAB-D replay cases per hour through Dask distributed: 1 worker (the baseline) against ``--workers``, same run.

The cases are full-length test attacks of the case's test distribution, replayed as ``validate.gridlabd`` does
(1 s warm-up, 4 s episode, 1 ms time-accurate steps), without a controller, or with the owners' policy
federates of ``--policy``. The baseline runs ``--cases`` of them on one worker, the comparison
``--cases`` × ``--workers`` on that many (each a fresh local cluster, nothing reused), so each worker has the
same work. Prints cases per hour, the parallel efficiency ``(cases/h at W) / (W × cases/h at 1)``, where a case's
time goes (model load, HELICS connection, warm-up, episode), and a cost model for 16 and 64 cores: one worker
per core at the measured efficiency, and the memory a case holds at its peak.

    python -m benchmarks.replay_scaling [--cases 2] [--workers 2] [--policy ckpt/]

Keep the machine otherwise idle: each worker runs a case on one core.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxmg import cli
from jaxmg.env.attacks import scenario_row
from jaxmg.env.environment import make
from jaxmg.grid.case import DEFAULT_ISLANDED_CASE, load_case
from validate.cosim.protocol import CaseSpec
from validate.cosim.scheduling import Job, run_cases
from validate.gridlabd.pipeline import CASE_TIMEOUT_S, COST_PARTS, TRACE_EVERY_STEPS, WARMUP_S

PAPER_TEST_RUNS = 1200  # the paper's 600 test cases, each with and without the controller


def _jobs(env, case, count: int, owners: tuple[Path, ...] | None, offset: int) -> list[Job]:
    scenarios = env.config.test_attacks.sample(offset + count)
    jobs = []
    for k in range(offset, offset + count):
        spec = CaseSpec(
            case=str(case.folder.resolve()),
            **scenario_row(scenarios.take(k)),
            episode_steps=env.config.episode_steps,
            control_interval_s=env.config.control_interval_s,
            jax_step_s=env.config.integration_step_s,
            warmup_s=WARMUP_S,
            trace_every_steps=TRACE_EVERY_STEPS,
            agent_inverters=[list(a) for a in env.agent_inverters],
        )
        jobs.append(Job(f"case{k:03d}", spec, owners))
    return jobs


class _PeakMemory:
    """The largest resident memory of the replay's processes (the GridLAB-D federate, the owners, the broker),
    sampled every second from /proc while a run goes."""

    MARKERS = ("validate.gridlabd.federate", "validate.cosim.policy_federate", "helics_broker")

    def __init__(self) -> None:
        self.peak_mb, self.cases_seen = 0.0, 0
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._watch, daemon=True)

    def _watch(self) -> None:
        while not self.done.wait(1.0):
            total, federates = 0.0, 0
            for status in Path("/proc").glob("[0-9]*/cmdline"):
                try:
                    command = status.read_bytes().replace(b"\0", b" ").decode(errors="replace")
                    if not any(marker in command for marker in self.MARKERS):
                        continue
                    lines = (status.parent / "status").read_text().splitlines()
                    rss = next(line for line in lines if line.startswith("VmRSS"))
                except (OSError, StopIteration):
                    continue
                total += float(rss.split()[1]) / 1024.0
                federates += "validate.gridlabd.federate" in command
            if federates and total / federates > self.peak_mb:
                self.peak_mb, self.cases_seen = total / federates, federates

    def __enter__(self) -> _PeakMemory:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.done.set()
        self.thread.join()


def measure(jobs: list[Job], workers: int, label: str) -> dict:
    with tempfile.TemporaryDirectory() as folder, _PeakMemory() as memory:
        results, wall = run_cases(jobs, Path(folder), workers=workers, label=label, timeout_s=CASE_TIMEOUT_S)
    cost = np.stack([results[job.name]["cost_s"] for job in jobs])
    return {
        "workers": workers,
        "cases": len(jobs),
        "wall_s": wall,
        "cases_per_hour": len(jobs) / wall * 3600.0,
        "case_wall_s": float(np.median([float(results[job.name]["wall_s"]) for job in jobs])),
        "cost_s": dict(zip(COST_PARTS, np.median(cost, axis=0).tolist(), strict=True)),
        "memory_mb_per_case": memory.peak_mb,
    }


def build_parser() -> cli.ArgumentParser:
    parser = cli.ArgumentParser(description=__doc__)
    parser.add_argument("--cases", type=cli.positive_int, default=2, help="cases per worker (default 2)")
    parser.add_argument("--workers", type=cli.positive_int, default=2, help="workers of the comparison (default 2)")
    parser.add_argument("--policy", type=Path, help="a training folder: replay its owners' policies (default: none)")
    parser.add_argument("--case", help=f"case without --policy (default {DEFAULT_ISLANDED_CASE})")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    args = build_parser().parse_args(argv)
    if args.policy is not None:
        from jaxmg.runs.checkpoint import check_run_folder
        from jaxmg.runs.trained import check_case_of_runs

        check_run_folder(args.policy, "--policy")
        check_case_of_runs(args.case, [args.policy])
    return args


def main(argv: Sequence[str] | None = None) -> int:
    return cli.run(lambda: run(parse_args(argv)))


def run(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory() as owners_folder:
        if args.policy is not None:
            from jaxmg.runs.trained import load_trained
            from validate.cosim.owner_policy import export_owner_policies

            case, env, _, trainer, state, _ = load_trained(args.policy)
            owners = tuple(export_owner_policies(env, trainer, state, Path(owners_folder)))
        else:
            case = load_case(args.case or DEFAULT_ISLANDED_CASE)
            env, _ = make(case)
            owners = None
        baseline = measure(_jobs(env, case, args.cases, owners, 0), 1, "1 worker")
        parallel = measure(_jobs(env, case, args.cases * args.workers, owners, args.cases), args.workers, "workers")
    efficiency = parallel["cases_per_hour"] / (args.workers * baseline["cases_per_hour"])
    for row in (baseline, parallel):
        parts = ", ".join(f"{k} {v:.1f} s" for k, v in row["cost_s"].items())
        print(
            f"{row['workers']} worker(s): {row['cases']} cases in {row['wall_s']:.0f} s, {row['cases_per_hour']:.1f} "
            f"cases/h; a case {row['case_wall_s']:.0f} s in its process ({parts}); "
            f"{row['memory_mb_per_case']:.0f} MB per case"
        )
    print(f"parallel efficiency at {args.workers} workers: {efficiency:.2f} (1.00: linear)")
    memory_gb = max(baseline["memory_mb_per_case"], parallel["memory_mb_per_case"]) / 1024.0
    for cores in (16, 64):
        per_hour = cores * baseline["cases_per_hour"] * efficiency
        print(
            f"cost model, {cores} cores (one worker each, efficiency {efficiency:.2f}): {per_hour:.0f} cases/h, "
            f"the paper's {PAPER_TEST_RUNS} test runs in {PAPER_TEST_RUNS / per_hour * 60:.0f} min, "
            f"{cores * memory_gb:.0f} GB of memory at once"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
