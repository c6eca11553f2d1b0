"""A fixed-point solver ``x = f(x, theta)`` whose gradient comes from the implicit function theorem.

The forward pass iterates to a tolerance inside ``lax.while_loop`` (so it stops early, and under ``vmap`` it
runs until every batch member has converged), plainly or, with ``acceleration = m > 0``, with Anderson
acceleration over the last ``m`` iterates (the next iterate is the combination of the last ``m`` images whose
residuals combine to the smallest norm): a slowly contracting map, such as a heavily loaded feeder's power
flow, then needs far fewer evaluations of ``f``, at the cost of an ``m x m`` solve per iteration.

The backward pass does not differentiate through the iterations: it solves the adjoint fixed point
``lam = g + (df/dx)^T lam`` at the solution, which is exact for a converged solve and costs about as many
iterations as the forward pass. The gradient through a solve that did not converge (``max_iter`` reached,
or a NaN residual) is NaN in every leaf of ``theta``.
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


def _iterate_anderson(step: Callable[[jax.Array], jax.Array], x0: jax.Array, tol: float, max_iter: int, depth: int):
    """:func:`_iterate` for an array ``x`` with Anderson acceleration over the last ``depth`` iterates."""
    shape, dtype = x0.shape, x0.dtype
    empty = jnp.zeros((depth, x0.size), dtype)

    def cond(carry):
        _, _, _, k, residual = carry
        return (k < max_iter) & (residual > tol)

    def body(carry):
        x, images, residuals, k, _ = carry
        image = step(x.reshape(shape)).reshape(-1)
        residual = image - x
        slot = k % depth
        images = images.at[slot].set(image)
        residuals = residuals.at[slot].set(residual)
        valid = jnp.arange(depth) < jnp.minimum(k + 1, depth)
        # Weights summing to one that minimise |sum_i a_i r_i|: (R R^T) a = 1, normalised; slots not yet filled
        # get a huge diagonal (weight ~0), and a relative ridge keeps the Gram matrix invertible near convergence.
        gram = residuals @ residuals.T
        scale = jnp.max(jnp.where(valid, jnp.diagonal(gram), 0.0))
        big = jnp.asarray(jnp.finfo(dtype).max, dtype) ** 0.5
        gram = gram + jnp.diag(jnp.where(valid, 1e-6 * scale + jnp.finfo(dtype).tiny, big))
        weights = jnp.linalg.solve(gram, jnp.ones(depth, dtype))
        weights = jnp.where(valid, weights, 0.0) / jnp.sum(jnp.where(valid, weights, 0.0))
        accelerated = weights @ images
        # Where the combination is not finite (a degenerate history) the plain iterate is taken.
        x_next = jnp.where(jnp.all(jnp.isfinite(accelerated)), accelerated, image)
        # Converged: the plain image, whose distance to its preimage is the residual reported.
        residual_norm = jnp.max(jnp.abs(residual))
        x_next = jnp.where(residual_norm <= tol, image, x_next)
        return x_next, images, residuals, k + 1, residual_norm

    start = (x0.reshape(-1), empty, empty, jnp.int32(0), jnp.asarray(jnp.inf, dtype))
    x, _, _, k, residual = jax.lax.while_loop(cond, body, start)
    return x.reshape(shape), k, residual


@partial(jax.custom_vjp, nondiff_argnums=(0, 3, 4, 5))
def solve_fixed_point(
    f: Callable[[Any, Any], Any], theta: Any, x0: Any, tol: float, max_iter: int, acceleration: int = 0
):
    """Iterate ``x <- f(x, theta)`` from ``x0`` until ``max |dx| <= tol`` or ``max_iter`` steps; with
    ``acceleration = m > 0`` (``x0`` an array), Anderson-accelerated over the last ``m`` iterates."""
    if acceleration > 0:
        x, k, residual = _iterate_anderson(lambda x: f(x, theta), x0, tol, max_iter, acceleration)
    else:
        x, k, residual = _iterate(lambda x: f(x, theta), x0, tol, max_iter)
    return FixedPointResult(x, k, residual)


def _forward(f, theta, x0, tol, max_iter, acceleration):
    result = solve_fixed_point(f, theta, x0, tol, max_iter, acceleration)
    # A NaN residual fails the comparison too.
    return result, (result.value, theta, result.residual <= tol)


def _poison(tree: Any, keep: jax.Array) -> Any:
    return jax.tree_util.tree_map(
        lambda leaf: jnp.where(keep, leaf, jnp.nan) if jnp.issubdtype(leaf.dtype, jnp.inexact) else leaf, tree
    )


def _backward(f, tol, max_iter, acceleration, saved, cotangent: FixedPointResult):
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
