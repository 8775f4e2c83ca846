"""Real actuators and control timing: torque saturation, torque-rate limits, motor lag, and a
controller that runs slower than the physics.

`ActuatorModel` (the field ``actuators`` of `anfc_jax.scenario.Scenario`) describes the path
from the controller's command to the torque the plant receives, at every physics step of dt (s):

1. **zero-order hold**: the controller runs every `control_period_steps` physics steps (static;
   e.g. 4 at dt = 1 ms: a 250 Hz controller on 1 kHz physics), at its own step
   dt_c = control_period_steps dt, and its command (and state) is held in between;
2. **drive**: the command slews at most `torque_rate_limit` (N m/s, per joint) and is clipped
   to +-`torque_limit` (N m, per joint): z += clip(u - z, -r dt, r dt), then z = clip(z, -L, L),
   so the drive's own state never winds up beyond the limit;
3. **motor lag**: the torque follows the drive's output through a first-order lag of time
   constant `motor_time_constant` (s; exact discretisation: y += (1 - exp(-dt / T)) (z - y),
   so a unit step gives 1 - exp(-t / T) at the steps).

Both bounds survive the lag (its output is a convex combination of bounded values, and so is its
increment). The recorded ``tau`` of `anfc_jax.sim.Trajectory` is the torque the plant receives
(after all three). At t = 0 the drive and the motor start in the steady state of the first
command (the arm was held there before t = 0). An option whose fields are "off" (infinite
limits, zero time constant, a period of 1) adds nothing to the compiled program;
`ActuatorModel.active` lists the options that are on, derived from the concrete values (a
traced value counts as on), and `enable` switches options on whatever their values.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp

from anfc_jax._pytree import as_array_fields, pytree_dataclass, static_field
from anfc_jax.sensors import is_on, set_active
from anfc_jax.validate import check_number_fields, check_options, check_range, check_steps

Array = jax.Array
Vec3 = tuple[Array, Array, Array]

ACTUATOR_OPTIONS = ("torque_limit", "torque_rate_limit", "motor_lag")
MAX_CONTROL_PERIOD_STEPS = 1000


@pytree_dataclass
class ActuatorModel:
    """The actuators and the control timing (see the module docstring).

    Attributes:
      torque_limit: per-joint saturation |tau_j| <= L_j (N m), shape (3,); inf: none.
      torque_rate_limit: per-joint slew |dtau_j/dt| <= r_j (N m/s), shape (3,); inf: none.
      motor_time_constant: first-order motor lag T (s); 0: none.
      control_period_steps: the controller runs every this many physics steps (static, >= 1).
      enable: options switched on whatever their values (subset of `ACTUATOR_OPTIONS`).
      active: the options that are on (derived, static).
    """

    torque_limit: Array = (math.inf, math.inf, math.inf)
    torque_rate_limit: Array = (math.inf, math.inf, math.inf)
    motor_time_constant: Array = 0.0
    control_period_steps: int = static_field(1)
    enable: tuple[str, ...] = static_field(())
    active: tuple[str, ...] = dataclasses.field(default=(), init=False, metadata={"static": True})

    def __post_init__(self) -> None:
        own = "ActuatorModel"
        check_number_fields(own, self)
        for name in ("torque_limit", "torque_rate_limit"):
            v = getattr(self, name)
            if isinstance(v, int | float) and not isinstance(v, bool):
                object.__setattr__(self, name, (float(v),) * 3)  # one value for every joint
        as_array_fields(self)
        for name in ("torque_limit", "torque_rate_limit"):
            v = getattr(self, name)
            if jnp.shape(v)[-1:] != (3,):
                raise ValueError(f"{own}.{name} has shape {jnp.shape(v)}: allowed (3,), per joint")
            check_range(own, name, v, 0.0, lo_open=True, off=True)
        check_range(own, "motor_time_constant", self.motor_time_constant, 0.0, 10.0)
        check_steps(own, "control_period_steps", self.control_period_steps, 1,
                    MAX_CONTROL_PERIOD_STEPS)  # fmt: skip
        object.__setattr__(self, "enable", check_options(own, self.enable, ACTUATOR_OPTIONS))
        set_active(self, {
            "torque_limit": is_on(self.torque_limit, math.inf),
            "torque_rate_limit": is_on(self.torque_rate_limit, math.inf),
            "motor_lag": is_on(self.motor_time_constant, 0.0),
        })  # fmt: skip

    @property
    def ideal(self) -> bool:
        """True for the paper's actuators: the command applied as it is, at every step."""
        return not self.active and self.control_period_steps == 1


def init_state(model: ActuatorModel, tau: Vec3) -> dict[str, Any]:
    """The drive and motor state in the steady state of torque tau (N m); empty entries out."""
    state: dict[str, Any] = {}
    if "torque_rate_limit" in model.active:
        state["drive"] = tuple(tau)
    if "motor_lag" in model.active:
        state["motor"] = tuple(tau)
    return state


def _clip(x: Array, bound: Array) -> Array:
    return jnp.clip(x, -bound, bound)


def actuate(model: ActuatorModel, state: dict[str, Any], tau_cmd: Vec3, dt: Array
            ) -> tuple[Vec3, dict[str, Any]]:  # fmt: skip
    """One physics step of dt (s): the torque (N m) the plant receives for the (held) command
    tau_cmd (N m), and the new drive and motor state."""
    new = dict(state)
    lim, rate = model.torque_limit, model.torque_rate_limit
    z = tuple(tau_cmd)
    if "torque_rate_limit" in model.active:
        z = tuple(state["drive"][j] + _clip(z[j] - state["drive"][j], rate[j] * dt)
                  for j in range(3))  # fmt: skip
    if "torque_limit" in model.active:
        z = tuple(_clip(z[j], lim[j]) for j in range(3))
    if "torque_rate_limit" in model.active:
        new["drive"] = z
    if "motor_lag" in model.active:
        g = -jnp.expm1(-dt / model.motor_time_constant)
        z = tuple(state["motor"][j] + g * (z[j] - state["motor"][j]) for j in range(3))
        new["motor"] = z
    return z, new


def saturate(model: ActuatorModel, tau: Vec3) -> Vec3:
    """tau clipped to the torque limit (N m), if that option is on."""
    if "torque_limit" not in model.active:
        return tuple(tau)
    return tuple(_clip(tau[j], model.torque_limit[j]) for j in range(3))
