"""Hybrid PD position + PI force control through J^T: an anfc-jax controller from outside.

Written against anfc-jax's public API only: a gains dataclass, `init` and `step`, and a
`ControllerKind` that names them. The law, Cartesian force F on the tip (N):

  tangential (x1, x2):  F_i = kp (x_di - x_i) + kd (xd_di - xdot_i)          PD with velocity ff
  normal (x3, up):      e_f = f_d - f_e,  z = clip(z + ki e_f dt, -z_max, z_max)
                        F_3 = -(f_d + kf e_f + z) - kd_normal xdot_3          press down: -x3
  joints:               tau = J(q)^T F + G_nominal(q)                         (N m)

x and xdot are the loop's tip kinematics of the measured angles (`StepContext.tip`), J and G
those of the nominal arm (`StepContext.model`). Use it as ``anfc_jax.simulate(scenario,
CONTROLLER)``, as the import string ``"anfc_pd_force:CONTROLLER"`` or, once this package is
installed, by its entry-point name ``"pd_force_example"``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import anfc_jax as anfc
from anfc_jax import arm
from anfc_jax.controllers import (
    Command,
    Controller,
    ControllerKind,
    Measurement,
    Reference,
    StepContext,
    pytree_dataclass,
)

Array = jax.Array


@pytree_dataclass
class PdForceGains:
    """kp: tangential stiffness (N/m); kd: tangential damping (N s/m); kd_normal: normal
    damping (N s/m); kf: proportional force gain (N/N); ki: integral force gain (1/s);
    integral_limit: the clamp z_max of the integral (N). Each a number >= 0."""

    kp: Array = 4000.0
    kd: Array = 200.0
    kd_normal: Array = 100.0
    kf: Array = 0.5
    ki: Array = 30.0
    integral_limit: Array = 50.0

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:  # JAX rebuilds it from tracers: skip those
            value = getattr(self, name)
            if not isinstance(value, jax.core.Tracer):
                if not (np.isfinite(value) and np.asarray(value) >= 0):
                    raise ValueError(f"PdForceGains.{name} = {value}: allowed a number >= 0")
                object.__setattr__(self, name, jnp.asarray(value, dtype=float))


def init(model: anfc.ArmParams, gains: PdForceGains) -> Array:
    """The state: the force integral z (N), zero."""
    return jnp.zeros_like(jnp.asarray(model.l2))


def step(z: Array, meas: Measurement, ref: Reference, gains: PdForceGains, ctx: StepContext
         ) -> tuple[Command, Array]:  # fmt: skip
    """One control period (module docstring); records the integral as "force_integral"."""
    x, v, q = ctx.tip.x, ctx.tip.xdot, jnp.stack(meas.q)
    f1 = gains.kp * (ref.x_d[0] - x[0]) + gains.kd * (ref.xd_d[0] - v[0])
    f2 = gains.kp * (ref.x_d[1] - x[1]) + gains.kd * (ref.xd_d[1] - v[1])
    e_f = ref.f_d - meas.f_e
    z_new = jnp.clip(z + gains.ki * e_f * ctx.dt, -gains.integral_limit, gains.integral_limit)
    f3 = -(ref.f_d + gains.kf * e_f + z_new) - gains.kd_normal * v[2]
    tau = arm.jacobian(ctx.model, q).T @ jnp.stack([f1, f2, f3]) + arm.gravity(ctx.model, q)
    return Command(tau=tuple(tau), record={"force_integral": z}), z_new


CONTROLLER = ControllerKind(
    name="pd_force_example",
    gains_cls=PdForceGains,
    presets={"default": PdForceGains, "soft": lambda: PdForceGains(kp=1500.0, kd=120.0, ki=60.0)},
    controller=Controller(init=init, step=step),
    knows="nominal model",
    summary="example plug-in: hybrid PD position + PI force, J^T with nominal gravity",
)
