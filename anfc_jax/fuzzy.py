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


# ------------------------------------------------------------- scalar-wise form (fast path)
#
# The closed loop calls this on scalars (one per scenario, or one (B,) array for a stacked
# batch), so that the step is purely elementwise over the batch (no tiny (B, 3, 9) arrays). It
# computes the same as `normalised_memberships`, up to float rounding.


def memberships_of_scalar(x: Array, centres: Array, widths: Array) -> tuple[Array, ...]:
    """Normalised Gaussian memberships of a scalar x (eq. 25), one per set (the first axis of
    `centres`, `widths`; a trailing batch axis is elementwise): the softmax of the
    log-memberships, x clipped as in `gaussian_log_membership`."""
    c, w = [centres[j] for j in range(centres.shape[0])], [widths[j] for j in range(len(centres))]
    reach = 1e3 * functools.reduce(jnp.maximum, w)
    x = jnp.clip(
        x, functools.reduce(jnp.minimum, c) - reach, functools.reduce(jnp.maximum, c) + reach
    )
    logs = [-0.5 * ((x - c_j) / w_j) ** 2 for c_j, w_j in zip(c, w, strict=True)]
    shift = jax.lax.stop_gradient(functools.reduce(jnp.maximum, logs))  # softmax is shift-free
    e = [jnp.exp(log - shift) for log in logs]
    inv = 1.0 / sum(e)
    return tuple(e_j * inv for e_j in e)
