"""What travels over HELICS between the grid process and the owners, one vector per owner and iteration.

HELICS time is the iteration count: the grid publishes iteration ``i``'s packet at time ``i`` (``i = 0``: the
first observations), each owner answers with its actions a handshake step later, and the grid reads every
answer before it steps the environments. Each side polls in :data:`HANDSHAKE` steps until the other's vector
for this iteration has arrived (at most :data:`HANDSHAKE_TRIES`, well inside the unit interval); the first
entry of every vector is its iteration, so a late or repeated value is never mistaken for the awaited one.

Grid to owner k (``grid/owner<k>``): [iteration, next observations (n_envs x obs, before any reset),
observations to act on (n_envs x obs), rewards (n_envs), terminated (n_envs)]; owner k to the grid
(``owner<k>/action``): [iteration, actions (n_envs)].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

HANDSHAKE = 1e-3
HANDSHAKE_TRIES = 900


def grid_topic(owner: int) -> str:
    return f"grid/owner{owner}"


def action_topic(owner: int) -> str:
    return f"owner{owner}/action"


@dataclass(frozen=True)
class Packet:
    """What owner k reads from the grid for iteration ``iteration``."""

    iteration: int
    next_obs: np.ndarray  # (n_envs, obs): where iteration - 1's step ended
    obs: np.ndarray  # (n_envs, obs): what to act on now
    reward: np.ndarray  # (n_envs,)
    terminated: np.ndarray  # (n_envs,)

    def encode(self) -> list[float]:
        parts = [np.asarray([self.iteration], np.float64), self.next_obs.ravel(), self.obs.ravel()]
        return np.concatenate([*parts, self.reward.ravel(), self.terminated.ravel()]).tolist()

    @staticmethod
    def decode(values: list[float], n_envs: int, obs_size: int) -> Packet:
        data = np.asarray(values, np.float64)
        expected = 1 + 2 * n_envs * obs_size + 2 * n_envs
        if data.size != expected:
            raise ValueError(f"a grid packet of {data.size} values, expected {expected}")
        width = n_envs * obs_size
        return Packet(
            iteration=int(data[0]),
            next_obs=data[1 : 1 + width].reshape(n_envs, obs_size),
            obs=data[1 + width : 1 + 2 * width].reshape(n_envs, obs_size),
            reward=data[1 + 2 * width : 1 + 2 * width + n_envs],
            terminated=data[1 + 2 * width + n_envs :],
        )


def await_vector(fed, subscription, iteration: int, start: float, who: str) -> np.ndarray:
    """The vector tagged ``iteration`` on ``subscription``, polled from HELICS time ``start`` on."""
    for k in range(1, HANDSHAKE_TRIES + 1):
        fed.request_time(start + k * HANDSHAKE)
        if fed.updated(subscription):
            values = np.asarray(fed.get_vector(subscription), np.float64)
            if values.size and int(values[0]) == iteration:
                return values
    raise TimeoutError(f"{who}: nothing for iteration {iteration} after {HANDSHAKE_TRIES} handshakes")


__all__ = ["HANDSHAKE", "HANDSHAKE_TRIES", "Packet", "action_topic", "await_vector", "grid_topic"]
