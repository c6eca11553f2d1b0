"""Soft actor-critic and its federated variant as pure functions over stacked agent pytrees.

``networks`` (actor, twin critic), ``replay`` (a ring buffer in JAX arrays), ``normalization`` (running
observation statistics), ``sac`` (losses and one update), ``aggregation`` (critic transforms and their chain),
``aggregators`` (the aggregation rules over the agent axis and a config's chain), ``poisoning``, ``privacy`` and
``secure_aggregation`` (transforms of the chain), ``trainer`` (the jitted collect + update loop).
"""
