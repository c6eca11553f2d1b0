"""An owner's process of a federated run: a HELICS federate to the grid and a Flower client of the server.

Each Flower round (``fit``) takes the last aggregate (none in the first), trains until the schedule's next
aggregation step or the end of the run, and answers with the owner's critic and target critic, masked for
secure aggregation. Training is the trainer's own order: read the grid's packet, store the transition, take
the iteration's updates (an aggregation may fall between two of them), act on the new observations. At the
end the owner writes its actor, critics and statistics to ``owners/<microgrid>.msgpack`` (atomically) and its
timings to ``owners/<microgrid>.json``: the time spent waiting on the Flower round against the whole run.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np
from flax import serialization

from jaxmg import outputs
from jaxmg.federation import server as federation_server
from jaxmg.federation import snapshots
from jaxmg.federation.learner import OwnerLearner
from jaxmg.federation.links import Packet, action_topic, await_vector, grid_topic
from jaxmg.processes import ValueFederate
from jaxmg.rl.aggregators import is_aggregation_step
from jaxmg.rl.replay import Transition
from jaxmg.rl.trainer import Trainer

if TYPE_CHECKING:  # cryptography comes with the federated extra
    from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey


class OwnerRun:
    """Owner ``owner``'s training, advanced one aggregation at a time over HELICS."""

    def __init__(self, trainer: Trainer, params, owner: int, seed: int, fed: ValueFederate) -> None:
        self.trainer, self.owner, self.config = trainer, owner, trainer.config
        self.learner = OwnerLearner(trainer, owner)
        self.state = self.learner.init(seed, params)
        self.fed = fed
        self.subscription = fed.subscribe(grid_topic(owner))
        self.publication = fed.publish(action_topic(owner), "vector")
        self.next_packet, self.pending = 0, 0
        self.to_act: Packet | None = None
        self.previous: tuple[np.ndarray, np.ndarray] | None = None  # (obs, action) of the last iteration acted in
        self.snapshot_with_next_action = False  # asks the grid to save its state before it steps that iteration

    @property
    def can_snapshot(self) -> bool:
        """At an aggregation step, before acting on the packet read (the cut the grid's snapshot matches)."""
        return self.to_act is not None and self.previous is not None

    def _template(self) -> dict:
        config, env = self.config, self.trainer.env
        width = 1 + 2 * config.n_envs * env.observation_size + 2 * config.n_envs
        return {
            "state": self.state,
            "pending": np.int64(0),
            "next_packet": np.int64(0),
            "to_act": np.zeros(width),
            "previous_obs": np.zeros((config.n_envs, env.observation_size)),
            "previous_action": np.zeros((config.n_envs, self.learner.sac.action_size), np.float32),
        }

    def snapshot(self) -> dict:
        """Everything this owner needs to go on exactly from here (``can_snapshot`` must hold)."""
        if self.previous is None or self.to_act is None:
            raise RuntimeError(f"owner {self.owner}: no snapshot before it has acted once and read the next packet")
        obs, action = self.previous
        return {
            "state": self.state,
            "pending": np.int64(self.pending),
            "next_packet": np.int64(self.next_packet),
            "to_act": np.asarray(self.to_act.encode()),
            "previous_obs": np.asarray(obs, np.float64),
            "previous_action": np.asarray(action, np.float32),
        }

    @staticmethod
    def iteration_of(path: Path) -> int:
        """The grid iteration a snapshot file stands at: the one whose packet it has read and not yet acted on."""
        return int(serialization.msgpack_restore(path.read_bytes())["next_packet"]) - 1

    def restore(self, path: Path) -> None:
        saved = snapshots.read(path, self._template())
        self.state = saved["state"]
        self.pending, self.next_packet = int(saved["pending"]), int(saved["next_packet"])
        env = self.trainer.env
        self.to_act = Packet.decode(np.asarray(saved["to_act"]).tolist(), self.config.n_envs, env.observation_size)
        self.previous = (np.asarray(saved["previous_obs"]), np.asarray(saved["previous_action"]))

    def _read(self, iteration: int) -> Packet:
        values = await_vector(self.fed, self.subscription, iteration, iteration, f"owner {self.owner}")
        env = self.trainer.env
        return Packet.decode(values.tolist(), self.config.n_envs, env.observation_size)

    def train_until_aggregation(self) -> bool:
        """Train until the next aggregation step (True) or the end of the run (False)."""
        config, learner = self.config, self.learner
        while True:
            while self.pending > 0:
                self.state = learner.update(self.state)
                self.pending -= 1
                if bool(is_aggregation_step(self.state.updates, config.fed_start, config.fed_every)):
                    return True
            if self.to_act is not None:
                action, self.state = learner.act(self.state, jnp.asarray(self.to_act.obs, jnp.float32))
                action = np.asarray(action)
                flag = float(self.snapshot_with_next_action)
                self.fed.send_vector(self.publication, [float(self.to_act.iteration), flag, *action[:, 0].tolist()])
                self.snapshot_with_next_action = False
                self.previous, self.to_act = (self.to_act.obs, action), None
            if self.next_packet > config.iterations:
                return False
            packet = self._read(self.next_packet)
            if self.next_packet > 0:
                learning = not learner.exploring(self.state)  # the iteration whose step the packet ends
                if self.previous is None:
                    raise RuntimeError(f"owner {self.owner}: packet {self.next_packet} arrived before it acted once")
                obs, action = self.previous
                transition = Transition(
                    obs=jnp.asarray(obs, jnp.float32),
                    action=jnp.asarray(action, jnp.float32),
                    reward=jnp.asarray(packet.reward, jnp.float32),
                    next_obs=jnp.asarray(packet.next_obs, jnp.float32),
                    done=jnp.asarray(packet.terminated, jnp.float32),
                )
                self.state = learner.store(self.state, transition)
                self.pending = config.updates_per_iteration if learning else 0
            self.to_act = packet if self.next_packet < config.iterations else None
            self.next_packet += 1


def snapshot_path(out: Path, microgrid: str, aggregation: int) -> Path:
    """Where an owner keeps its state when it is ready to answer ``aggregation``."""
    return out / "owners" / microgrid / f"aggregation_{aggregation}.msgpack"


def make_client(run: OwnerRun, aggregator: str, out: Path, checkpoint_every: int):
    """The Flower client of ``run``: it saves the owner's state every ``checkpoint_every`` aggregations."""
    import flwr

    class OwnerClient(flwr.client.NumPyClient):
        def __init__(self) -> None:
            self.private: X25519PrivateKey | None = None
            self.public = b""
            if aggregator == "secagg":
                self.private, self.public = federation_server.public_key()
            self.pair_keys: dict = {}
            self.waiting_s, self.started = 0.0, time.perf_counter()
            self.returned_at: float | None = None  # when fit last returned
            self.finished = False

        def get_parameters(self, config):
            return []

        def fit(self, parameters, config):
            arrived = time.perf_counter()
            if self.returned_at is not None:
                self.waiting_s += arrived - self.returned_at
            metrics = {"owner": run.owner}
            if int(config["keys"]):
                self.returned_at = time.perf_counter()
                return [np.frombuffer(self.public, np.uint8)], 1, metrics
            if self.private is not None and not self.pair_keys:
                self.pair_keys = federation_server.pair_keys_from(config, run.owner, self.private)
            if parameters:
                run.state = run.learner.with_critics(run.state, [np.asarray(p, np.float32) for p in parameters])
            aggregation = int(config["aggregation"])
            path = snapshot_path(out, run.trainer.env.microgrid_names[run.owner], aggregation)
            if aggregation % checkpoint_every == 0 and run.can_snapshot and not path.exists():
                snapshots.write(path, run.snapshot())
                run.snapshot_with_next_action = True
            if not self.finished:
                self.finished = not run.train_until_aggregation()
            vectors = run.learner.critic_vectors(run.state)
            if aggregator == "secagg":
                vectors = federation_server.masked_vectors(run.owner, self.pair_keys, aggregation, vectors)
            self.returned_at = time.perf_counter()
            return vectors, 1, metrics

        def evaluate(self, parameters, config):
            return 0.0, 0, {}

    return OwnerClient()


def run_owner(
    trainer: Trainer,
    params,
    owner: int,
    seed: int,
    aggregator: str,
    broker: str,
    server: str,
    timeout_s: float,
    out: Path,
    interface: str = "tcp://127.0.0.1",
    checkpoint_every: int = 50,
    resume_aggregation: int | None = None,
) -> None:
    from flwr.compat.client.app import start_client

    name = trainer.env.microgrid_names[owner]
    with ValueFederate(f"owner_{name}", broker, timeout_s, interface) as fed:
        run = OwnerRun(trainer, params, owner, seed, fed)
        if resume_aggregation is not None:
            run.restore(snapshot_path(out, name, resume_aggregation))
        fed.enter()
        client = make_client(run, aggregator, out, checkpoint_every)
        start_client(server_address=server, client=client.to_client(), insecure=True)
        if not client.finished:
            raise RuntimeError(f"owner {name}: the server ended the run before its last update")
    folder = out / "owners"
    folder.mkdir(exist_ok=True)
    state = run.state
    snapshots.write(folder / f"{name}.msgpack", {"agent": state.agent, "stats": state.stats})
    total = time.perf_counter() - client.started
    timing = {
        "owner": name,
        "run_s": total,
        "waiting_on_aggregation_s": client.waiting_s,
        "updates": int(state.updates),
    }
    outputs.write_text(folder / f"{name}.json", json.dumps(timing, indent=1) + "\n")


__all__ = ["OwnerRun", "make_client", "run_owner"]
