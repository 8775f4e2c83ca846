"""The desired path and force of the paper's study (sec. 6).

A circle of radius R about the origin in the x1-x2 plane, starting at (R, 0) at rest. The angular
speed ramps in with a smoothstep over `ramp_time` (continuous acceleration) to `angular_speed`:
  omega(t) = omega_max * r(t / T),  r(u) = 3u^2 - 2u^3 on [0, 1], 1 after,
  phi(t)   = omega_max * T * (u^3 - u^4 / 2) for t < T,  omega_max * (t - T / 2) after.
The normal force target is constant. Other paths and force profiles: `anfc_jax.paths`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from anfc_jax.controllers.base import Reference
from anfc_jax.trig import sincos

Array = jax.Array


def ramped_phase(t: Array, angular_speed: Array, ramp_time: Array) -> tuple[Array, Array, Array]:
    """The phase phi (rad), its rate omega (rad/s) and acceleration (rad/s^2) at time t (s): the
    smoothstep ramp-in of the module docstring. Every path of `anfc_jax.paths` runs on it."""
    T = jnp.maximum(ramp_time, 1e-9)
    u = jnp.clip(t / T, 0.0, 1.0)
    ramping = t < T
    phi = jnp.where(ramping, angular_speed * T * (u**3 - 0.5 * u**4), angular_speed * (t - 0.5 * T))
    omega = angular_speed * jnp.where(ramping, 3 * u**2 - 2 * u**3, 1.0)
    alpha = angular_speed * jnp.where(ramping, (6 * u - 6 * u**2) / T, 0.0)
    return phi, omega, alpha


def circle_reference(
    t: Array, radius: Array, angular_speed: Array, ramp_time: Array, force: Array
) -> Reference:
    """Desired position (m), velocity (m/s), acceleration (m/s^2) and force (N) at time t (s)."""
    phi, omega, alpha = ramped_phase(t, angular_speed, ramp_time)
    s, c = sincos(phi)
    x_d = (radius * c, radius * s)
    xd_d = (-radius * s * omega, radius * c * omega)
    xdd_d = (
        -radius * (c * omega**2 + s * alpha),
        -radius * (s * omega**2 - c * alpha),
    )
    return Reference(x_d=x_d, xd_d=xd_d, xdd_d=xdd_d, f_d=jnp.asarray(force))
