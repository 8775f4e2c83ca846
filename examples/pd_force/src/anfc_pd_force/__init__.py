"""Hybrid PD position + PI force control through J^T: an anfc-jax controller from outside.

Written against anfc-jax's public API only (`anfc_jax` and `anfc_jax.controllers`): a gains
dataclass, `init` and `step`, and a `ControllerKind` that names them. There is no fast path,
so the closed loop calls `step` directly (through `vmap` for a batch of plants).

The control law, Cartesian force F on the tip (N) from the measured joint angles q and rates qd:

  tangential (x1, x2):  F_i = kp (x_di - x_i) + kd (xd_di - xdot_i)          PD with velocity ff
  normal (x3, up):      e_f = f_d - f_e                                       force error (N)
                        z   = clip(z + ki e_f dt, -z_max, z_max)              clamped integral
                        F_3 = -(f_d + kf e_f + z) - kd_normal xdot_3          press down: -x3
  joints:               tau = J(q)^T F + G_nominal(q)                         (N m)

x = forward_kinematics(q), xdot = J(q) qd, both on the nominal arm the loop passes to `init`.
The integral is clamped so that a contact loss cannot wind it up beyond z_max.

Use it as ``anfc_jax.simulate(scenario, CONTROLLER)``, as the import string
``"anfc_pd_force:CONTROLLER"`` or, once this package is installed, by its entry-point name
``"pd_force_example"``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import anfc_jax as anfc
from anfc_jax.controllers import (
    Command,
    Controller,
    ControllerKind,
    Measurement,
    Reference,
    pytree_dataclass,
)

Array = jax.Array


@pytree_dataclass
class PdForceGains:
    """Gains of the hybrid PD / PI force law (module docstring); each a number.

    Attributes:
      kp: tangential stiffness along x1, x2 (N/m).
      kd: tangential damping along x1, x2 (N s/m).
      kd_normal: damping along the normal x3 (N s/m).
      kf: proportional force gain (N per N of force error).
      ki: integral force gain (1/s).
      integral_limit: the clamp z_max of the integral (N).
    """

    kp: Array = 4000.0
    kd: Array = 200.0
    kd_normal: Array = 100.0
    kf: Array = 0.5
    ki: Array = 30.0
    integral_limit: Array = 50.0

    def __post_init__(self) -> None:
        # numbers become arrays (the leaves tuning differentiates); JAX rebuilds the class
        # from tracers without calling __init__, so only the user's own values are checked
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if isinstance(value, jax.core.Tracer):
                continue
            value = jnp.asarray(value, dtype=float)
            if not (np.isfinite(value).all() and (np.asarray(value) >= 0).all()):
                raise ValueError(f"PdForceGains.{name} = {value}: allowed a finite number >= 0")
            object.__setattr__(self, name, value)


def soft_gains() -> PdForceGains:
    """A softer tangential loop (about 30 rad/s on a 1.5 kg tip) with more force integral."""
    return PdForceGains(kp=1500.0, kd=120.0, ki=60.0)


class PdForceState(NamedTuple):
    """The controller's state: the nominal arm it was given and the force integral z (N)."""

    model: anfc.ArmParams
    z: Array


def init(model: anfc.ArmParams, gains: PdForceGains) -> PdForceState:
    """Zero integral; the nominal arm rides in the state because `step` is not given it."""
    return PdForceState(model=model, z=jnp.zeros_like(jnp.asarray(model.l2)))


def step(state: PdForceState, meas: Measurement, ref: Reference, gains: PdForceGains,
         dt: Array) -> tuple[Command, PdForceState]:  # fmt: skip
    """One control period (module docstring)."""
    q = jnp.stack(meas.q)
    qd = jnp.stack(meas.qd)
    x = anfc.forward_kinematics(state.model, q)
    jac = anfc.jacobian(state.model, q)
    v = jac @ qd
    e_v = (ref.xd_d[0] - v[0], ref.xd_d[1] - v[1])
    f1 = gains.kp * (ref.x_d[0] - x[0]) + gains.kd * e_v[0]
    f2 = gains.kp * (ref.x_d[1] - x[1]) + gains.kd * e_v[1]
    e_f = ref.f_d - meas.f_e
    z = jnp.clip(state.z + gains.ki * e_f * dt, -gains.integral_limit, gains.integral_limit)
    f3 = -(ref.f_d + gains.kf * e_f + z) - gains.kd_normal * v[2]
    tau = jac.T @ jnp.stack([f1, f2, f3]) + anfc.gravity(state.model, q)
    zero = jnp.zeros_like(meas.f_e)
    cmd = Command(tau=(tau[0], tau[1], tau[2]), s=(e_v[0], e_v[1], v[2]), k_hat=zero,
                  f_s_hat=(zero, zero))  # fmt: skip
    return cmd, PdForceState(model=state.model, z=z)


def record(state: PdForceState, cmd: Command, gains: Any) -> dict[str, Array]:
    """The force integral z (N), recorded as the series "force_integral"."""
    return {"force_integral": state.z}


CONTROLLER = ControllerKind(
    name="pd_force_example",
    gains_cls=PdForceGains,
    presets={"default": PdForceGains, "soft": soft_gains},
    controller=Controller(init=init, step=step),
    knows="nominal model",
    summary="example plug-in: hybrid PD position + PI force, J^T with nominal gravity",
    record=record,
)
