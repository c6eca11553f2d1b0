"""The Flower server of a federated FedSAC run, its strategy, and the owners' key agreement.

Each Flower round is one FedSAC aggregation: every owner trains until the schedule's next aggregation step
(``jaxmg.rl.aggregators.is_aggregation_step``), sends its critic and target critic, and receives the
aggregate in the next round's instructions; the last round only delivers the last aggregate (the owners then
train to the end of the run). The plain rules are the registry's own transforms
(``jaxmg.rl.aggregators.AGGREGATORS``), applied to the owners' vectors in owner order with the round's key, so a
rule is written once for the in-process trainer and for this server.

With ``secagg`` a first round carries the owners' X25519 public keys; every pair of owners derives a shared
key (X25519, then HKDF-SHA256), and each owner sends its quantised critics plus its pairwise masks
(``jaxmg.rl.secure_aggregation.owner_mask``). The server only ever receives masked vectors and their sum
modulo 2^32 is the owners' sum. What this is not: Flower's SecAgg+ workflow (which needs Flower's SuperLink
deployment runtime, where every message starts a new ClientApp process) and its dropout recovery by secret
sharing; a lost owner stops the run here. The masks come from JAX's threefry stream keyed by 64 bits of the
HKDF output, where a deployment would use a CSPRNG (ChaCha20, AES-CTR).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxmg.rl.aggregation import aggregation_round
from jaxmg.rl.aggregators import AGGREGATORS
from jaxmg.rl.secure_aggregation import owner_mask, quantise, unmasked_mean

if TYPE_CHECKING:  # cryptography comes with the federated extra, imported where a key is made
    from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey

SECURE = "secagg"
FEDERATED_AGGREGATORS = ("mean", "median", "trimmed", "krum", SECURE)
ROUND_TIMEOUT_S = 3600.0


def aggregate_vectors(name: str, rows: list[np.ndarray], key: jax.Array) -> list[np.ndarray]:
    """The aggregates of the owners' vectors, one (owners, size) array of ``rows`` per critic, by the rule ``name``
    with the round's ``key``: float rows through the registry's stateless rule, or, for ``secagg``, masked uint32
    rows through their sum modulo 2^32."""
    if name == SECURE:
        return [np.asarray(unmasked_mean(jnp.asarray(vectors, jnp.uint32))) for vectors in rows]
    critics = tuple(jnp.asarray(vectors, jnp.float32) for vectors in rows)
    rule = AGGREGATORS[name]
    aggregate, _ = aggregation_round(rule, critics, rule.init(critics), key)
    return [np.asarray(vectors[0]) for vectors in aggregate]


def public_key() -> tuple[X25519PrivateKey, bytes]:
    """A fresh X25519 key pair: the private key and the raw public key to publish."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PrivateKey

    private = X25519PrivateKey.generate()
    raw = private.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return private, raw


def pair_key(private: X25519PrivateKey, other_public: bytes) -> jax.Array:
    """The JAX key two owners share: X25519 between this owner's private key and the other's public key, HKDF."""
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric.x25519 import X25519PublicKey
    from cryptography.hazmat.primitives.kdf.hkdf import HKDF

    shared = private.exchange(X25519PublicKey.from_public_bytes(other_public))
    material = HKDF(algorithm=hashes.SHA256(), length=8, salt=None, info=b"jaxmg secagg masks").derive(shared)
    return jax.random.wrap_key_data(jnp.asarray(np.frombuffer(material, np.uint32)), impl="threefry2x32")


def masked_vectors(owner: int, pair_keys: dict[int, jax.Array], aggregation: int, vectors: list[np.ndarray]) -> list:
    """What owner ``owner`` sends to aggregation ``aggregation`` under secure aggregation: each vector quantised
    plus its pairwise masks, drawn per aggregation and vector from the keys it shares with each other owner."""
    sent = []
    for index, vector in enumerate(vectors):
        keys = {o: jax.random.fold_in(jax.random.fold_in(k, aggregation), index) for o, k in pair_keys.items()}
        sent.append(np.asarray(quantise(jnp.asarray(vector)) + owner_mask(owner, keys, vector.size)))
    return sent


def pair_keys_from(config: dict, owner: int, private: X25519PrivateKey) -> dict[int, jax.Array]:
    """The keys owner ``owner`` shares with every other owner, from the public keys in a round's ``config``."""
    prefix = "public_key_"
    others = {int(name[len(prefix) :]): bytes(value) for name, value in config.items() if name.startswith(prefix)}
    return {other: pair_key(private, public) for other, public in others.items() if other != owner}


def make_strategy(aggregator: str, owners: int, rounds: int, log: Path, first: int = 0):
    """The Flower strategy of a run: aggregations ``first`` ... ``rounds - 1`` of ``owners`` owners by
    ``aggregator`` (``first`` > 0: a resumed run); one JSON line per round goes to ``log`` (the round's wall time
    from instructions sent to aggregate made)."""
    from flwr.common import FitIns, ndarrays_to_parameters, parameters_to_ndarrays
    from flwr.server.strategy import Strategy

    class FedSACStrategy(Strategy):
        def __init__(self) -> None:
            self.aggregate: list[np.ndarray] = []
            self.public_keys: dict[int, bytes] = {}
            self.sent_at = 0.0
            self.key_round = aggregator == SECURE

        def initialize_parameters(self, client_manager):
            return ndarrays_to_parameters([])

        def configure_fit(self, server_round, parameters, client_manager):
            if not client_manager.wait_for(owners, timeout=ROUND_TIMEOUT_S):
                raise RuntimeError(f"fewer than {owners} owners connected within {ROUND_TIMEOUT_S:.0f} s")
            aggregation = first + server_round - 1 - int(self.key_round)  # the aggregation this round's answers make
            config: dict = {"aggregation": aggregation, "keys": int(self.key_round and server_round == 1)}
            config |= {f"public_key_{owner}": key for owner, key in self.public_keys.items()}
            self.sent_at = time.perf_counter()
            clients = client_manager.sample(num_clients=owners, min_num_clients=owners)
            return [(client, FitIns(ndarrays_to_parameters(self.aggregate), config)) for client in clients]

        def aggregate_fit(self, server_round, results, failures):
            if failures:
                raise RuntimeError(f"round {server_round}: {len(failures)} owner(s) failed: {failures[0]!r}")
            by_owner = sorted(results, key=lambda result: int(result[1].metrics["owner"]))
            arrays = [parameters_to_ndarrays(fit.parameters) for _, fit in by_owner]
            if self.key_round and server_round == 1:
                self.public_keys = {
                    int(f.metrics["owner"]): bytes(a[0].tobytes()) for (_, f), a in zip(by_owner, arrays, strict=True)
                }
                return None, {}
            aggregation = first + server_round - 1 - int(self.key_round)
            if aggregation >= rounds:  # the last round only delivered the last aggregate
                return None, {}
            start = time.perf_counter()
            key = jax.random.fold_in(jax.random.key(0), aggregation)
            self.aggregate = aggregate_vectors(aggregator, [np.stack([a[k] for a in arrays]) for k in range(2)], key)
            done = time.perf_counter()
            with log.open("a") as handle:
                handle.write(
                    json.dumps(
                        {"aggregation": aggregation, "round_s": done - self.sent_at, "aggregate_s": done - start}
                    )
                    + "\n"
                )
            return ndarrays_to_parameters(self.aggregate), {}

        def configure_evaluate(self, server_round, parameters, client_manager):
            return []

        def aggregate_evaluate(self, server_round, results, failures):
            return None, {}

        def evaluate(self, server_round, parameters):
            return None

    return FedSACStrategy()


def flower_rounds(aggregator: str, aggregations: int) -> int:
    """The Flower rounds of a run: one per aggregation, one that delivers the last, one for the keys (secagg)."""
    return aggregations + 1 + int(aggregator == SECURE)


def serve(address: str, aggregator: str, owners: int, aggregations: int, log: Path, first: int = 0) -> None:
    """Run the Flower server at ``address`` until every round is done (from aggregation ``first`` on)."""
    import flwr

    rounds = flower_rounds(aggregator, aggregations - first)
    flwr.server.start_server(
        server_address=address,
        config=flwr.server.ServerConfig(num_rounds=rounds, round_timeout=None),
        strategy=make_strategy(aggregator, owners, aggregations, log, first),
    )


__all__ = [
    "FEDERATED_AGGREGATORS",
    "aggregate_vectors",
    "flower_rounds",
    "make_strategy",
    "masked_vectors",
    "pair_key",
    "pair_keys_from",
    "public_key",
    "serve",
]
