"""The contact surface: its shape, normal spring, Stribeck friction, stiffness estimate (eqs 8-10).

Shapes (`SurfaceParams.kind`, static): "flat" (the paper's plane x3 = 0, the default, today's
program), "plane" (tilted: unit normal n = (sin tilt cos azimuth, sin tilt sin azimuth, cos tilt)
through (0, 0, offset)), "sphere" and "cylinder" (convex: the solid is the ball / the rod, the tip
rests on it; concave: the solid is outside, the tip rests in a bowl / a trough; the cylinder's
axis is horizontal, along (cos azimuth, sin azimuth, 0), through `centre`) and "wavy" (the gentle
height field x3 = offset + amplitude sin(wavenumber (x1 cos azimuth + x2 sin azimuth))).

Sign convention: the penetration delta (m) is the depth of the tip inside the solid along the
local outward unit normal n (on the flat surface delta = -x3, n = +x3); exact for planes, spheres
and cylinders, to first order in the slope for the height field (delta = (h - x3) / sqrt(1 +
|grad h|^2)). `f_e` is the magnitude of the normal force (N) the tip applies to the surface; the
surface pushes the tip with +f_e along n. The friction force on the tip lies in the tangent plane
and opposes the tangential velocity. The tangents are t1 = the x1 axis projected on the tangent
plane (normalised) and t2 = n x t1, so that (t1, t2, n) is x1, x2, x3 on the flat surface.
"""

from __future__ import annotations

import dataclasses
import types
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import as_array_fields, concrete, pytree_dataclass, static_field
from anfc_jax.trig import sincos
from anfc_jax.validate import check_number_fields, check_range

Array = jax.Array
Vec3 = tuple[Array, Array, Array]

SURFACE_KINDS = ("flat", "plane", "sphere", "cylinder", "wavy")
MAX_SLOPE = 0.5  # the height field's largest slope amplitude * wavenumber ("gentle")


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
        stands in for sgn(v); an explicit integrator at dt = 1 ms needs it (docs/model.md).
      kind: the shape (static), one of `SURFACE_KINDS` (see the module docstring). A "flat"
        surface given a non-zero `tilt` or `offset` is read as a "plane" (so that a sweep from
        the default Scenario can vary them); a "plane" with zero tilt and offset is the flat
        surface through the general code (same values to float rounding, differentiable in tilt).
      concave: sphere and cylinder only (static): the tip is inside (a bowl, a trough).
      tilt: plane: angle of the normal from +x3 (rad), [-1, 1] (negative: leaning to azimuth + pi).
      azimuth: plane: the direction in the x1-x2 plane the normal leans to; cylinder: the axis
        direction; wavy: the wave direction (rad).
      offset: plane: height at x1 = x2 = 0; wavy: mean height (m).
      centre: sphere: its centre; cylinder: a point of its axis (m), 3 values.
      shape_radius: sphere and cylinder radius (m).
      amplitude, wavenumber: wavy: x3 = offset + amplitude sin(wavenumber u) (m, rad/m), with
        amplitude * wavenumber <= `MAX_SLOPE`.
    """

    stiffness: Array = 1.0e4
    damping: Array = 20.0
    g0: Array = 0.2
    g1: Array = 0.1
    g2: Array = 0.05
    b1: Array = 20.0
    b2: Array = 2.0
    velocity_width: Array = 0.01
    kind: str = static_field("flat")
    concave: bool = static_field(False)
    tilt: Array = 0.0
    azimuth: Array = 0.0
    offset: Array = 0.0
    centre: Array = (0.0, 0.0, 0.0)
    shape_radius: Array = 1.0
    amplitude: Array = 0.0
    wavenumber: Array = 0.0

    def __post_init__(self) -> None:
        check_number_fields("SurfaceParams", self)
        as_array_fields(self)
        if concrete(self.centre) is not None and np.shape(self.centre)[-1:] != (3,):
            raise ValueError(f"SurfaceParams.centre has shape {np.shape(self.centre)}: allowed "
                             "(3,), a point (m)")  # fmt: skip
        check_range("SurfaceParams", "stiffness", self.stiffness, 0.0, 1e9, lo_open=True)
        check_range("SurfaceParams", "velocity_width", self.velocity_width, 0.0, 10.0, lo_open=True)
        for name in ("damping", "g0", "g1", "g2", "b1", "b2"):
            check_range("SurfaceParams", name, getattr(self, name), 0.0, 1e6)
        if self.kind not in SURFACE_KINDS:
            raise ValueError(f"SurfaceParams.kind = {self.kind!r} is unknown: allowed "
                             f"{', '.join(SURFACE_KINDS)}")  # fmt: skip
        if self.concave not in (False, True):
            raise ValueError(f"SurfaceParams.concave = {self.concave!r}: allowed True or False")
        if self.concave and self.kind not in ("sphere", "cylinder"):
            raise ValueError(f"SurfaceParams.concave = True is out of range for kind "
                             f"{self.kind!r}: allowed for sphere and cylinder only")  # fmt: skip
        check_range("SurfaceParams", "tilt", self.tilt, -1.0, 1.0)
        check_range("SurfaceParams", "azimuth", self.azimuth, -10.0, 10.0)
        check_range("SurfaceParams", "offset", self.offset, -0.5, 0.5)
        check_range("SurfaceParams", "centre", self.centre, -100.0, 100.0)
        check_range("SurfaceParams", "shape_radius", self.shape_radius, 0.05, 1e4)
        check_range("SurfaceParams", "amplitude", self.amplitude, 0.0, 0.1)
        check_range("SurfaceParams", "wavenumber", self.wavenumber, 0.0, 200.0)
        amp, wn = concrete(self.amplitude), concrete(self.wavenumber)
        if amp is not None and wn is not None and np.any(amp * wn > MAX_SLOPE):
            raise ValueError(
                f"SurfaceParams.amplitude * wavenumber = {np.max(amp * wn):g} is out of range: "
                f"allowed [0, {MAX_SLOPE:g}] (a gentle height field)"
            )
        if self.kind == "flat":
            tilted = [concrete(getattr(self, n)) for n in ("tilt", "offset")]
            if any(v is not None and np.any(v != 0.0) for v in tilted):
                object.__setattr__(self, "kind", "plane")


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


# ------------------------------------------------------------------------- the shapes
# Written on scalars (one per scenario, or (B,) arrays), like the rest of the fast path.


class SurfaceContact(NamedTuple):
    """The contact of a non-flat surface at the tip (`plant.contact`'s last item).

    f1, f2: surface friction f_s (N, eq. 9) along t1, t2 (the force on the tip is -f_s);
    t1, t2, normal: the unit tangents and outward normal at the tip; depth: the penetration
    along the normal (m, > 0 in contact). f1, f2 come first so that `[0]`, `[1]` read like the
    flat surface's (f_s1, f_s2).
    """

    f1: Array
    f2: Array
    t1: Vec3
    t2: Vec3
    normal: Vec3
    depth: Array


def _dot(a: Vec3, b: Vec3) -> Array:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def plane_normal(tilt: Array, azimuth: Array, xp: Any = jnp) -> Vec3:
    """Unit normal (sin tilt cos azimuth, sin tilt sin azimuth, cos tilt) of a tilted plane
    (`xp`: jax.numpy in the closed loop, NumPy for the checks before tracing)."""
    st = xp.sin(tilt)
    return st * xp.cos(azimuth), st * xp.sin(azimuth), xp.cos(tilt)


def _side(surface: SurfaceParams) -> float:
    return -1.0 if surface.concave else 1.0


def surface_height(surface: SurfaceParams, x1: Array, x2: Array, xp: Any = jnp) -> Array:
    """The surface's height h(x1, x2) (m) above the point (x1, x2): the vertical projection.

    Sphere and cylinder: their upper half (convex) or lower half (concave); beyond the shape's
    horizontal extent the square root is clamped at zero. `xp`: jax.numpy in the closed loop,
    NumPy (on concrete, unbatched fields) for the checks before tracing.
    """
    kind = surface.kind
    if kind == "flat":
        return xp.zeros_like(x1 + x2)
    if kind == "plane":
        n = plane_normal(surface.tilt, surface.azimuth, xp)
        return surface.offset - (n[0] * x1 + n[1] * x2) / n[2]
    if kind == "wavy":
        u = xp.cos(surface.azimuth) * x1 + xp.sin(surface.azimuth) * x2
        return surface.offset + surface.amplitude * xp.sin(surface.wavenumber * u)
    c, r = surface.centre, surface.shape_radius
    return c[2] + _side(surface) * xp.sqrt(xp.maximum(r * r - _footprint_sq(surface, x1, x2, xp),
                                                      0.0))  # fmt: skip


def _footprint_sq(surface: SurfaceParams, x1: Array, x2: Array, xp: Any) -> Array:
    """Squared horizontal distance (m^2) of (x1, x2) from a sphere's centre or a cylinder's
    axis: the shape is above (below) the point while it is under shape_radius^2."""
    c = surface.centre
    d1, d2 = x1 - c[0], x2 - c[1]
    if surface.kind == "sphere":
        return d1 * d1 + d2 * d2
    u = -xp.sin(surface.azimuth) * d1 + xp.cos(surface.azimuth) * d2
    return u * u


_SHAPE_FIELDS = {
    "plane": "tilt, azimuth, offset",
    "wavy": "offset, amplitude",
    "sphere": "centre, shape_radius",
    "cylinder": "centre, shape_radius, azimuth",
}


def surface_over_points(surface: SurfaceParams, x1: np.ndarray, x2: np.ndarray,
                        owner: str = "SurfaceParams") -> np.ndarray | None:  # fmt: skip
    """The surface's heights (m) over the points (x1, x2) (NumPy, before tracing), or None when
    a field is traced or batched. A sphere or cylinder whose footprint does not hold every
    point is refused (a ValueError naming `owner`, the field the surface came from, and its
    fields): the tip would leave the shape."""
    names = ("tilt", "azimuth", "offset", "amplitude", "wavenumber", "shape_radius", "centre")
    vals = {n: concrete(getattr(surface, n)) for n in names}
    if (
        any(v is None for v in vals.values())
        or np.shape(vals["centre"]) != (3,)
        or any(np.ndim(v) for n, v in vals.items() if n != "centre")
    ):
        return None
    flat = types.SimpleNamespace(kind=surface.kind, concave=surface.concave, **vals)
    if surface.kind in ("sphere", "cylinder"):
        rho_sq = _footprint_sq(flat, x1, x2, np)
        if np.any(rho_sq >= vals["shape_radius"] ** 2):
            raise ValueError(
                f"{owner} ({surface.kind}: {_SHAPE_FIELDS[surface.kind]}) does not lie "
                f"under the whole path: the path reaches {np.sqrt(np.max(rho_sq)):g} m from its "
                f"{'centre' if surface.kind == 'sphere' else 'axis'}, allowed < shape_radius = "
                f"{float(vals['shape_radius']):g} m"
            )
    return surface_height(flat, x1, x2, np)


def surface_fields(kind: str) -> str:
    """The fields that place a surface of this kind (for messages)."""
    return _SHAPE_FIELDS.get(kind, "kind")


def depth_and_normal(surface: SurfaceParams, x: Vec3) -> tuple[Array, Vec3]:
    """(penetration delta (m), unit outward normal n) of the point x (m); delta > 0 inside.

    Exact signed distance for flat, plane, sphere and cylinder; for the height field
    (h - x3) / sqrt(1 + |grad h|^2), its first-order approximation.
    """
    kind = surface.kind
    if kind == "flat":
        zero = jnp.zeros_like(x[2])
        return -x[2], (zero, zero, zero + 1.0)
    if kind == "plane":
        n = plane_normal(surface.tilt, surface.azimuth)
        return n[2] * surface.offset - _dot(n, x), n
    if kind == "wavy":
        sa, ca = sincos(surface.azimuth)
        phase = surface.wavenumber * (ca * x[0] + sa * x[1])
        sin_p, cos_p = sincos(phase)
        h = surface.offset + surface.amplitude * sin_p
        g = surface.amplitude * surface.wavenumber * cos_p  # dh/du
        inv = 1.0 / jnp.sqrt(1.0 + g * g)
        return (h - x[2]) * inv, (-g * ca * inv, -g * sa * inv, inv)
    c, r = surface.centre, surface.shape_radius
    d = (x[0] - c[0], x[1] - c[1], x[2] - c[2])
    if kind == "cylinder":  # the part of d perpendicular to the horizontal axis
        sin_a, cos_a = sincos(surface.azimuth)
        a = (cos_a, sin_a)
        along = a[0] * d[0] + a[1] * d[1]
        d = (d[0] - along * a[0], d[1] - along * a[1], d[2])
    dist = jnp.sqrt(_dot(d, d) + 1e-30)
    side = _side(surface)
    n = tuple(side * di / dist for di in d)
    return side * (r - dist), n


def tangents(n: Vec3) -> tuple[Vec3, Vec3]:
    """Unit tangents (t1, t2) at the unit normal n: t1 = the x1 axis projected on the tangent
    plane, t2 = n x t1 = (0, n3, -n2) / |.|; (1, 0, 0) and (0, 1, 0) for n = +x3."""
    inv = 1.0 / jnp.sqrt(1.0 - n[0] * n[0])
    t1 = ((1.0 - n[0] * n[0]) * inv, -n[0] * n[1] * inv, -n[0] * n[2] * inv)
    t2 = (jnp.zeros_like(n[0]), n[2] * inv, -n[1] * inv)
    return t1, t2


def surface_contact(surface: SurfaceParams, x: Vec3, v: Vec3) -> tuple[Array, SurfaceContact]:
    """Normal force f_e (N, eq. 8) and the `SurfaceContact` (friction of eq. 9 in the tangent
    plane) of a non-flat surface at tip position x (m) and velocity v (m/s)."""
    depth, n = depth_and_normal(surface, x)
    f_e = normal_force(surface, -depth, _dot(v, n))  # eq. (8) along n: d(delta)/dt = -v.n
    t1, t2 = tangents(n)
    f1, f2 = stribeck_friction(surface, _dot(v, t1), _dot(v, t2), f_e)  # eq. (9)
    return f_e, SurfaceContact(f1=f1, f2=f2, t1=t1, t2=t2, normal=n, depth=depth)


def contact_tip_force(f_e: Array, sc: SurfaceContact) -> Vec3:
    """The surface's force on the tip (N): f_e n - f_s, f_s = f1 t1 + f2 t2."""
    return tuple(f_e * sc.normal[i] - sc.f1 * sc.t1[i] - sc.f2 * sc.t2[i] for i in range(3))


def lift(surface: SurfaceParams, x_d: tuple[Array, Array], xd_d: tuple[Array, Array],
         xdd_d: tuple[Array, Array]) -> tuple[Vec3, Vec3, Vec3]:  # fmt: skip
    """A path point (x1, x2) with its velocity and acceleration, projected vertically onto the
    surface: (x1, x2, h), (v1, v2, grad h . v), (a1, a2, grad h . a + v^T H v) (m, m/s, m/s^2);
    the derivatives of h by forward-mode autodiff."""

    def h(a, b):
        return surface_height(surface, a, b)

    def h_rate(a, b):
        return jax.jvp(h, (a, b), xd_d)[1]

    z, z_d = jax.jvp(h, x_d, xd_d)
    z_dd = jax.jvp(h_rate, x_d, xd_d)[1] + jax.jvp(h, x_d, xdd_d)[1]
    return (x_d[0], x_d[1], z), (xd_d[0], xd_d[1], z_d), (xdd_d[0], xdd_d[1], z_dd)


def nominal_surface(surface: SurfaceParams, anchor: tuple[Array, Array], tilt_error: Array,
                    radius_error: Array, offset_error: Array) -> SurfaceParams:  # fmt: skip
    """The controller's (nominal) surface: the true one with model errors, anchored at the
    surface point above `anchor` (x1, x2) (m), the path's start, where both agree when
    offset_error = 0 (the arm starts pressed there).

    plane (and flat): tilted by `tilt_error` (rad) more towards the same azimuth, through the
    anchor point raised by `offset_error` (m); sphere and cylinder: radius + `radius_error` (m),
    tangent to the true shape at the anchor point raised by `offset_error`; wavy: its mean
    height raised by `offset_error`. Errors that do not apply to the kind are ignored here
    (`Scenario` refuses them).
    """
    kind = surface.kind
    if kind == "flat":
        return surface
    if kind == "wavy":
        return dataclasses.replace(surface, offset=surface.offset + offset_error)
    h0 = surface_height(surface, *anchor)
    if kind == "plane":
        tilt = surface.tilt + tilt_error
        n = plane_normal(tilt, surface.azimuth)
        offset = h0 + offset_error + (n[0] * anchor[0] + n[1] * anchor[1]) / n[2]
        return dataclasses.replace(surface, tilt=tilt, offset=offset)
    p = (anchor[0], anchor[1], h0)
    _, n = depth_and_normal(surface, p)
    r = surface.shape_radius + radius_error
    side = _side(surface)
    centre = jnp.stack([p[0] - side * r * n[0], p[1] - side * r * n[1],
                        p[2] + offset_error - side * r * n[2]])  # fmt: skip
    return dataclasses.replace(surface, centre=centre, shape_radius=r)
