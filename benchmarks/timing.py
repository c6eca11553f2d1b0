"""What every benchmark shares: how a call is timed, and the line that names the machine."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from typing import Any

import numpy as np


def calls_per_second(fn: Callable[[], object], seconds: float) -> tuple[float, int]:
    """Calls per second of ``fn`` over at least ``seconds`` and 3 calls (after one warm-up call), and the calls."""
    fn()
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds or calls < 3:
        fn()
        calls += 1
    return calls / elapsed, calls


def opendss_solves_per_second(circuit: Any, tolerance: float, seconds: float, what: str) -> float:
    """Warm re-solves per second of an OpenDSS circuit at ``tolerance``, its load multiplier drawn in 0.9-1.1
    before each (seed 0) and set back to 1 afterwards; a solve that does not converge stops it, naming ``what``."""
    circuit.Solution.Tolerance = tolerance
    rng = np.random.default_rng(0)

    def solve_once():
        circuit.Solution.LoadMult = rng.uniform(0.9, 1.1)
        circuit.Solution.Solve()
        if not circuit.Solution.Converged:
            raise RuntimeError(f"{what}: OpenDSS did not converge")

    rate, _ = calls_per_second(solve_once, seconds)
    circuit.Solution.LoadMult = 1.0
    return rate


def machine_line() -> str:
    """``machine: <cpu>, <n> cores, jax <version> on <platform>``: where a benchmark's figures were measured."""
    import jax

    return (
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__} "
        f"on {jax.devices()[0].platform}"
    )
