"""The closed loop of `anfc_jax.sim.rollout`, cut into segments for affordable gradients.

`sim.rollout` owns one flat `lax.scan`; reverse mode through it stores every step's residuals,
O(T) memory. Here the same step (built from the simulator's public pieces: `initial_state`,
`contact`, `integrate`, the controller's `step`, `circle_reference`, `update_metrics`) runs as an
outer scan over segments of an inner scan, and the gradient mode chooses what is stored:
- ``remat="none"``: everything (as `sim.rollout`);
- ``remat="step"``: `jax.checkpoint` on the step, so only the per-step carry is stored;
- ``remat="segment"``: `jax.checkpoint` on each segment of S steps, so only the carry at
  segment boundaries is stored and one segment is recomputed at a time: O(T / S + S) memory
  (the last segment is padded with steps that change nothing);
- ``truncate=True``: the plant and controller state are cut from the gradient at segment
  boundaries (truncated backpropagation through time); the metric sums still carry it.

It also accumulates the loss terms (`LOSS_TERMS`), the only outputs that carry a gradient: the
mean squared position (m^2) and force (N^2) errors, summed as squares (the metrics' sqrt has an
infinite derivative at zero error), the mean squared joint torque (N^2 m^2) and the mean squared
contact gap (k_e max(0, x3))^2 (N^2), a smooth stand-in for contact loss (the normal force is
exactly 0 off the surface, so it has no gradient there; the gap does). The metrics equal
`sim.rollout`'s whatever the remat (tested): a variant of the same model, not a second one.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from anfc_jax.controllers import CONTROLLERS, Measurement
from anfc_jax.metrics import finalize_metrics, init_metrics, update_metrics
from anfc_jax.reference import circle_reference
from anfc_jax.scenario import Scenario
from anfc_jax.sim import RUNAWAY, contact, initial_state, integrate

Array = jax.Array

REMATS = ("none", "step", "segment")
LOSS_TERMS = (
    "mean_square_position_error",
    "mean_square_force_error",
    "mean_square_torque",
    "mean_square_contact_gap",
)


def _where(c: Array, a: Any, b: Any) -> Any:
    return jax.tree_util.tree_map(lambda x, y: jnp.where(c, x, y), a, b)


def closed_loop_metrics(
    sc: Scenario,
    gains: Any,
    key: Array,
    dt: float,
    transient: float,
    *,
    controller: str,
    n_steps: int,
    integrator: str,
    noisy: bool,
    remat: str = "segment",
    segment_steps: int = 100,
    truncate: bool = False,
) -> dict[str, Array]:
    """Metrics of one closed-loop run (unbatched; vmap it), differentiable w.r.t. the gains.

    Returns `sim.rollout`'s metrics dict plus ``mean_square_position_error`` (m^2),
    ``mean_square_force_error`` (N^2), ``mean_square_torque`` (N^2 m^2) and
    ``mean_square_contact_gap`` (N^2), each a mean over the steps with t >= transient before any
    divergence (finite even when the run diverged: check ``diverged``).
    """
    if remat not in REMATS:
        raise ValueError(f"remat {remat!r} is unknown: allowed {', '.join(REMATS)}")
    if segment_steps < 1:
        raise ValueError(f"segment_steps = {segment_steps} is out of range: allowed >= 1")
    ctrl = CONTROLLERS[controller]
    dtype = jnp.asarray(sc.radius).dtype
    zero = jnp.zeros((), dtype)

    def body(carry, i):
        plant, cstate, acc, extra = carry
        t = i.astype(dtype) * dt
        arm_t, surf_t = sc.plant_at(t)
        _, x, _, f_e, _ = contact(arm_t, surf_t, plant.q, plant.qd)
        if noisy:
            n = jax.random.normal(jax.random.fold_in(key, i), (4,), dtype)
            sq = sc.noise * sc.angle_noise_scale
            q_meas = tuple(plant.q[j] + sq * n[j] for j in range(3))
            f_meas = f_e + sc.noise * sc.force * n[3]
        else:
            q_meas, f_meas = plant.q, f_e
        meas = Measurement(q=q_meas, qd=plant.qd, f_e=f_meas)
        ref = circle_reference(t, sc.radius, sc.angular_speed, sc.ramp_time, sc.force)
        cmd, cstate_new = ctrl.step(cstate, meas, ref, gains, dt)
        plant_new = integrate(integrator, arm_t, surf_t, plant, cmd.tau, dt)

        tau_max = jnp.maximum(
            jnp.maximum(jnp.abs(cmd.tau[0]), jnp.abs(cmd.tau[1])), jnp.abs(cmd.tau[2])
        )
        leaves = jax.tree_util.tree_leaves((plant_new, cstate_new))
        finite = functools.reduce(jnp.logical_and, [jnp.all(jnp.isfinite(a)) for a in leaves])
        rate = functools.reduce(jnp.maximum, [jnp.abs(a) for a in plant_new.qd])
        ok = (
            finite
            & (rate < RUNAWAY["joint_rate"])
            & (-x[2] < RUNAWAY["penetration"])
            & (tau_max < RUNAWAY["torque"])
        )
        keep = ok & acc.alive
        plant_next = _where(keep, plant_new, plant)
        cstate_next = _where(keep, cstate_new, cstate)

        pos_sq = (x[0] - ref.x_d[0]) ** 2 + (x[1] - ref.x_d[1]) ** 2
        force_err = f_e - ref.f_d
        # the metrics get no gradient: sqrt(pos_sq) has an infinite derivative at 0 error
        acc_new = update_metrics(
            acc,
            t,
            transient,
            jax.lax.stop_gradient(jnp.sqrt(pos_sq)),
            jax.lax.stop_gradient(force_err),
            f_e > 0,
            tau_max,
            ok,
        )
        # the loss sums, over the same window; `where`, not a product, so that a diverged
        # step's non-finite values never reach them
        counted = acc_new.alive & (t >= transient)
        tau_sq = cmd.tau[0] ** 2 + cmd.tau[1] ** 2 + cmd.tau[2] ** 2
        gap = surf_t.stiffness * jnp.maximum(x[2], 0.0)
        terms = (pos_sq, force_err * force_err, tau_sq, gap * gap)
        extra_new = tuple(
            e + jnp.where(counted, v, zero) for e, v in zip(extra, terms, strict=True)
        )
        return (plant_next, cstate_next, acc_new, extra_new), None

    def padded(carry, i):
        # steps past n_steps (padding of the last segment) leave the carry unchanged
        new, _ = body(carry, i)
        return _where(i < n_steps, new, carry), None

    step = jax.checkpoint(padded) if remat == "step" else padded
    seg_len = min(segment_steps, n_steps) if remat == "segment" or truncate else n_steps
    n_seg = -(-n_steps // seg_len)

    def segment(carry, start):
        if truncate:
            plant, cstate, acc, extra = carry
            carry = (jax.lax.stop_gradient(plant), jax.lax.stop_gradient(cstate), acc, extra)
        carry, _ = jax.lax.scan(step, carry, start + jnp.arange(seg_len))
        return carry, None

    if remat == "segment":
        segment = jax.checkpoint(segment)
    carry = (initial_state(sc), ctrl.init(sc.arm, gains), init_metrics(dtype), (zero,) * 4)
    carry, _ = jax.lax.scan(segment, carry, jnp.arange(n_seg) * seg_len)
    _, _, acc, extra = carry
    n = jnp.maximum(acc.n_window, 1.0)
    out = finalize_metrics(acc)
    for name, total in zip(LOSS_TERMS, extra, strict=True):
        out[name] = total / n
    return out
