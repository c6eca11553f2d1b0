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
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxmg.federation import snapshots
from jaxmg.federation.links import Packet, action_topic, await_vector, grid_topic
from jaxmg.processes import ValueFederate
from jaxmg.rl.trainer import Trainer, check_solves

PROGRESS = "PROGRESS"
LOG_EVERY = 50  # iterations per progress row


def snapshot_path(out: Path, iteration: int) -> Path:
    """Where the grid keeps its state before it steps ``iteration`` (an owner asked for it)."""
    return out / "grid" / f"iteration_{iteration}.msgpack"


def run_grid(
    trainer: Trainer,
    params,
    seed: int,
    broker: str,
    timeout_s: float,
    out: Path,
    interface: str = "tcp://127.0.0.1",
    resume_iteration: int | None = None,
) -> None:
    config, env = trainer.config, trainer.env
    training = trainer.training_params(params)
    owners = env.n_agents
    key = jax.random.fold_in(jax.random.key(seed), 1_000_003)  # the grid's own stream, apart from the owners'
    reset_key, key = jax.random.split(key)
    faults = trainer.draw_faults(jax.random.fold_in(reset_key, 1), training)
    batched, axes = trainer.batched_params(training, faults)
    obs, env_state = jax.jit(jax.vmap(env.reset, in_axes=(0, axes)))(
        jax.random.split(reset_key, config.n_envs), batched
    )
    step = jax.jit(trainer.step_environments)
    zeros = np.zeros(config.n_envs)
    returns, totals, episodes, failed = np.zeros((config.n_envs, owners)), np.zeros(owners), 0, 0

    def snapshot() -> dict:
        return {
            "env_state": env_state,
            "faults": faults,
            "key": key,
            "returns": returns,
            "totals": totals,
            "episodes": np.int64(episodes),
            "failed": np.int64(failed),
        }

    first = 0
    if resume_iteration is not None:
        saved = snapshots.read(snapshot_path(out, resume_iteration), snapshot())
        env_state, faults, key = saved["env_state"], saved["faults"], saved["key"]
        returns, totals = np.array(saved["returns"]), np.array(saved["totals"])  # writable copies
        episodes, failed, first = int(saved["episodes"]), int(saved["failed"]), resume_iteration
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
            observed = np.asarray(obs)
            for k, publication in enumerate(publications):
                fed.send_vector(publication, Packet(0, observed[:, k], observed[:, k], zeros, zeros).encode())
        for iteration in range(first, config.iterations):
            answers = [await_vector(fed, s, iteration, iteration, "grid") for s in subscriptions]
            if any(answer[1] for answer in answers) and not snapshot_path(out, iteration).exists():
                snapshots.write(snapshot_path(out, iteration), snapshot())
            action = np.stack([answer[2:] for answer in answers], axis=1)
            step_key, key = jax.random.split(key)
            stepped = step(env_state, faults, jnp.asarray(action, jnp.float32), step_key, training)
            env_state, faults = stepped.env_state, stepped.env_faults
            reward, done = np.asarray(stepped.reward), np.asarray(stepped.done)
            next_obs, obs_now = np.asarray(stepped.next_obs), np.asarray(stepped.obs)
            terminated = np.asarray(stepped.terminated, np.float64)
            returns += reward
            totals += returns[done].sum(axis=0)
            episodes += int(done.sum())
            returns[done] = 0.0
            failed += int(np.sum(~np.asarray(stepped.info["converged"])))
            fed.request_time(iteration + 1)
            for k, publication in enumerate(publications):
                packet = Packet(iteration + 1, next_obs[:, k], obs_now[:, k], reward[:, k], terminated)
                fed.send_vector(publication, packet.encode())
            done_iterations = iteration + 1
            if done_iterations % LOG_EVERY == 0 or done_iterations == config.iterations:
                share = failed / (((done_iterations - 1) % LOG_EVERY + 1) * config.n_envs)
                mean = totals / episodes if episodes else np.full(owners, np.nan)
                table.writerow([done_iterations, done_iterations * config.n_envs, episodes, *mean.tolist(), share])
                log.flush()
                print(f"{PROGRESS} {done_iterations}", flush=True)
                check_solves(share, config, done_iterations)
                totals, episodes, failed = np.zeros(owners), 0, 0


def _keep_rows(path: Path, until: int) -> None:
    """The progress rows up to iteration ``until`` (a resumed run writes the later ones again)."""
    if not path.exists():
        return
    with path.open() as handle:
        rows = list(csv.reader(handle))
    kept = [rows[0], *(row for row in rows[1:] if int(row[0]) <= until)] if rows else []
    with path.open("w", newline="") as handle:
        csv.writer(handle).writerows(kept)


__all__ = ["PROGRESS", "run_grid", "snapshot_path"]
