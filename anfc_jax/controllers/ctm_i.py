"""Computed torque with integral action (the fair version of the paper's baseline).

The literal baseline `controllers.ctm` (computed torque, the model-based partitioning of
Craig, *Introduction to Robotics*; in Cartesian form Khatib 1987) plus a clamped (anti-windup)
integral term on each channel, the PID form of the same textbook, and on the force channel the
integral force feedback of Siciliano & Villani, *Robot Force Control* (1999). With the hybrid
errors of `ctm`, e_i = x_di - x_i (m, i = 1, 2) and e3 = -(f_d - f_e) / k_nominal (m, the x3
offset that would give f_d; our choice: the force channel integrates this hybrid error, so that
every channel's Ki has the unit 1/s^3 and the same pole-placement meaning):

  z_i = clip(z_i + Ki_i e_i dt, -a_max_i, a_max_i)                 (m/s^2, i = 1, 2, 3)
  a_i = xdd_di + Kd_i (xd_di - xdot_i) + Kp_i e_i + z_i            (i = 1, 2)
  a_3 = Kp_3 e3 - Kd_3 xdot_3 + z_3
  tau = M qdd_ref + C qd + G + D - J^T [0, 0, f_e],  qdd_ref = J^{-1}(a - Jdot qd)

(`ctm.computed_torque`, on the nominal model, J^{-1} damped near the singularities as in
`ctm`). The integral holds its term z (an acceleration) rather than the integrated error, so
the clamp a_max is the integral's authority in m/s^2 and Ki = 0 is the literal `ctm` law (equal
to float32 rounding: XLA fuses the two programs differently). On the exact model each channel's
error obeys e''' + Kd e'' + Kp e' + Ki e = 0 while unclamped: stable (Routh-Hurwitz) for
Ki < Kp Kd; with the defaults (Kp = 400, Kd = 40, Ki = 2000) the poles are about -28 and
-5.8 +- 6.1i (1/s). The integral removes the constant bias the literal baseline keeps, such as
its 4.4 mm lag from the surface friction it does not model.

Assumptions (`knows="nominal model"`): as `ctm`, the whole nominal arm model (M, C, G, joint
friction D) and a nominal stiffness k_nominal; no surface-friction model.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from anfc_jax._pytree import as_array_fields, broadcast_channels, pytree_dataclass
from anfc_jax.arm import DLS_DAMPING, DLS_THRESHOLD, ArmParams
from anfc_jax.controllers.base import Command, Controller, Measurement, Reference, StepContext
from anfc_jax.controllers.ctm import (
    computed_torque,
    hybrid_acceleration,
    hybrid_force_error,
    velocity_error,
)
from anfc_jax.controllers.registry import ControllerKind
from anfc_jax.validate import check_range

Array = jax.Array

# every gain has one value per channel: x1, x2, force
PER_CHANNEL = {"Kp": 3, "Kd": 3, "Ki": 3, "integral_limit": 3}


@pytree_dataclass
class CtmIGains:
    """Computed-torque gains with integral action (module docstring).

    Attributes:
      Kp: proportional gains (1/s^2), Kd: derivative gains (1/s), Ki: integral gains (1/s^3),
        per Cartesian channel (x1, x2, force), shape (3,).
      integral_limit: the clamp a_max of each integral term (m/s^2), shape (3,).
      k_nominal: the surface stiffness the controller assumes (N/m).
      dls_threshold, dls_damping: the Jacobian inverse's damping near the singularities, as in
        `CtmGains` (`arm.DLS_THRESHOLD`, `arm.DLS_DAMPING`; dls_damping = 0: the exact inverse).

    The default preset is `ctm`'s PD (20 rad/s, critically damped) plus Ki = 2000 on every
    channel and a 20 m/s^2 clamp, hand-chosen: on the six paper cases (4 s, the change at 2 s)
    it tracks the nominal plant to 0.44 mm and 0.03 N RMS against `ctm`'s 4.36 mm.
    """

    Kp: Array = (400.0, 400.0, 400.0)
    Kd: Array = (40.0, 40.0, 40.0)
    Ki: Array = (2000.0, 2000.0, 2000.0)
    integral_limit: Array = (20.0, 20.0, 20.0)
    k_nominal: Array = 1.0e4
    dls_threshold: Array = DLS_THRESHOLD
    dls_damping: Array = DLS_DAMPING

    def __post_init__(self) -> None:
        as_array_fields(self)
        broadcast_channels(self, "CtmIGains", PER_CHANNEL)
        for name in ("Kp", "Kd", "Ki", "integral_limit"):
            check_range("CtmIGains", name, getattr(self, name), 0.0, 1e9)
        check_range("CtmIGains", "k_nominal", self.k_nominal, 0.0, 1e9, lo_open=True)
        check_range("CtmIGains", "dls_threshold", self.dls_threshold, 0.0, 1.0, lo_open=True)
        check_range("CtmIGains", "dls_damping", self.dls_damping, 0.0, 1.0)


PRESETS = {"default": CtmIGains}


class CtmIState(NamedTuple):
    """The clamped integral terms z1, z2, z3 (m/s^2), one scalar each ((B,) in a batch)."""

    z1: Array
    z2: Array
    z3: Array


def init(model: ArmParams, gains: CtmIGains) -> CtmIState:
    """Zero integrals."""
    zero = jnp.zeros_like(jnp.asarray(model.l2))
    return CtmIState(z1=zero, z2=zero, z3=zero)


def step(
    flat: CtmIState, meas: Measurement, ref: Reference, gains: CtmIGains, ctx: StepContext
) -> tuple[Command, CtmIState]:
    """One control period (module docstring) on the nominal model; records the velocity error
    as "s" (`ctm.velocity_error`)."""
    model, dt = ctx.model, ctx.dt
    kin, (x1, x2, _), (v1, v2, v3) = ctx.tip
    e = (ref.x_d[0] - x1, ref.x_d[1] - x2, hybrid_force_error(meas, ref, gains))
    # the clamp keeps each z finite for any finite error (anti-windup); NaN passes to tau
    lim = gains.integral_limit
    z = tuple(
        jnp.clip(zi + gains.Ki[i] * e[i] * dt, -lim[i], lim[i])
        for i, zi in enumerate(flat)
    )  # fmt: skip
    a_pd = hybrid_acceleration(meas, ref, gains, x1, x2, v1, v2, v3)
    a = tuple(a_pd[i] + z[i] for i in range(3))
    tau = computed_torque(meas, model, kin, a, gains.dls_threshold, gains.dls_damping)
    return Command(tau=tau, record={"s": velocity_error(ref, v1, v2, v3)}), CtmIState(*z)


CTM_I = ControllerKind(
    name="ctm_i",
    gains_cls=CtmIGains,
    presets=PRESETS,
    controller=Controller(init=init, step=step),
    elementwise=True,
    knows="nominal model",
    summary="computed torque with a clamped integral on each channel (the baseline made fair)",
)
KIND = CTM_I
