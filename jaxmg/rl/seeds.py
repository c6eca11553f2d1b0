"""Many seeds of one method in one program: ``Trainer.init`` and ``Trainer.run`` ``vmap``-ped over keys.

The trainer's ``init(key, params)`` and ``run(state, params, iterations)`` are pure, so N seeds are the same
program on a leading seed axis (the purejaxrl pattern): :func:`make_train` gives ``train(key)``, the whole run
as one pure function to ``jax.jit(jax.vmap(train))``; :class:`SeedTrainer` keeps the seed axis but cuts the
run into chunks, so a Python loop between the jitted calls can log, draw a progress bar and stop a run
whose solves fail (:func:`train_seeds`: ``check_solves`` per seed, the state donated to each call).

Seed k of the vmapped program is the single-seed run with the same key (the environment parameters are
shared, not batched): every random draw comes from the seed's own key, and the only difference is XLA's
batched kernels, so the two agree to float32 rounding (``tests/test_seeds.py`` checks it over a short run;
not bit for bit: XLA's batched kernels round differently, ~1 ulp in a voltage, and a long run amplifies that
as SGD amplifies any rounding, ~3e-3 in the actions after 60 updates of the tiny test config).

Memory: everything in the train state is per seed, the replay buffer most of all
(:func:`state_bytes` gives the exact size from ``jax.eval_shape``). A buffer slot of the three-microgrid
case holds 69 float32 (obs and next obs 2 x 30, action 3, reward 3, done 3), 276 B; the trainer caps the
capacity at the run's env-steps, so a 1M-env-step run holds ~0.28 GB per seed and ten seeds ~2.8 GB.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from jaxmg.env.environment import EnvParams
from jaxmg.rl.trainer import (
    IterationMetrics,
    NonFiniteLearningError,
    SolveFailureError,
    Trainer,
    TrainState,
    check_finite,
    check_solves,
    nonconverged_share,
)


def seed_keys(seeds: Sequence[int]) -> jax.Array:
    """(len(seeds),) typed keys, key k equal to ``jax.random.key(seeds[k])``."""
    return jnp.stack([jax.random.key(int(s)) for s in seeds])


def select_seed(tree, k: int):
    """Seed k's slice of a pytree batched on a leading seed axis (a state or stacked metrics)."""
    return jax.tree_util.tree_map(lambda x: x[k], tree)


def make_train(trainer: Trainer, params: EnvParams, iterations: int | None = None) -> Callable:
    """``train(key) -> (TrainState, IterationMetrics)``: init and ``iterations`` iterations (default the
    config's all) as one pure function; ``jax.jit(jax.vmap(make_train(...)))(seed_keys(...))`` trains N seeds."""
    length = trainer.config.iterations if iterations is None else iterations

    def train(key: jax.Array) -> tuple[TrainState, IterationMetrics]:
        return trainer.run(trainer.init(key, params), params, length)

    return train


def state_bytes(trainer: Trainer, params: EnvParams) -> int:
    """The bytes of one seed's train state (replay buffer included), from shapes only: nothing is allocated."""
    shapes = jax.eval_shape(trainer.init, jax.random.key(0), params)
    return sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(shapes))


@dataclass
class SeedTrainer:
    """``init`` and chunked ``run`` of one trainer over a leading seed axis, jitted once per chunk length.

    ``run`` donates the state; :meth:`compile_s` is the time spent compiling (lowering + XLA), measured
    apart from the calls themselves (ahead-of-time compilation of each chunk length before its first call).
    """

    trainer: Trainer
    params: EnvParams
    _compiled: dict = field(default_factory=dict, repr=False)
    compile_s: float = 0.0

    def __post_init__(self) -> None:
        trainer = self.trainer
        self._init = jax.jit(jax.vmap(trainer.init, in_axes=(0, None)))
        self._run = jax.jit(
            lambda state, params, n: jax.vmap(lambda s: trainer.run(s, params, n))(state),
            static_argnums=2,
            donate_argnums=0,
        )

    def init(self, keys: jax.Array) -> TrainState:
        """The seeds' initial states, batched: state k is ``trainer.init(keys[k], params)``."""
        return self._init(keys, self.params)

    def compiled(self, state: TrainState, iterations: int):
        if iterations not in self._compiled:
            start = time.perf_counter()
            self._compiled[iterations] = self._run.lower(state, self.params, iterations).compile()
            self.compile_s += time.perf_counter() - start
        return self._compiled[iterations]

    def run(self, state: TrainState, iterations: int) -> tuple[TrainState, IterationMetrics]:
        """``iterations`` more iterations of every seed (the state is donated); metrics (seeds, iterations, ...)."""
        return self.compiled(state, iterations)(state, self.params)


@dataclass
class SeedRun:
    """What :func:`train_seeds` returns: the final batched state and one curve point per chunk."""

    state: TrainState
    env_steps: list[int]  # per chunk, per seed (all environments)
    returns: np.ndarray  # (chunks, seeds, learners) mean return of the episodes that ended in the chunk (NaN: none)
    nonconverged: np.ndarray  # (chunks, seeds) share of the chunk's solves that failed
    compile_s: float
    run_s: float  # in the compiled calls, compilation excluded


def chunk_returns(metrics: IterationMetrics) -> np.ndarray:
    """(seeds, learners) mean episode return per seed over a chunk's stacked metrics (NaN where none ended)."""
    finished = np.asarray(metrics.finished_return).sum(axis=1)  # (seeds, learners)
    episodes = np.asarray(metrics.finished_episodes).sum(axis=1)  # (seeds,)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(episodes[:, None] > 0, finished / episodes[:, None], np.nan)


def train_seeds(
    trainer: Trainer,
    params: EnvParams,
    seeds: Sequence[int],
    chunk: int,
    progress: Callable[[int], None] | None = None,
) -> SeedRun:
    """Train ``seeds`` (ints) of ``trainer``'s method together, ``chunk`` iterations per jitted call.

    After each chunk ``progress(iterations done)`` is called (a tqdm bar's ``update``) and every seed's share
    of failed solves is checked (``check_solves``; the error names the seed)."""
    config = trainer.config
    runner = SeedTrainer(trainer, params)
    state = runner.init(seed_keys(seeds))
    steps, returns, failed = [], [], []
    run_s, iteration = 0.0, 0
    while iteration < config.iterations:
        n = min(chunk, config.iterations - iteration)
        runner.compiled(state, n)
        start = time.perf_counter()
        state, metrics = jax.block_until_ready(runner.run(state, n))
        run_s += time.perf_counter() - start
        iteration += n
        shares = np.array([nonconverged_share(select_seed(metrics, k), config.n_envs) for k in range(len(seeds))])
        for k, (seed, share) in enumerate(zip(seeds, shares, strict=True)):
            try:
                check_solves(float(share), config, iteration)
                check_finite(select_seed(metrics, k), iteration, trainer.learner_names)
            except (SolveFailureError, NonFiniteLearningError) as error:
                raise type(error)(f"seed {seed}: {error}") from None
        steps.append(iteration * config.n_envs)
        returns.append(chunk_returns(metrics))
        failed.append(shares)
        if progress is not None:
            progress(n)
    return SeedRun(
        state=state,
        env_steps=steps,
        returns=np.stack(returns),
        nonconverged=np.stack(failed),
        compile_s=runner.compile_s,
        run_s=run_s,
    )


__all__ = [
    "SeedRun",
    "SeedTrainer",
    "chunk_returns",
    "make_train",
    "seed_keys",
    "select_seed",
    "state_bytes",
    "train_seeds",
]
