"""Fuzzy inference layer: Gaussian memberships, product rule grids, centre-average defuzzifier.

Implements eqs (24)-(29). With singleton fuzzification, product inference and the centre-average
defuzzifier, a rule base's output is `weights . firing`, where `firing` are the normalised firing
strengths (eqs 25, 27, 29). Normalisation is done in log space (a softmax of log-memberships),
so it stays finite when every Gaussian underflows (NOTES.md): far from all centres, the nearest
set takes the whole weight instead of 0/0.

On a full rule grid, product inference is separable: the normalised firing strength of rule
(j1, j2) is the product of each input's normalised memberships, so the grid never needs the
product of un-normalised memberships.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

Array = jax.Array


def gaussian_log_membership(x: Array, centres: Array, widths: Array) -> Array:
    """log mu_j(x) = -(x - c_j)^2 / (2 sigma_j^2) for each set j (last axis).

    x is first clipped to 1000 widths beyond the outermost centres: the same set stays the
    nearest, and the squares cannot overflow to -inf for huge (or inf) inputs.
    """
    reach = 1e3 * jnp.max(widths, axis=-1, keepdims=True)
    lo = jnp.min(centres, axis=-1, keepdims=True) - reach
    hi = jnp.max(centres, axis=-1, keepdims=True) + reach
    u = (jnp.clip(jnp.asarray(x)[..., None], lo, hi) - centres) / widths
    return -0.5 * u * u


def normalised_memberships(x: Array, centres: Array, widths: Array) -> Array:
    """mu_j(x) / sum_k mu_k(x) for Gaussian sets, computed as a softmax of log-memberships."""
    return jax.nn.softmax(gaussian_log_membership(x, centres, widths), axis=-1)


def grid_firing_strengths(outer_sets: Array, inner_sets: Array) -> Array:
    """Normalised firing strengths of a two-input full rule grid, flattened row-major.

    Rule index is `j_outer * n_inner + j_inner`. Because the product is separable, the
    normalised strength is the product of each input's normalised memberships (eq. 25).
    """
    grid = outer_sets[..., :, None] * inner_sets[..., None, :]
    return grid.reshape(grid.shape[:-2] + (-1,))


def defuzzify(weights: Array, firing: Array) -> Array:
    """Centre-average defuzzifier: sum_j ybar_j * firing_j (eqs 25, 27)."""
    return jnp.sum(weights * firing, axis=-1)


# ------------------------------------------------------------- scalar-wise forms (fast path)
#
# The closed loop calls these on scalars (one per scenario), so that under `vmap` every value is
# one (B,) array and the step is purely elementwise over the batch (no tiny (B, 3, 9) arrays).
# They compute the same quantities as the array forms above, up to float rounding.


def membership_scalars(x: Array, centres: Array, widths: Array) -> tuple[Array, ...]:
    """Normalised Gaussian memberships of a scalar x as a tuple, one entry per set (eq. 25).

    The same softmax of log-memberships as `normalised_memberships`, with the largest term's
    exponential (exactly 1) never computed when there are 3 sets: 2 exponentials instead of 3.
    """
    n = centres.shape[-1]
    h = 0.5 / (widths * widths)
    logs = [-((x - centres[..., j]) ** 2) * h[..., j] for j in range(n)]
    if n == 3:
        return _softmax3(*logs)
    m = jax.lax.stop_gradient(functools.reduce(jnp.maximum, logs))
    e = [jnp.exp(lj - m) for lj in logs]
    inv = 1.0 / functools.reduce(jnp.add, e)
    return tuple(ej * inv for ej in e)


def _softmax3(l0: Array, l1: Array, l2: Array) -> tuple[Array, Array, Array]:
    """softmax of three logits with two exponentials: the largest term is exp(0) = 1."""
    k0 = (l0 >= l1) & (l0 >= l2)
    k2 = ~k0 & (l2 > l1)
    k1 = ~k0 & ~k2
    m = jnp.where(k0, l0, jnp.where(k2, l2, l1))  # the max, differentiable through the select
    ea = jnp.exp(jnp.where(k0, l1, l0) - m)  # the first of the other two
    eb = jnp.exp(jnp.where(k2, l1, l2) - m)  # the second of the other two
    inv = 1.0 / (1.0 + ea + eb)
    one = jnp.ones_like(ea)
    return (
        jnp.where(k0, one, ea) * inv,
        jnp.where(k0, ea, jnp.where(k1, one, eb)) * inv,
        jnp.where(k2, one, eb) * inv,
    )
