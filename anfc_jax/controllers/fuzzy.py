"""Fuzzy inference layer: Gaussian memberships, product rule grids, centre-average defuzzifier.

Implements eqs (24)-(29). With singleton fuzzification, product inference and the centre-average
defuzzifier, a rule base's output is `weights . firing`, where `firing` are the normalised firing
strengths (eqs 25, 27, 29). Normalisation is done in log space (a softmax of log-memberships),
so it stays finite when every Gaussian underflows (docs/model.md): far from all centres, the nearest
set takes the whole weight instead of 0/0.

On a full rule grid, product inference is separable: the normalised firing strength of rule
(j1, j2) is the product of each input's normalised memberships, so the grid never needs the
product of un-normalised memberships.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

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


# ------------------------------------------------------------- scalar-wise form (fast path)
#
# The closed loop calls this on scalars (one per scenario, or one (B,) array for a stacked
# batch), so that the step is purely elementwise over the batch (no tiny (B, 3, 9) arrays). It
# computes the same as `normalised_memberships`, up to float rounding.


class ScalarSets(NamedTuple):
    """Gaussian sets prepared for `memberships_of_scalar` (the first axis runs over the sets):
    centres, scales 1 / (2 sigma^2), and the clip range of `gaussian_log_membership`."""

    centres: Array
    scales: Array
    lo: Array
    hi: Array


def scalar_sets(centres: Array, widths: Array) -> ScalarSets:
    """`ScalarSets` of sets along the last axis of `centres`, `widths` (computed once per
    rollout: the divisions and reductions stay out of the time loop)."""
    centres, widths = jnp.asarray(centres), jnp.asarray(widths)
    reach = 1e3 * jnp.max(widths, axis=-1)
    lo, hi = jnp.min(centres, axis=-1) - reach, jnp.max(centres, axis=-1) + reach
    return ScalarSets(jnp.moveaxis(centres, -1, 0), jnp.moveaxis(0.5 / widths**2, -1, 0), lo, hi)


def membership_terms(x: Array, sets: ScalarSets) -> tuple[tuple[Array, ...], Array]:
    """(e, inv): the Gaussian memberships of a scalar x relative to the largest, e_j =
    mu_j(x) / max_k mu_k(x), and their normaliser inv = 1 / sum_j e_j, so that the normalised
    membership of eq. (25) is e_j * inv (the softmax of the log-memberships, x clipped as in
    `gaussian_log_membership`). The normalisation is left to the caller so that a rule grid
    multiplies it in once, not per rule."""
    x = jnp.clip(x, sets.lo, sets.hi)
    logs = [-((x - sets.centres[j]) ** 2) * sets.scales[j] for j in range(sets.centres.shape[0])]
    shift = jax.lax.stop_gradient(functools.reduce(jnp.maximum, logs))  # softmax is shift-free
    e = tuple(jnp.exp(log - shift) for log in logs)
    return e, 1.0 / sum(e)
