"""FedSAC with every owner in its own process (``python -m train.federated``).

- ``learner``: one owner's learning, the in-process trainer's per-learner half (its actor, critics, replay
  buffer and observation statistics), jitted in the owner's process;
- ``links``: what travels over HELICS between the grid and the owners (one vector per owner and iteration);
- ``grid``: the grid process, the vmapped environments as a HELICS federate;
- ``owner``: an owner's process, a HELICS federate and a Flower client;
- ``server``: the Flower server and its strategy (the aggregators of ``jaxmg.rl.aggregators``, and the masked
  sum of secure aggregation), and the owners' key agreement (X25519).
"""
