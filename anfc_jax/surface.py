"""The contact surface at x3 = 0: normal spring, Stribeck friction, stiffness estimate (eqs 8-10).

Sign convention: the penetration is delta = -x3 (m), positive when the tip is below the surface.
`f_e` is the magnitude of the normal force (N) the tip applies to the surface; the surface pushes
the tip up with +f_e along x3. The friction force on the tip opposes its tangential velocity.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from anfc_jax._pytree import as_array_fields, check_range, pytree_dataclass

Array = jax.Array


@pytree_dataclass
class SurfaceParams:
    """Surface parameters.

    Attributes:
      stiffness: k_e of eq. (8) (N/m).
      damping: normal damping b_e (N s/m); f_e = max(0, k_e delta + b_e d(delta)/dt).
      g0, g1, g2: Stribeck coefficients of eq. (9) (dimensionless, times |f_e|): stiction
        level g0 + g1, high-speed level g0 + g2.
      b1: decay rate of the stiction peak (s/m); b2: rise rate of the viscous-like part (s/m).
      velocity_width: speed scale (m/s) of the smooth direction v / sqrt(|v|^2 + w^2) that
        stands in for sgn(v); an explicit integrator at dt = 1 ms needs it (NOTES.md point 5).
    """

    stiffness: Array = 1.0e4
    damping: Array = 20.0
    g0: Array = 0.2
    g1: Array = 0.1
    g2: Array = 0.05
    b1: Array = 20.0
    b2: Array = 2.0
    velocity_width: Array = 0.01

    def __post_init__(self) -> None:
        as_array_fields(self)
        check_range("SurfaceParams", "stiffness", self.stiffness, 0.0, 1e9, lo_open=True)
        check_range("SurfaceParams", "velocity_width", self.velocity_width, 0.0, 10.0, lo_open=True)
        for name in ("damping", "g0", "g1", "g2", "b1", "b2"):
            check_range("SurfaceParams", name, getattr(self, name), 0.0, 1e6)


def normal_force(surface: SurfaceParams, x3: Array, x3_dot: Array) -> Array:
    """Eq. (8): unilateral normal force f_e = max(0, k_e (-x3) + b_e (-x3_dot)) (N).

    Zero out of contact (x3 >= 0); the damping term never pulls the tip into the surface.
    """
    spring = surface.stiffness * (-x3) - surface.damping * x3_dot
    return jnp.where(x3 < 0.0, jnp.maximum(spring, 0.0), 0.0)


def stribeck_coefficient(surface: SurfaceParams, speed: Array) -> Array:
    """Eq. (9) bracket: g0 + g1 exp(-b1 |v|) + g2 (1 - exp(-b2 |v|)), dimensionless."""
    return (
        surface.g0
        + surface.g1 * jnp.exp(-surface.b1 * speed)
        + surface.g2 * (1.0 - jnp.exp(-surface.b2 * speed))
    )


def stribeck_friction(
    surface: SurfaceParams, v1: Array, v2: Array, f_e: Array
) -> tuple[Array, Array]:
    """Eq. (9): surface friction f_s (N) along x1, x2, pointing along the tangential velocity.

    The force on the tip is -f_s. The direction v / |v| is smoothed with `velocity_width`.
    """
    speed_sq = v1**2 + v2**2
    speed = jnp.sqrt(speed_sq + 1e-30)
    inv = 1.0 / jnp.sqrt(speed_sq + surface.velocity_width**2)
    mag = stribeck_coefficient(surface, speed) * jnp.abs(f_e)
    return mag * v1 * inv, mag * v2 * inv


def stiffness_estimate(
    k_hat: Array,
    f_e_measured: Array,
    penetration_measured: Array,
    *,
    min_penetration: Array,
    min_force: Array,
    k_min: Array,
    k_max: Array,
) -> Array:
    """Eq. (10): k_hat = f_e / (x_e - x), guarded (N/m).

    The quotient is used only when the measured penetration and force are clearly positive;
    otherwise the last estimate is held, so it never divides by zero. The result is clipped to
    [k_min, k_max].
    """
    valid = (penetration_measured > min_penetration) & (f_e_measured > min_force)
    safe_pen = jnp.where(valid, penetration_measured, 1.0)
    raw = jnp.clip(f_e_measured / safe_pen, k_min, k_max)
    return jnp.where(valid, raw, k_hat)
