"""A process's state on disk, so that a federated run resumes exactly: written atomically, typed PRNG keys as
their key data (msgpack, ``flax.serialization``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
from flax import serialization

from jaxmg import outputs


def _is_key(leaf: Any) -> bool:
    return isinstance(leaf, jax.Array) and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key)


def _plain(tree: Any) -> Any:
    return jax.tree_util.tree_map(lambda leaf: jax.random.key_data(leaf) if _is_key(leaf) else leaf, tree)


def write(path: Path, tree: Any) -> None:
    """``tree`` to ``path``, atomically (a crash leaves the old file or none, never half of one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with outputs.atomic(path) as temporary:
        temporary.write_bytes(serialization.to_bytes(_plain(tree)))


def read(path: Path, template: Any) -> Any:
    """The tree written to ``path``, shaped like ``template`` (its keys typed again as the template's are)."""
    restored = serialization.from_bytes(_plain(template), path.read_bytes())
    return jax.tree_util.tree_map(
        lambda kind, leaf: (
            jax.random.wrap_key_data(jnp.asarray(leaf), impl=jax.random.key_impl(kind)) if _is_key(kind) else leaf
        ),
        template,
        restored,
    )


__all__ = ["read", "write"]
