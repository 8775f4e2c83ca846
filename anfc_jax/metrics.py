"""Tracking metrics, reduced inside the scan so memory is O(batch), not O(batch x steps).

Position error (m): distance in the x1-x2 plane between the tip and its desired point.
Force error (N): f_e - f_d, on the true (not measured) signals. Both are accumulated over the
window t >= transient. A rollout is *diverged* at the first step whose state is non-finite or runs
away (see `plant.RUNAWAY`); from then on its state is frozen and its error metrics are +inf, so a
sweep's quantiles and rankings treat it as the worst case and no NaN spreads.

A rollout *meets a spec* (a sweep's or a falsify search's ``[success]`` table, `anfc tune`'s
thresholds) when it did not diverge and every bounded metric is below its bound: `meets_spec`
is that definition, which every tool uses.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import pytree_dataclass

Array = jax.Array

METRIC_NAMES = (
    "rms_position_error",
    "max_position_error",
    "rms_force_error",
    "max_force_error",
    "contact_loss_fraction",
    "peak_torque",
    "diverged",
    "divergence_time",
)


@pytree_dataclass
class MetricsAccumulator:
    """Running sums over the evaluation window (see module docstring for units)."""

    sum_pos_sq: Array
    max_pos: Array
    sum_force_sq: Array
    max_force: Array
    n_window: Array
    n_contact_lost: Array
    peak_torque: Array
    alive: Array
    divergence_time: Array


def init_metrics(dtype: jnp.dtype) -> MetricsAccumulator:
    """Empty accumulator; divergence_time is +inf until a divergence is seen."""
    z = jnp.zeros((), dtype)
    return MetricsAccumulator(z, z, z, z, z, z, z, jnp.array(True), jnp.array(jnp.inf, dtype))


def update_metrics(
    acc: MetricsAccumulator,
    t: Array,
    transient: Array,
    pos_err: Array,
    force_err: Array,
    in_contact: Array,
    tau_abs_max: Array,
    ok: Array,
) -> MetricsAccumulator:
    """Add one step; a step at which the rollout diverges (ok False) is not counted."""
    alive = acc.alive & ok
    counted = alive & (t >= transient)
    w = counted.astype(pos_err.dtype)
    return MetricsAccumulator(
        sum_pos_sq=acc.sum_pos_sq + w * pos_err**2,
        max_pos=jnp.where(counted, jnp.maximum(acc.max_pos, pos_err), acc.max_pos),
        sum_force_sq=acc.sum_force_sq + w * force_err**2,
        max_force=jnp.where(counted, jnp.maximum(acc.max_force, jnp.abs(force_err)), acc.max_force),
        n_window=acc.n_window + w,
        n_contact_lost=acc.n_contact_lost + w * (1.0 - in_contact.astype(pos_err.dtype)),
        peak_torque=jnp.where(alive, jnp.maximum(acc.peak_torque, tau_abs_max), acc.peak_torque),
        alive=alive,
        divergence_time=jnp.where(acc.alive & ~ok, t, acc.divergence_time),
    )


def finalize_metrics(acc: MetricsAccumulator) -> dict[str, Array]:
    """The metrics dict: errors are +inf for a diverged rollout (flagged by `diverged`)."""
    n = jnp.maximum(acc.n_window, 1.0)
    inf = jnp.asarray(jnp.inf, acc.sum_pos_sq.dtype)

    def guard(v: Array) -> Array:
        return jnp.where(acc.alive, v, inf)

    return {
        "rms_position_error": guard(jnp.sqrt(acc.sum_pos_sq / n)),
        "max_position_error": guard(acc.max_pos),
        "rms_force_error": guard(jnp.sqrt(acc.sum_force_sq / n)),
        "max_force_error": guard(acc.max_force),
        "contact_loss_fraction": acc.n_contact_lost / n,
        "peak_torque": acc.peak_torque,
        "diverged": ~acc.alive,
        "divergence_time": acc.divergence_time,
    }


def meets_spec(metrics: Mapping[str, Any], bounds: Mapping[str, float]) -> np.ndarray:
    """Which rollouts succeed: not diverged, and every metric named in `bounds` below its bound.

    A diverged rollout fails whatever its metrics; a metric equal to its bound, or NaN, fails.

    Args:
      metrics: ``diverged`` and the bounded metrics by name (`METRIC_NAMES`), as arrays of
        one shape: `finalize_metrics`' dict, a sweep's results table or a pandas DataFrame.
      bounds: metric name -> upper bound (metric units), e.g. a sweep's ``[success]`` table.

    Returns:
      A bool numpy array of the metrics' shape (a 0-d array for one rollout).
    """
    ok = ~np.asarray(metrics["diverged"], bool)
    for m, bound in bounds.items():
        ok = ok & (np.asarray(metrics[m], np.float64) < bound)
    return ok
