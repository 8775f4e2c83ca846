"""Objectives of the worst-case search: metrics normalised by the spec, and the spec margin.

For a spec ``[success]`` of bounds b_k on metrics m_k (a plant meets it if it does not diverge
and m_k < b_k for every k), each metric is normalised as n_k = m_k / b_k (1 at the threshold).
The search *minimises* a margin rho (positive: the plant meets the spec; negative: it violates
it; the robustness value of the falsification literature):

- ``objective = "log_margin"`` (default): rho = min(min_k -log n_k, d), scale-free: a plant at
  half the bound scores log 2, one at ten times the bound -log 10;
- ``objective = "margin"``: rho = min(min_k (1 - n_k), d), linear in the metrics;

with n_k clipped to [1 / cap, cap] (``cap`` in ``[falsify]``, default 1000) so that the value is
finite, and d = log(tau_runaway / peak torque) the *divergence proximity*: positive while the
peak torque stays below the runaway limit `anfc_jax.plant.RUNAWAY` (1e5 N m), falling smoothly to
0 as the torque grows towards it, so a gradient points towards divergence before it happens.

A diverged plant is the worst violation: rho = -(V + 1 + (1 - t_div / T)) with V the value of
the largest clipped violation (log cap, or cap - 1), so it lies below every plant that does not
diverge, and lower the earlier it diverges (t_div the divergence time, T the horizon). Its
gradient is zero (the state is frozen from the divergence on).

Gradients: rms_position_error and rms_force_error are taken as sqrt of the differentiable loss
terms of `anfc_jax.loop.rollout` (``loss_terms=True``), peak_torque directly; max_*_error and
contact_loss_fraction carry no gradient (stopped or indicator functions), so a spec on them is
searched black-box only. Which scenario fields are searched by gradient: see
`anfc_jax.falsify.box.BLACK_BOX_FIELDS`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax.plant import RUNAWAY

OBJECTIVES = ("log_margin", "margin")
# Spec metrics whose normalised value carries a gradient w.r.t. the plant.
GRADIENT_METRICS = ("rms_position_error", "rms_force_error", "peak_torque")
_RMS_FROM_LOSS = {
    "rms_position_error": "mean_square_position_error",
    "rms_force_error": "mean_square_force_error",
}


@dataclasses.dataclass(frozen=True)
class Spec:
    """The spec and the objective's settings (hashable: a static argument of compiled calls).

    Attributes:
      bounds: (metric, upper bound) pairs, as in a sweep's ``[success]`` (metric units).
      objective: one of `OBJECTIVES`. cap: the clip of normalised metrics (dimensionless).
      horizon: the simulated time T (s), for the divergence-time term.
    """

    bounds: tuple[tuple[str, float], ...]
    objective: str = "log_margin"
    cap: float = 1000.0
    horizon: float = 1.0

    @property
    def diverged_floor(self) -> float:
        """V: the largest clipped violation; diverged plants score below -(V + 1)."""
        return math.log(self.cap) if self.objective == "log_margin" else self.cap - 1.0


def _component(n: Any, spec: Spec, xp: Any) -> Any:
    n = xp.clip(n, 1.0 / spec.cap, spec.cap)
    return -xp.log(n) if spec.objective == "log_margin" else 1.0 - n


def spec_margin(metrics: dict[str, Any], spec: Spec, *, differentiable: bool = False) -> Any:
    """rho of a batch (or one plant) of metrics (see module docstring).

    Args:
      metrics: `anfc_jax.loop.rollout`'s metrics (numpy arrays, or JAX arrays inside a traced
        function); with ``differentiable=True`` also its loss terms, from which the RMS errors
        are taken so that gradients flow.
      spec: the spec.

    Returns:
      rho, same shape as the metrics (dimensionless).
    """
    on_host = isinstance(metrics["peak_torque"], np.ndarray | np.generic | float)
    xp = np if on_host and not differentiable else jnp
    parts = []
    for name, bound in spec.bounds:
        if differentiable and name in _RMS_FROM_LOSS:
            m = xp.sqrt(metrics[_RMS_FROM_LOSS[name]] + 1e-30)
        else:
            m = metrics[name]
        m = xp.where(xp.isfinite(m), m, spec.cap * bound)
        parts.append(_component(m / bound, spec, xp))
    peak = xp.maximum(metrics["peak_torque"], 1e-30)
    parts.append(xp.log(RUNAWAY["torque"] / peak))
    rho = parts[0]
    for p in parts[1:]:
        rho = xp.minimum(rho, p)
    t_div = xp.where(xp.isfinite(metrics["divergence_time"]), metrics["divergence_time"], 0.0)
    early = 1.0 - xp.clip(t_div / spec.horizon, 0.0, 1.0)
    dead = -(spec.diverged_floor + 1.0 + early)
    if differentiable:
        dead = jax.lax.stop_gradient(dead)
    return xp.where(metrics["diverged"], dead, rho)


def normalised(metrics: dict[str, Any], spec: Spec) -> dict[str, np.ndarray]:
    """n_k = m_k / b_k for every spec metric (numpy; +inf for a diverged plant)."""
    return {
        f"n_{name}": np.asarray(metrics[name], np.float64) / bound for name, bound in spec.bounds
    }
