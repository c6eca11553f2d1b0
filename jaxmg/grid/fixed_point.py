"""A fixed-point solver ``x = f(x, theta)`` whose gradient comes from the implicit function theorem.

The forward pass iterates to a tolerance inside ``lax.while_loop`` (so it stops early, and under ``vmap`` it
runs until every batch member has converged). The backward pass does not differentiate through the
iterations: it solves the adjoint fixed point ``lam = g + (df/dx)^T lam`` at the solution, which is exact for
a converged solve and costs about as many iterations as the forward pass. The gradient through a solve that
did not converge (``max_iter`` reached, or a NaN residual) is NaN in every leaf of ``theta``.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


class FixedPointResult(struct.PyTreeNode):
    value: jax.Array
    iterations: jax.Array  # int32
    residual: jax.Array  # max |f(x) - x| at the last iteration


def _max_abs(tree: Any) -> jax.Array:
    return jnp.max(jnp.stack([jnp.max(jnp.abs(leaf)) for leaf in jax.tree_util.tree_leaves(tree)]))


def _iterate(step: Callable[[Any], Any], x0: Any, tol: float, max_iter: int):
    """Iterate ``step``; a NaN residual fails ``residual > tol`` and stops the loop, reported as NaN."""

    def cond(carry):
        _, k, residual = carry
        return (k < max_iter) & (residual > tol)

    def body(carry):
        x, k, _ = carry
        x_next = step(x)
        return x_next, k + 1, _max_abs(jax.tree_util.tree_map(jnp.subtract, x_next, x))

    dtype = jax.tree_util.tree_leaves(x0)[0].dtype
    return jax.lax.while_loop(cond, body, (x0, jnp.int32(0), jnp.asarray(jnp.inf, dtype)))


@partial(jax.custom_vjp, nondiff_argnums=(0, 3, 4))
def solve_fixed_point(f: Callable[[Any, Any], Any], theta: Any, x0: Any, tol: float, max_iter: int):
    """Iterate ``x <- f(x, theta)`` from ``x0`` until ``max |dx| <= tol`` or ``max_iter`` steps."""
    x, k, residual = _iterate(lambda x: f(x, theta), x0, tol, max_iter)
    return FixedPointResult(x, k, residual)


def _forward(f, theta, x0, tol, max_iter):
    result = solve_fixed_point(f, theta, x0, tol, max_iter)
    # A NaN residual fails the comparison too.
    return result, (result.value, theta, result.residual <= tol)


def _poison(tree: Any, keep: jax.Array) -> Any:
    return jax.tree_util.tree_map(
        lambda leaf: jnp.where(keep, leaf, jnp.nan) if jnp.issubdtype(leaf.dtype, jnp.inexact) else leaf, tree
    )


def _backward(f, tol, max_iter, saved, cotangent: FixedPointResult):
    x_star, theta, converged = saved
    _, vjp_x = jax.vjp(lambda x: f(x, theta), x_star)
    g = cotangent.value
    adjoint, _, _ = _iterate(lambda lam: jax.tree_util.tree_map(jnp.add, g, vjp_x(lam)[0]), g, tol, max_iter)
    _, vjp_theta = jax.vjp(lambda th: f(x_star, th), theta)
    (theta_bar,) = vjp_theta(adjoint)
    # The implicit function theorem holds only at a fixed point: anywhere else it gives a finite number that
    # means nothing, so a solve that did not converge gives a NaN gradient, which no optimizer mistakes for one.
    return _poison(theta_bar, converged), jax.tree_util.tree_map(jnp.zeros_like, x_star)


solve_fixed_point.defvjp(_forward, _backward)
