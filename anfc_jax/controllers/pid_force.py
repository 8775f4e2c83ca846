"""Hybrid PD position + PI force control with gravity compensation (a rival).

The scheme of the common industrial-arm examples: the hybrid position/force split of Raibert &
Craig (1981) with an explicit force loop of the integral kind (Siciliano & Villani, *Robot Force
Control*, 1999; Volpe & Khosla 1993 on why integral force feedback is the robust choice),
closed through the Jacobian transpose with gravity compensation, as on a torque-controlled arm.
Cartesian force on the tip F (N), tip measured from the measured joint angles and rates:

  tangential (x1, x2):   F_i = Kp_i (x_di - x_i) + Kd_i (xd_di - xdot_i)      (PD, velocity ff)
  normal (x3, up):       e_f = f_d - f_e  (N, measured force)
                         z   = clip(z + Ki e_f dt, -z_max, z_max)             (clamped PI)
                         F_3 = -(f_d + Kf e_f + z) - Kd_3 xdot_3               (ff + PI + damping)
  joints:                tau_c = J(q)^T F + G_nominal(q)                      (eqs 4-5, 7)
  rate limit (optional): tau = clip(tau_c, tau_prev - r dt, tau_prev + r dt)   per joint

The pressing force points down (-x3): with f_e = f_d and z = 0 the arm holds f_d through the
feed-forward alone. The integral is conditional (anti-windup by clamping): z stays in
[-z_max, z_max] N whatever the force error, so a contact loss cannot wind it up beyond z_max.
The first command is never rate limited (the state holds no torque yet); after that
|tau[k+1] - tau[k]| <= r dt on each joint. r = inf (the default) leaves tau_c bit-for-bit (the
clip bounds are -inf, inf); the limiter then costs three selects, six adds and three clips per
step (elementwise, against the hundreds of operations of the step).

Assumptions (`knows="nominal model"`): the nominal link lengths (the Jacobian) and the nominal
gravity vector G (masses, lengths, g) only; no inertia, Coriolis, joint friction or surface
model, and no stiffness estimate. Joint friction is *not*
compensated (our choice: the industrial scheme compensates gravity only; the PD absorbs it).
The force sensor is assumed (the measured f_e); the surface normal is known to be x3.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import (
    as_array_fields,
    broadcast_channels,
    concrete,
    pytree_dataclass,
)
from anfc_jax.arm import ArmParams, gravity_terms, jacobian_transpose_apply
from anfc_jax.controllers.base import Command, Controller, Measurement, Reference, StepContext
from anfc_jax.controllers.registry import ControllerKind
from anfc_jax.validate import check_range

Array = jax.Array

# gains with one value per channel: x1, x2 (Kp); x1, x2, normal (Kd); joints 1-3 (tau_rate_max)
PER_CHANNEL = {"Kp": 2, "Kd": 3, "tau_rate_max": 3}


@pytree_dataclass
class PidForceGains:
    """Hybrid PD position / PI force gains (module docstring).

    Attributes:
      Kp: tangential stiffness along x1, x2 (N/m), shape (2,).
      Kd: damping along x1, x2 and the normal x3 (N s/m), shape (3,).
      Kf: proportional force gain (dimensionless, N per N of force error).
      Ki: integral force gain (1/s: N of command per N s of integrated force error).
      integral_limit: the clamp z_max of the integral term (N).
      tau_rate_max: torque-rate limit per joint (N m/s); inf (the default) is off.

    The default preset is hand-tuned on the six paper cases (4 s, the change at 2 s): the
    tangential loop at about 50 rad/s on the ~1.5 kg effective tip mass, the force loop with a
    small proportional part (force-sensor noise passes through Kf) and an integral time
    (1 + Kf) / Ki = 50 ms. Nominal plant: 1.1 mm RMS (the unmodelled joint and surface friction
    against the PD) and 0.000 N; no case diverges.
    """

    Kp: Array = (4000.0, 4000.0)
    Kd: Array = (200.0, 200.0, 100.0)
    Kf: Array = 0.5
    Ki: Array = 30.0
    integral_limit: Array = 50.0
    tau_rate_max: Array = (np.inf, np.inf, np.inf)

    def __post_init__(self) -> None:
        as_array_fields(self)
        broadcast_channels(self, "PidForceGains", PER_CHANNEL)
        for name in ("Kp", "Kd", "Kf", "Ki", "integral_limit"):
            check_range("PidForceGains", name, getattr(self, name), 0.0, 1e9)
        r = concrete(self.tau_rate_max)  # inf allowed (off), so not check_range
        if r is not None and not np.all(r > 0):  # NaN fails too
            bad = np.ravel(r[~(r > 0)])[0]
            raise ValueError(
                f"PidForceGains.tau_rate_max = {bad:g} is out of range: allowed (0, inf] N m/s "
                "(inf: no limit)"
            )


PRESETS = {"default": PidForceGains}


class PidForceState(NamedTuple):
    """Controller state, one scalar each (a (B,) array in a batch).

    z: the clamped integral term (N); tau1..tau3: the last torque command (N m); started: 0
    before the first command, then 1 (the first command is not rate limited).
    """

    z: Array
    tau1: Array
    tau2: Array
    tau3: Array
    started: Array


def init(model: ArmParams, gains: PidForceGains) -> PidForceState:
    """Zero integral, no torque yet."""
    zero = jnp.zeros_like(jnp.asarray(model.l2))
    return PidForceState(z=zero, tau1=zero, tau2=zero, tau3=zero, started=zero)


def step(
    flat: PidForceState, meas: Measurement, ref: Reference, gains: PidForceGains,
    ctx: StepContext,
) -> tuple[Command, PidForceState]:  # fmt: skip
    """One control period (module docstring) on the nominal model; records the velocity error
    (xd_d1 - xdot_1, xd_d2 - xdot_2, xdot_3) as "s" (m/s)."""
    model, dt = ctx.model, ctx.dt
    kin, (x1, x2, _), (v1, v2, v3) = ctx.tip
    kp, kd = gains.Kp, gains.Kd
    ed = (ref.xd_d[0] - v1, ref.xd_d[1] - v2)
    f1 = kp[0] * (ref.x_d[0] - x1) + kd[0] * ed[0]
    f2 = kp[1] * (ref.x_d[1] - x2) + kd[1] * ed[1]
    e_f = ref.f_d - meas.f_e
    # the clamp keeps z finite for any finite force error (anti-windup); NaN passes to tau
    z = jnp.clip(flat.z + gains.Ki * e_f * dt, -gains.integral_limit, gains.integral_limit)
    f3 = -(ref.f_d + gains.Kf * e_f + z) - kd[2] * v3
    jt = jacobian_transpose_apply(model, kin, f1, f2, f3)  # eq. (5)
    g = gravity_terms(model, kin)  # eq. (7), nominal
    tau_c = tuple(jt[i] + g[i] for i in range(3))
    # rate limit: bounds +-inf before the first command and when off, so tau = tau_c exactly
    lim = tuple(jnp.where(flat.started > 0, gains.tau_rate_max[i] * dt, jnp.inf) for i in range(3))
    prev = (flat.tau1, flat.tau2, flat.tau3)
    tau = tuple(jnp.clip(tau_c[i], prev[i] - lim[i], prev[i] + lim[i]) for i in range(3))
    one = jnp.ones_like(flat.started)
    cmd = Command(tau=tau, record={"s": jnp.stack((ed[0], ed[1], v3), axis=-1)})
    return cmd, PidForceState(z=z, tau1=tau[0], tau2=tau[1], tau3=tau[2], started=one)


PID_FORCE = ControllerKind(
    name="pid_force",
    gains_cls=PidForceGains,
    presets=PRESETS,
    controller=Controller(init=init, step=step),
    elementwise=True,
    knows="nominal model",
    summary="hybrid PD position + PI force, J^T with nominal gravity (optional torque-rate limit)",
)
KIND = PID_FORCE
