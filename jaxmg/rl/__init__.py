"""Soft actor-critic and its federated variant as pure functions over stacked agent pytrees.

``networks`` (actor, twin critic), ``replay`` (a ring buffer in JAX arrays), ``normalization`` (running
observation statistics), ``sac`` (losses and one update), ``aggregators`` (critic aggregation over the
agent axis), ``trainer`` (the jitted collect + update loop).
"""
