"""The faults an episode carries: its owners' meter faults and link faults, addressed by name.

A fault is a field of :class:`jaxmg.env.meters.MeterFaults` or :class:`jaxmg.env.link.LinkFaults`; its name is
what a test family's ``faults`` table, ``[training_faults]`` and :func:`jaxmg.env.environment.with_faults` use.
All off (:meth:`Faults.none`), every number is the same as without them.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from jaxmg.env.link import LinkFaults
from jaxmg.env.meters import MeterFaults

# Every fault's name, and the group that holds it.
FAULT_GROUPS = {name: "meters" for name in MeterFaults.__dataclass_fields__} | {
    name: "link" for name in LinkFaults.__dataclass_fields__
}
FAULT_NAMES = tuple(sorted(FAULT_GROUPS))


class Faults(struct.PyTreeNode):
    """Meter and link faults, per agent (every leaf ``(n_agents,)``)."""

    meters: MeterFaults
    link: LinkFaults

    @classmethod
    def none(cls, n_agents: int, dtype: jnp.dtype = jnp.float32) -> Faults:
        """No fault at all: the environment behaves, to the bit, as without faults."""
        return cls(meters=MeterFaults.none(n_agents, dtype), link=LinkFaults.none(n_agents, dtype))

    def check(self, n_agents: int) -> None:
        """Shapes and dtypes, at the boundary (values are not checked: they may be traced)."""
        self.meters.check(n_agents)
        self.link.check(n_agents)

    def with_values(self, n_agents: int, dtype: jnp.dtype, **values: Any) -> Faults:
        """These faults with the named ones (:data:`FAULT_NAMES`) replaced, each value broadcast to every agent.

        Args:
            n_agents: the agents' count.
            dtype: the floating-point faults' dtype (an integer fault, a delay, is int32).
            **values: fault name to a scalar or an ``(n_agents,)`` value.
        Raises:
            TypeError: a name that is no fault.
        """
        unknown = set(values) - set(FAULT_GROUPS)
        if unknown:
            raise TypeError(f"Faults has no field {sorted(unknown)}")
        groups: dict[str, dict[str, jax.Array]] = {}
        for name, value in values.items():
            group = getattr(self, FAULT_GROUPS[name])
            integer = jnp.issubdtype(getattr(group, name).dtype, jnp.integer)
            cast = jnp.broadcast_to(jnp.asarray(value, jnp.int32 if integer else dtype), (n_agents,))
            groups.setdefault(FAULT_GROUPS[name], {})[name] = cast
        return self.replace(**{group: getattr(self, group).replace(**fields) for group, fields in groups.items()})


__all__ = ["FAULT_NAMES", "Faults"]
