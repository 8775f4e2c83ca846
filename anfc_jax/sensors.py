"""Real sensors: joint encoders, estimated joint rates, a force sensor with bias, lag and delay.

`SensorModel` (the field ``sensors`` of `anfc_jax.scenario.Scenario`) describes what lies
between the plant and the controller besides the Gaussian noise of `anfc_jax.noise` (which
stays as it is, added last):

- joint **encoders** of `encoder_counts` counts per revolution: each angle is read as the
  nearest count, q_enc = delta round(q / delta), delta = 2 pi / counts (rad); inf = ideal;
- joint **rates** from the measured angles instead of the true ones (`rate_estimator`, static):
  ``"true"`` (the plant's rates, the paper's assumption), ``"finite_difference"`` (backward
  difference (q_k - q_{k-1}) / dt_c, then a first-order low-pass of time constant
  `rate_time_constant`, s; 0 = the raw difference) or ``"alpha_beta"`` (predict q + dt_c v,
  correct with the residual r: q += alpha r, v += beta r / dt_c); they run at the control rate
  (dt_c = the control period, `anfc_jax.actuators.ActuatorModel.control_period_steps` steps);
- a **force sensor** with a constant `force_bias` (N), a first-order low-pass of time constant
  `force_time_constant` (s; exact discretisation, y += (1 - exp(-dt / T)) (f - y)) and a delay
  of `force_delay_steps` whole physics steps;
- a **sensing delay** of `delay_steps` whole physics steps on every channel (angles, rates,
  force; the force's total delay is force_delay_steps + delay_steps).

The kinds and the step counts are static (part of the compiled program); the continuous fields
are array leaves, so a sweep can vary them and `grad` reaches them. An option whose fields are
at their "off" value (infinite counts, zero bias, zero time constant) adds nothing to the
compiled program: which options are on (`SensorModel.active`) is derived from the concrete
values at construction (a traced value counts as on); `enable` switches options on regardless
(e.g. for a gradient at a zero bias). Filters and delay lines start in the steady state of the
initial reading (the arm at rest before t = 0).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import as_array_fields, concrete, pytree_dataclass, static_field
from anfc_jax.validate import check_number_fields, check_options, check_range, check_steps

Array = jax.Array
Vec3 = tuple[Array, Array, Array]

RATE_ESTIMATORS = ("true", "finite_difference", "alpha_beta")
SENSOR_OPTIONS = ("encoders", "force_bias", "force_filter")
MAX_DELAY_STEPS = 1000


def is_on(value: Any, off: float) -> bool:
    """Whether a field differs from its "off" value anywhere (True for a traced value)."""
    a = concrete(value)
    return True if a is None else bool(np.any(a != off))


def set_active(obj: Any, derived: dict[str, bool]) -> None:
    """Store the union of `enable` and the derived options in the static field `active`."""
    on = set(obj.enable) | {n for n, v in derived.items() if v}
    object.__setattr__(obj, "active", tuple(sorted(on)))


@pytree_dataclass
class SensorModel:
    """What the sensors report (see the module docstring).

    Attributes:
      encoder_counts: encoder resolution, counts per revolution (inf: exact angles).
      rate_estimator: "true", "finite_difference" or "alpha_beta" (static).
      rate_time_constant: low-pass after the finite difference (s; 0: none).
      alpha, beta: the alpha-beta filter's gains (dimensionless; 0 < alpha <= 1 and
        0 < beta < 2, inside its stability region beta < 4 - 2 alpha; the default is near
        critical damping, beta = 2 - alpha - 2 sqrt(1 - alpha)).
      force_bias: constant offset of the force reading (N).
      force_time_constant: the force sensor's first-order lag (s; 0: none).
      force_delay_steps: the force sensor's delay (whole physics steps, static).
      delay_steps: the delay of every sensor channel (whole physics steps, static).
      enable: options switched on whatever their values (subset of `SENSOR_OPTIONS`, static).
      active: the options that are on (derived, static).
    """

    encoder_counts: Array = math.inf
    rate_estimator: str = static_field("true")
    rate_time_constant: Array = 5.0e-3
    alpha: Array = 0.25
    beta: Array = 0.018
    force_bias: Array = 0.0
    force_time_constant: Array = 0.0
    force_delay_steps: int = static_field(0)
    delay_steps: int = static_field(0)
    enable: tuple[str, ...] = static_field(())
    active: tuple[str, ...] = dataclasses.field(default=(), init=False, metadata={"static": True})

    def __post_init__(self) -> None:
        own = "SensorModel"
        check_number_fields(own, self)
        as_array_fields(self)
        if self.rate_estimator not in RATE_ESTIMATORS:
            raise ValueError(
                f"{own}.rate_estimator = {self.rate_estimator!r} is unknown: allowed "
                f"{', '.join(RATE_ESTIMATORS)}"
            )
        check_range(own, "encoder_counts", self.encoder_counts, 16.0, off=True)
        counts = concrete(self.encoder_counts)
        fractional = None if counts is None else np.isfinite(counts) & (counts != np.round(counts))
        if fractional is not None and np.any(fractional):
            raise ValueError(
                f"{own}.encoder_counts = {np.ravel(counts[fractional])[0]:g} is out of range: "
                "allowed a whole number of counts per revolution >= 16, or inf"
            )
        check_range(own, "rate_time_constant", self.rate_time_constant, 0.0, 1.0)
        check_range(own, "alpha", self.alpha, 0.0, 1.0, lo_open=True)
        check_range(own, "beta", self.beta, 0.0, 2.0, lo_open=True, hi_open=True)
        check_range(own, "force_bias", self.force_bias, -1e4, 1e4)
        check_range(own, "force_time_constant", self.force_time_constant, 0.0, 10.0)
        check_steps(own, "force_delay_steps", self.force_delay_steps, 0, MAX_DELAY_STEPS)
        check_steps(own, "delay_steps", self.delay_steps, 0, MAX_DELAY_STEPS)
        object.__setattr__(self, "enable", check_options(own, self.enable, SENSOR_OPTIONS))
        set_active(self, {
            "encoders": is_on(self.encoder_counts, math.inf),
            "force_bias": is_on(self.force_bias, 0.0),
            "force_filter": is_on(self.force_time_constant, 0.0),
        })  # fmt: skip

    @property
    def ideal(self) -> bool:
        """True when the sensors are the paper's: exact angles and rates, no lag, no delay."""
        return not self.active and self.rate_estimator == "true" and not self.delays

    @property
    def delays(self) -> bool:
        """Whether any channel is delayed."""
        return self.delay_steps > 0 or self.force_delay_steps > 0


# ------------------------------------------------------------------------- building blocks


def quantize(q: Array, counts: Array) -> Array:
    """An encoder's reading of angle q (rad): the nearest of `counts` counts per revolution;
    infinite counts read q exactly."""
    exact = jnp.isinf(counts)
    delta = 2.0 * np.pi / jnp.where(exact, 1.0, counts)
    return jnp.where(exact, q, delta * jnp.round(q / delta))


def lowpass_gain(dt: Array, time_constant: Array) -> Array:
    """1 - exp(-dt / T): the exact first-order step of a held input over dt (s); T = 0 -> 1."""
    return -jnp.expm1(-dt / time_constant)


def lowpass(y: Array, u: Array, gain: Array) -> Array:
    """One step of the first-order low-pass y += gain (u - y)."""
    return y + gain * (u - y)


def delay_line_init(value: Any, steps: int) -> tuple:
    """A delay line of `steps` whole steps filled with `value` (a pytree of arrays): a ring
    buffer (each leaf stacked `steps` deep) and its int32 read/write slot; () is no delay."""
    if not steps:
        return ()
    buffer = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (steps, *jnp.shape(v))), value)
    return buffer, jnp.zeros((), jnp.int32)


def delay_line(line: tuple, value: Any) -> tuple[Any, tuple]:
    """One step of a delay line (`delay_line_init`): (the value pushed len(line) steps ago,
    the new line). The slot holds the oldest value: it is read, then overwritten with `value`,
    and the slot moves on, so each step costs one read and one write whatever the delay."""
    if not line:
        return value, line
    buffer, slot = line
    steps = jax.tree_util.tree_leaves(buffer)[0].shape[0]
    out = jax.tree_util.tree_map(lambda b: jax.lax.dynamic_index_in_dim(b, slot, 0, False), buffer)
    buffer = jax.tree_util.tree_map(
        lambda b, v: jax.lax.dynamic_update_index_in_dim(b, jnp.asarray(v, b.dtype), slot, 0),
        buffer,
        value,
    )
    return out, (buffer, jnp.where(slot + 1 == steps, 0, slot + 1).astype(jnp.int32))


def rate_init(model: SensorModel, q: Vec3) -> tuple:
    """The rate estimator's state at rest at measured angles q: (angles, rates) per joint."""
    if model.rate_estimator == "true":
        return ()
    z = tuple(jnp.zeros_like(a) for a in q)
    return (tuple(q), z)


def rate_step(model: SensorModel, state: tuple, q: Vec3, qd_true: Vec3, dt: Array
              ) -> tuple[Vec3, tuple]:  # fmt: skip
    """The joint rates (rad/s) the controller gets from measured angles q (rad) at control step
    dt (s), and the estimator's new state; "true" passes `qd_true` through."""
    if model.rate_estimator == "true":
        return qd_true, state
    prev, v = state
    if model.rate_estimator == "finite_difference":
        g = lowpass_gain(dt, model.rate_time_constant)
        v_new = tuple(lowpass(v[j], (q[j] - prev[j]) / dt, g) for j in range(3))
        return v_new, (tuple(q), v_new)
    # alpha-beta: predict, then correct with the residual
    pred = tuple(prev[j] + dt * v[j] for j in range(3))
    r = tuple(q[j] - pred[j] for j in range(3))
    x_new = tuple(pred[j] + model.alpha * r[j] for j in range(3))
    v_new = tuple(v[j] + model.beta / dt * r[j] for j in range(3))
    return v_new, (x_new, v_new)


# ---------------------------------------------------------------------- the sensor chain


def init_state(model: SensorModel, q: Vec3, qd: Vec3, f_e: Array) -> dict[str, Any]:
    """The physics-rate sensor state at rest with true reading (q, qd, f_e): the force filter
    and the delay lines, filled with the initial values; empty entries are left out."""
    state: dict[str, Any] = {}
    if "force_filter" in model.active:
        state["f_lp"] = f_e
    if model.delay_steps:
        state["q_buf"] = delay_line_init(tuple(q), model.delay_steps)
        if model.rate_estimator == "true":
            state["qd_buf"] = delay_line_init(tuple(qd), model.delay_steps)
    n_f = model.delay_steps + model.force_delay_steps
    if n_f:
        state["f_buf"] = delay_line_init(f_e, n_f)
    return state


def physics_read(model: SensorModel, state: dict[str, Any], q: Vec3, qd: Vec3, f_e: Array,
                 dt: Array) -> tuple[tuple[Vec3, Vec3, Array], dict[str, Any]]:  # fmt: skip
    """One physics step of the sensors: the force low-pass and the delay lines. Returns the
    (delayed) angles (rad), true rates (rad/s) and filtered force (N), and the new state."""
    new = dict(state)
    f = f_e
    if "force_filter" in model.active:
        f = lowpass(state["f_lp"], f_e, lowpass_gain(dt, model.force_time_constant))
        new["f_lp"] = f
    if "q_buf" in state:
        q, new["q_buf"] = delay_line(state["q_buf"], tuple(q))
    if "qd_buf" in state:
        qd, new["qd_buf"] = delay_line(state["qd_buf"], tuple(qd))
    if "f_buf" in state:
        f, new["f_buf"] = delay_line(state["f_buf"], f)
    return (q, qd, f), new


def digitize(model: SensorModel, q: Vec3, f: Array) -> tuple[Vec3, Array]:
    """The encoders' angles (rad) and the biased force (N), before noise."""
    if "encoders" in model.active:
        q = tuple(quantize(a, model.encoder_counts) for a in q)
    if "force_bias" in model.active:
        f = f + model.force_bias
    return q, f
