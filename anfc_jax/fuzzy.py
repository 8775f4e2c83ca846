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

import jax
import jax.numpy as jnp

from anfc_jax import fastmath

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


def gaussian_scale(widths: Array) -> Array:
    """1 / (2 sigma^2) for each set (last axis): log mu_j(x) = -(x - c_j)^2 * scale_j."""
    widths = jnp.asarray(widths)
    return 0.5 / (widths * widths)


def clip_range(centres: Array, widths: Array) -> tuple[Array, Array]:
    """The interval `gaussian_log_membership` clips its input to (last axis: the sets)."""
    reach = 1e3 * jnp.max(widths, axis=-1)
    return jnp.min(centres, axis=-1) - reach, jnp.max(centres, axis=-1) + reach


def membership_terms(
    x: Array,
    centres: tuple[Array, ...],
    scales: tuple[Array, ...],
    lo: Array,
    hi: Array,
    shift: Array | None = None,
) -> tuple[tuple[Array, ...], Array]:
    """Un-normalised Gaussian memberships of a scalar x and their normaliser (eq. 25).

    Returns (e, inv) with e_j = mu_j(x) / mu_max(x) and inv = 1 / sum_j e_j, so that the
    normalised membership is e_j * inv: the softmax of log-memberships of
    `normalised_memberships`, in scalars. `centres` and `scales` (see `gaussian_scale`) are
    tuples of scalars, one per set; x is clipped to [lo, hi] (see `clip_range`). `shift`, if
    given, is `log_membership_max` of the same x (computed once by the caller).
    """
    logs = log_memberships(x, centres, scales, lo, hi)
    m = fastmath.tree_reduce(fastmath.fast_max, logs) if shift is None else shift
    m = jax.lax.stop_gradient(m)  # the softmax does not depend on the shift
    e = tuple(jnp.exp(lj - m) for lj in logs)
    return e, 1.0 / fastmath.tree_reduce(jnp.add, e)


def log_memberships(
    x: Array, centres: tuple[Array, ...], scales: tuple[Array, ...], lo: Array, hi: Array
) -> list[Array]:
    """log mu_j(x) for a scalar x clipped to [lo, hi], one entry per set."""
    x = fastmath.select(x < lo, lo, fastmath.select(x > hi, hi, x))  # clip; NaN stays NaN
    return [-((x - c) ** 2) * h for c, h in zip(centres, scales, strict=True)]


def log_membership_max(
    x: Array, centres: tuple[Array, ...], scales: tuple[Array, ...], lo: Array, hi: Array
) -> Array:
    """max_j log mu_j(x): the shift that keeps the normalisation finite."""
    return fastmath.tree_reduce(fastmath.fast_max, log_memberships(x, centres, scales, lo, hi))


def membership_scalars(
    x: Array, centres: tuple[Array, ...], scales: tuple[Array, ...], lo: Array, hi: Array
) -> tuple[Array, ...]:
    """Normalised Gaussian memberships of a scalar x, one entry per set (eq. 25)."""
    e, inv = membership_terms(x, centres, scales, lo, hi)
    return tuple(ej * inv for ej in e)
