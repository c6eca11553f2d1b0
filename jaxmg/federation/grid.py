"""The grid process of a federated run: every environment, vmapped and jitted, as one HELICS federate.

It steps the training environments exactly as the in-process trainer does (``Trainer.step_environments``:
the training attacks and faults, episodes reset as they end), publishes to each owner its own observations,
rewards and terminations (``links.Packet``), and applies the actions the owners send back. It knows no actor,
critic or replay buffer. It writes ``grid_progress.csv`` (per chunk of iterations: the owners' mean episode
returns and the share of solves that did not converge, which stops the run past the config's threshold) and
prints ``PROGRESS <iteration>`` lines for the orchestrator's progress bar.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import jax
import jax.numpy as jnp
import numpy as np

from jaxmg import outputs
from jaxmg.env.environment import EnvParams, EnvState, Faults
from jaxmg.federation import snapshots
from jaxmg.federation.links import Packet, action_topic, await_vector, grid_topic
from jaxmg.processes import ValueFederate
from jaxmg.rl.trainer import SteppedEnvironments, TrainConfig, Trainer, check_solves

PROGRESS = "PROGRESS"
LOG_EVERY = 50  # iterations per progress row


def snapshot_path(out: Path, iteration: int) -> Path:
    """Where the grid keeps its state before it steps ``iteration`` (an owner asked for it)."""
    return out / "grid" / f"iteration_{iteration}.msgpack"


@dataclass
class _GridState:
    """What the grid carries from one iteration to the next, and snapshots: the environments, their faults, its
    key, each environment's running returns, and since the last progress row the finished episodes' summed
    returns per owner, their count and the solves that did not converge."""

    env_state: EnvState
    faults: Faults
    key: jax.Array
    returns: np.ndarray  # (n_envs, owners)
    totals: np.ndarray  # (owners,)
    episodes: int
    failed: int

    def snapshot(self) -> dict[str, Any]:
        """The state as the tree ``snapshots`` writes."""
        return {
            "env_state": self.env_state,
            "faults": self.faults,
            "key": self.key,
            "returns": self.returns,
            "totals": self.totals,
            "episodes": np.int64(self.episodes),
            "failed": np.int64(self.failed),
        }

    @classmethod
    def restored(cls, saved: dict[str, Any]) -> _GridState:
        """The state of a snapshot tree read back."""
        return cls(
            env_state=saved["env_state"],
            faults=saved["faults"],
            key=saved["key"],
            returns=np.array(saved["returns"]),  # writable copies
            totals=np.array(saved["totals"]),
            episodes=int(saved["episodes"]),
            failed=int(saved["failed"]),
        )

    def step(self, step: Callable[..., SteppedEnvironments], action: np.ndarray, training: EnvParams) -> Packets:
        """Step every environment with the owners' ``action`` and count the returns, episodes and failed solves;
        the arrays the owners' next packets carry."""
        step_key, self.key = jax.random.split(self.key)
        stepped = step(self.env_state, self.faults, jnp.asarray(action, jnp.float32), step_key, training)
        self.env_state, self.faults = stepped.env_state, stepped.env_faults
        reward, done = np.asarray(stepped.reward), np.asarray(stepped.done)
        next_obs, obs_now = np.asarray(stepped.next_obs), np.asarray(stepped.obs)
        terminated = np.asarray(stepped.terminated, np.float64)
        self.returns += reward
        self.totals += self.returns[done].sum(axis=0)
        self.episodes += int(done.sum())
        self.returns[done] = 0.0
        self.failed += int(np.sum(~np.asarray(stepped.info["converged"])))
        return next_obs, obs_now, reward, terminated


Packets = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""What one iteration sends the owners: next observations, observations to act on, rewards, terminations."""


def run_grid(
    trainer: Trainer,
    params: EnvParams,
    seed: int,
    broker: str,
    timeout_s: float,
    out: Path,
    interface: str = "tcp://127.0.0.1",
    resume_iteration: int | None = None,
) -> None:
    """Step the training environments as the federate ``grid`` on ``broker`` for the config's iterations, from
    the start or from the snapshot of ``resume_iteration``, exchanging packets and actions with the owners."""
    config, env = trainer.config, trainer.env
    training = trainer.training_params(params)
    owners = env.n_agents
    grid, obs = _reset(trainer, training, seed)
    step = jax.jit(trainer.step_environments)
    first = 0
    if resume_iteration is not None:
        grid = _GridState.restored(snapshots.read(snapshot_path(out, resume_iteration), grid.snapshot()))
        first = resume_iteration
        _keep_rows(out / "grid_progress.csv", until=first)

    with (
        ValueFederate("grid", broker, timeout_s, interface) as fed,
        (out / "grid_progress.csv").open("a" if first else "w", newline="") as log,
    ):
        publications = [fed.publish(grid_topic(k), "vector") for k in range(owners)]
        subscriptions = [fed.subscribe(action_topic(k)) for k in range(owners)]
        fed.enter()
        table = csv.writer(log)
        if not first:  # a resumed run's owners hold the packet of its first iteration already
            returns_header = [f"return_{n}" for n in env.microgrid_names]
            table.writerow(["iteration", "env_steps", "episodes", *returns_header, "nonconverged"])
            observed, zeros = np.asarray(obs), np.zeros(config.n_envs)
            for k, publication in enumerate(publications):
                fed.send_vector(publication, Packet(0, observed[:, k], observed[:, k], zeros, zeros).encode())
        for iteration in range(first, config.iterations):
            answers = [await_vector(fed, s, iteration, iteration, "grid") for s in subscriptions]
            if any(answer[1] for answer in answers) and not snapshot_path(out, iteration).exists():
                snapshots.write(snapshot_path(out, iteration), grid.snapshot())
            action = np.stack([answer[2:] for answer in answers], axis=1)
            next_obs, obs_now, reward, terminated = grid.step(step, action, training)
            fed.request_time(iteration + 1)
            for k, publication in enumerate(publications):
                packet = Packet(iteration + 1, next_obs[:, k], obs_now[:, k], reward[:, k], terminated)
                fed.send_vector(publication, packet.encode())
            _log_progress(table, log, grid, iteration + 1, config)


def _reset(trainer: Trainer, training: EnvParams, seed: int) -> tuple[_GridState, jax.Array]:
    """The grid's state at the start of a run, on its own key stream apart from the owners', and the first
    observations."""
    config = trainer.config
    key = jax.random.fold_in(jax.random.key(seed), 1_000_003)  # the grid's own stream, apart from the owners'
    reset_key, key = jax.random.split(key)
    faults = trainer.draw_faults(jax.random.fold_in(reset_key, 1), training)
    batched, axes = trainer.batched_params(training, faults)
    obs, env_state = jax.jit(jax.vmap(trainer.env.reset, in_axes=(0, axes)))(
        jax.random.split(reset_key, config.n_envs), batched
    )
    owners = trainer.env.n_agents
    grid = _GridState(env_state, faults, key, np.zeros((config.n_envs, owners)), np.zeros(owners), 0, 0)
    return grid, obs


def _log_progress(table: Any, log: TextIO, grid: _GridState, done_iterations: int, config: TrainConfig) -> None:
    """Every ``LOG_EVERY`` iterations and at the last: a progress row and line, the solves checked, the
    chunk's totals restarted."""
    if done_iterations % LOG_EVERY == 0 or done_iterations == config.iterations:
        owners = grid.totals.shape[0]
        share = grid.failed / (((done_iterations - 1) % LOG_EVERY + 1) * config.n_envs)
        mean = grid.totals / grid.episodes if grid.episodes else np.full(owners, np.nan)
        table.writerow([done_iterations, done_iterations * config.n_envs, grid.episodes, *mean.tolist(), share])
        log.flush()
        print(f"{PROGRESS} {done_iterations}", flush=True)
        check_solves(share, config, done_iterations)
        grid.totals, grid.episodes, grid.failed = np.zeros(owners), 0, 0


def _keep_rows(path: Path, until: int) -> None:
    """The progress rows up to iteration ``until`` (a resumed run writes the later ones again)."""
    if not path.exists():
        return
    with path.open() as handle:
        rows = list(csv.reader(handle))
    kept = [rows[0], *(row for row in rows[1:] if int(row[0]) <= until)] if rows else []
    with outputs.atomic(path) as temporary, temporary.open("w", newline="") as handle:
        csv.writer(handle).writerows(kept)


__all__ = ["PROGRESS", "run_grid", "snapshot_path"]
