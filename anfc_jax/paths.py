"""Desired paths and desired-force profiles beyond the paper's circle.

A path is a closed curve c(phi) in the x1-x2 plane (m), 2 pi periodic in a phase phi (rad) that
runs on the circle's smoothstep ramp-in (`reference.ramped_phase`: at rest at t = 0, continuous
acceleration, `Scenario.angular_speed` rad/s after `Scenario.ramp_time`). Time derivatives by the
chain rule on the analytic phase derivatives c', c'':
  xd_d = c'(phi) omega,  xdd_d = c''(phi) omega^2 + c'(phi) alpha.
`PathSpec.kind` (static) picks the curve; its shape is drawn in its own axes (u, v), rotated by
`angle` about the centre (`center_x`, `center_y`):

- "circle" (default): the paper's circle about the waist axis, radius `Scenario.radius`; the
  reference is `reference.circle_reference` itself, so defaults run the same program as before.
- "figure_eight": the lemniscate of Gerono, u = a sin phi, v = b sin phi cos phi (lobes along u,
  width 2a, height b), from the centre (its crossing point).
- "rounded_rectangle": the superellipse |u / a|^n + |v / b|^n = 1 (n = `exponent` >= 2; 2 is an
  ellipse, 4 a squircle), in polar form r(phi) = (|cos phi / a|^n + |sin phi / b|^n)^(-1/n):
  smooth (C^2 for every n >= 2), from (a, 0). Its speed along the curve varies with phi (by
  about 2x at the corners for n = 4, a = b).
- "strokes": straight back and forth along u between -a and a, one stroke per pi of phase, from
  (-a, 0). The stroke's speed rises with a smoothstep over the first `blend` of it, cruises and
  falls back with a smoothstep over the last `blend` (`blend` = 0.5: a bell-shaped speed), so
  velocity and acceleration are continuous and zero at each turnaround.
- "fourier": c(phi) = centre + R(angle) sum_k (C_k cos k phi + S_k sin k phi), C_k, S_k
  (`fourier_cos`, `fourier_sin`, shape (K, 2), m). `fourier_from_waypoints` fits one to a
  closed polygon of waypoints (least squares at chord-length phases: see there).

The desired normal force f_d(t) (`ForceProfile`, kind static) is `Scenario.force` at t = 0 and:
"constant" (default, the paper's), "steps" (to `levels[k]` at `times[k]`; each step a
smoothstep over `rise_time`, or a jump for rise_time = 0) or "ramp" (piecewise linear through
(0, force), (times[k], levels[k]), constant after the last knot). The controllers see f_d(t)
only, not its derivative: a step is a step of the force error; the ANFC's hybrid error rate
de3/dt = xdot3 (eq. 13's e3 with constant f_d) misses -fdot_d / k_hat on a ramp.

Every shape function is written once for both NumPy (the reach check, before tracing) and
jax.numpy (the closed loop), through the `xp` argument.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import as_array_fields, concrete, pytree_dataclass, static_field
from anfc_jax.controllers.base import Reference
from anfc_jax.reference import circle_reference, ramped_phase
from anfc_jax.trig import sin_cos
from anfc_jax.validate import check_number_fields, check_range

Array = jax.Array
Vec2 = tuple[Any, Any]

PATH_KINDS = ("circle", "figure_eight", "rounded_rectangle", "strokes", "fourier")
FORCE_KINDS = ("constant", "steps", "ramp")
MAX_HARMONICS = 64  # Fourier paths; the reach check's phase grid resolves them
REACH_SAMPLES = 1024  # phases per lap at which the reach check evaluates a non-circle path
MIN_PATH_EXTENT = 1e-3  # m: the smallest path (its lap's bounding-box diagonal) accepted


@pytree_dataclass
class PathSpec:
    """The desired path (see the module docstring for each kind).

    Attributes:
      kind: "circle", "figure_eight", "rounded_rectangle", "strokes" or "fourier" (static).
      reach_margin: the reach check's margin (static, fraction in [0, 0.5)): every point of the
        path must lie in ((1 + m) |l2 - l3|, (1 - m) (l2 + l3)) from the waist axis. The default
        0.02 keeps paths away from the elbow singularities; a smaller one, asked for explicitly,
        allows paths near the workspace boundary (computed torque then relies on the damped
        inverse, `arm.jacobian_inverse_apply`).
      center_x, center_y: centre of the shape (m); unused by "circle" (about the waist axis).
      a, b: half extents of the shape along its axes u, v (m): figure-eight width 2a, height b;
        rectangle half sides; strokes half length a (b unused).
      angle: rotation of the shape's u axis from x1 (rad).
      exponent: superellipse exponent n of "rounded_rectangle" (>= 2).
      blend: fraction of each stroke spent speeding up (and slowing down), (0, 0.5].
      fourier_cos, fourier_sin: (K, 2) coefficients C_k, S_k of harmonics k = 1..K (m).
    """

    kind: str = static_field("circle")
    reach_margin: float = static_field(0.02)
    center_x: Array = 0.8
    center_y: Array = 0.0
    a: Array = 0.2
    b: Array = 0.2
    angle: Array = 0.0
    exponent: Array = 4.0
    blend: Array = 0.25
    fourier_cos: Array = ((0.2, 0.0),)
    fourier_sin: Array = ((0.0, 0.2),)

    def __post_init__(self) -> None:
        if self.kind not in PATH_KINDS:
            raise ValueError(
                f"PathSpec.kind = {self.kind!r} is unknown: allowed {', '.join(PATH_KINDS)}"
            )
        m = self.reach_margin
        if isinstance(m, bool) or not isinstance(m, int | float) or not (0.0 <= m < 0.5):
            raise ValueError(f"PathSpec.reach_margin = {m!r} is out of range: allowed [0, 0.5)")
        check_number_fields("PathSpec", self)
        as_array_fields(self)
        for name in ("center_x", "center_y"):
            check_range("PathSpec", name, getattr(self, name), -10.0, 10.0)
        check_range("PathSpec", "a", self.a, 0.0, 10.0, lo_open=True)
        # a rounded rectangle of zero height has no shape (its polar radius is 0 / 0)
        check_range("PathSpec", "b", self.b, 0.0, 10.0, lo_open=self.kind == "rounded_rectangle")
        check_range("PathSpec", "angle", self.angle, -100.0, 100.0)
        check_range("PathSpec", "exponent", self.exponent, 2.0, 20.0)
        check_range("PathSpec", "blend", self.blend, 0.0, 0.5, lo_open=True)
        for name in ("fourier_cos", "fourier_sin"):
            check_range("PathSpec", name, getattr(self, name), -10.0, 10.0)
        shapes = [np.shape(self.fourier_cos), np.shape(self.fourier_sin)]
        for name, shape in zip(("fourier_cos", "fourier_sin"), shapes, strict=True):
            if len(shape) < 2 or shape[-1] != 2 or not (1 <= shape[-2] <= MAX_HARMONICS):
                raise ValueError(
                    f"PathSpec.{name} has shape {shape}: allowed (K, 2), 1 <= K <= {MAX_HARMONICS}"
                )
        if shapes[0] != shapes[1]:
            raise ValueError(
                f"PathSpec.fourier_sin has shape {shapes[1]}: allowed the shape of fourier_cos "
                f"{shapes[0]}"
            )
        _check_extent(self)


@pytree_dataclass
class ForceProfile:
    """The desired normal force over time (see the module docstring); f_d(0) = Scenario.force.

    Attributes:
      kind: "constant", "steps" or "ramp" (static).
      times: (K,) increasing knot times (s), > 0.
      levels: (K,) desired force from / at each knot (N), > 0.
      rise_time: duration of each step's smoothstep (s); 0: a jump. "steps" only; the steepest
        slope is 1.5 |jump| / rise_time (N/s).
    """

    kind: str = static_field("constant")
    times: Array = (5.0,)
    levels: Array = (15.0,)
    rise_time: Array = 0.0

    def __post_init__(self) -> None:
        if self.kind not in FORCE_KINDS:
            raise ValueError(
                f"ForceProfile.kind = {self.kind!r} is unknown: allowed {', '.join(FORCE_KINDS)}"
            )
        check_number_fields("ForceProfile", self)
        as_array_fields(self)
        check_range("ForceProfile", "times", self.times, 0.0, 1e6, lo_open=True)
        check_range("ForceProfile", "levels", self.levels, 0.0, 1e4, lo_open=True)
        check_range("ForceProfile", "rise_time", self.rise_time, 0.0, 1e3)
        ts, ls = np.shape(self.times), np.shape(self.levels)
        if len(ts) < 1 or ts[-1] < 1 or ts != ls:
            raise ValueError(
                f"ForceProfile.levels has shape {ls}: allowed (K,), the shape of times {ts}, K >= 1"
            )
        t = concrete(self.times)
        if t is not None and np.any(np.diff(t, axis=-1) <= 0):
            raise ValueError(
                f"ForceProfile.times = {np.ravel(t).tolist()} is out of range: allowed strictly "
                "increasing"
            )


# ------------------------------------------------------------------------------ shapes


def _rotated(spec_angle: Any, u: Vec2, xp: Any) -> Vec2:
    sa, ca = sin_cos(spec_angle, xp)
    return ca * u[0] - sa * u[1], sa * u[0] + ca * u[1]


def _smoothstep(x: Any) -> tuple[Any, Any, Any]:
    """S(x) = 3x^2 - 2x^3, its derivative and its integral from 0 (x in [0, 1])."""
    return 3 * x**2 - 2 * x**3, 6 * x - 6 * x**2, x**3 - 0.5 * x**4


def _stroke(xi: Any, beta: Any, xp: Any) -> tuple[Any, Any, Any]:
    """Position P(xi) in [0, 1] along one stroke (xi in [0, 1]) and dP/dxi, d2P/dxi2."""
    vc = 1.0 / (1.0 - beta)
    s_up, ds_up, i_up = _smoothstep(xp.clip(xi / beta, 0.0, 1.0))
    s_dn, ds_dn, i_dn = _smoothstep(xp.clip((1.0 - xi) / beta, 0.0, 1.0))
    up, down = xi < beta, xi > 1.0 - beta
    p = xp.where(
        up, vc * beta * i_up, xp.where(down, 1.0 - vc * beta * i_dn, vc * (xi - 0.5 * beta))
    )
    w = vc * xp.where(up, s_up, xp.where(down, s_dn, 1.0))
    dw = vc / beta * xp.where(up, ds_up, xp.where(down, -ds_dn, 0.0))
    return p, w, dw


def _superellipse_r(phi: Any, a: Any, b: Any, n: Any, xp: Any) -> tuple[Any, Any, Any]:
    """r(phi) = g^(-1/n), g = |cos phi / a|^n + |sin phi / b|^n, and r', r''."""
    tiny = np.finfo(np.float32).tiny
    s, c = sin_cos(phi, xp)
    A, B = c / a, s / b
    dA, dB = -s / a, c / b  # A'' = -A, B'' = -B
    aA, aB = xp.maximum(xp.abs(A), tiny), xp.maximum(xp.abs(B), tiny)
    pA, pB = aA**n, aB**n
    g = pA + pB
    dg = n * (xp.sign(A) * aA ** (n - 1) * dA + xp.sign(B) * aB ** (n - 1) * dB)
    ddg = n * ((n - 1) * (aA ** (n - 2) * dA**2 + aB ** (n - 2) * dB**2) - g)
    r = g ** (-1.0 / n)
    dr = -r / (n * g) * dg
    ddr = r / (n * g) * ((1.0 + 1.0 / n) * dg**2 / g - ddg)
    return r, dr, ddr


def shape_point(
    kind: str, p: dict[str, Any], terms: list[tuple[Any, Any, Any, Any]], phi: Any, xp: Any = jnp
) -> tuple[Vec2, Vec2, Vec2]:
    """The path point c(phi) (m) and its phase derivatives c' (m/rad), c'' (m/rad^2).

    `p` holds the PathSpec's center_x, center_y, a, b, angle, exponent, blend (scalars or arrays
    that broadcast against phi); `terms` the Fourier harmonics (C_kx, C_ky, S_kx, S_ky), k = 1..K.
    `kind` is any of `PATH_KINDS` but "circle" (see `reference`).
    """
    a, b = p["a"], p["b"]
    if kind == "figure_eight":
        s, c = sin_cos(phi, xp)
        s2, c2 = 2.0 * s * c, c * c - s * s  # sin 2 phi, cos 2 phi
        u = (a * s, 0.5 * b * s2)
        du = (a * c, b * c2)
        ddu = (-a * s, -2.0 * b * s2)
    elif kind == "rounded_rectangle":
        r, dr, ddr = _superellipse_r(phi, a, b, p["exponent"], xp)
        s, c = sin_cos(phi, xp)
        u = (r * c, r * s)
        du = (dr * c - r * s, dr * s + r * c)
        ddu = (ddr * c - 2 * dr * s - r * c, ddr * s + 2 * dr * c - r * s)
    elif kind == "strokes":
        x = phi / math.pi
        k = xp.floor(x)
        sign = 1.0 - 2.0 * (k - 2.0 * xp.floor(0.5 * k))  # +1 forth (even stroke), -1 back
        pos, w, dw = _stroke(x - k, p["blend"], xp)
        zero = 0.0 * pos
        u = (sign * a * (2.0 * pos - 1.0), zero)
        du = (sign * 2.0 * a / math.pi * w, zero)
        ddu = (sign * 2.0 * a / math.pi**2 * dw, zero)
    elif kind == "fourier":
        u, du, ddu = [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]
        for k, (cx, cy, sx, sy) in enumerate(terms, start=1):
            sk, ck = sin_cos(k * phi, xp)
            for j, (cj, sj) in enumerate(((cx, sx), (cy, sy))):
                u[j] = u[j] + cj * ck + sj * sk
                du[j] = du[j] + k * (sj * ck - cj * sk)
                ddu[j] = ddu[j] - k * k * (cj * ck + sj * sk)
    else:
        raise ValueError(
            f"path kind {kind!r} has no shape here: allowed {', '.join(PATH_KINDS[1:])}"
        )
    x = _rotated(p["angle"], u, xp)
    return (
        (p["center_x"] + x[0], p["center_y"] + x[1]),
        _rotated(p["angle"], du, xp),
        _rotated(p["angle"], ddu, xp),
    )


def shape_params(path: PathSpec, lead: bool) -> tuple[dict[str, Any], list]:
    """The shape parameters; `lead`: per-harmonic coefficients indexed on the leading axes (the
    closed loop's layout, batch last), else on the trailing ones (a stacked Scenario's)."""
    names = ("center_x", "center_y", "a", "b", "angle", "exponent", "blend")
    p = {n: getattr(path, n) for n in names}
    fc, fs = path.fourier_cos, path.fourier_sin
    if lead:
        k_count = np.shape(fc)[0]
        terms = [(fc[k, 0], fc[k, 1], fs[k, 0], fs[k, 1]) for k in range(k_count)]
    else:
        k_count = np.shape(fc)[-2]
        terms = [
            (fc[..., k, 0], fc[..., k, 1], fs[..., k, 0], fs[..., k, 1]) for k in range(k_count)
        ]
    return p, terms


# ---------------------------------------------------------------------- the reference


def desired_force(profile: ForceProfile, force: Array, t: Array) -> Array:
    """f_d(t) (N) of `profile` from `force` at t = 0 (module docstring)."""
    force = jnp.asarray(force)
    if profile.kind == "constant":
        return force
    times, levels = profile.times, profile.levels
    f, prev_t, prev_level = force, jnp.zeros_like(force), force
    for k in range(np.shape(times)[0]):
        t_k, level = times[k], levels[k]
        if profile.kind == "steps":
            rise = profile.rise_time
            u = jnp.clip((t - t_k) / jnp.where(rise > 0, rise, 1.0), 0.0, 1.0)
            h = jnp.where(rise > 0, 3 * u**2 - 2 * u**3, (t >= t_k).astype(u.dtype))
        else:  # ramp: linear from (prev_t, prev_level) to (t_k, level)
            h = jnp.clip((t - prev_t) / (t_k - prev_t), 0.0, 1.0)
        f = f + (level - prev_level) * h
        prev_t, prev_level = t_k, level
    return f


def reference(sc: Any, t: Array) -> Reference:
    """The desired motion and force of scenario `sc` at time t (s): see the module docstring.

    Inside the closed loop a stacked scenario has its batch last (`loop.rollout`); the default
    circle with a constant force is `reference.circle_reference` itself.
    """
    path = sc.path
    if path.kind == "circle":
        ref = circle_reference(t, sc.radius, sc.angular_speed, sc.ramp_time, sc.force)
    else:
        phi, omega, alpha = ramped_phase(t, sc.angular_speed, sc.ramp_time)
        p, terms = shape_params(path, lead=True)
        x, dx, ddx = shape_point(path.kind, p, terms, phi, jnp)
        ref = Reference(
            x_d=x,
            xd_d=(dx[0] * omega, dx[1] * omega),
            xdd_d=(ddx[0] * omega**2 + dx[0] * alpha, ddx[1] * omega**2 + dx[1] * alpha),
            f_d=jnp.asarray(sc.force),
        )
    if sc.force_profile.kind != "constant":
        ref = ref._replace(f_d=desired_force(sc.force_profile, sc.force, t))
    return ref


def start_point(sc: Any) -> Vec2:
    """The path's point at t = 0 (m): where the arm starts, at rest (`plant.initial_state`)."""
    if sc.path.kind == "circle":
        return sc.radius, jnp.zeros_like(sc.radius)
    p, terms = shape_params(sc.path, lead=True)
    phi0, _, _ = ramped_phase(jnp.zeros_like(sc.angular_speed), sc.angular_speed, sc.ramp_time)
    return shape_point(sc.path.kind, p, terms, phi0, jnp)[0]


# ------------------------------------------------------------------------ reach, fits


def path_points(path: PathSpec, radius: Any = None) -> tuple[np.ndarray, np.ndarray] | None:
    """The points (x1, x2) (m) of one lap at `REACH_SAMPLES` phases, per scenario of a stack
    (the samples last; NumPy, before tracing); None if a field is not concrete. Every point a
    path visits is on its lap: the phase ramp only changes the speed. `radius`: the circle's."""
    phi = np.linspace(0.0, 2 * np.pi, REACH_SAMPLES, endpoint=False)
    if path.kind == "circle":
        r = concrete(radius)
        return None if r is None else (r[..., None] * np.cos(phi), r[..., None] * np.sin(phi))
    p, terms = shape_params(path, lead=False)
    p = {k: concrete(v) for k, v in p.items()}
    terms = [tuple(concrete(c) for c in term) for term in terms]
    if any(v is None for v in p.values()) or any(c is None for term in terms for c in term):
        return None
    p = {k: v[..., None] for k, v in p.items()}
    terms = [tuple(c[..., None] for c in term) for term in terms]
    return shape_point(path.kind, p, terms, phi, np)[0]


def path_radius_range(path: PathSpec, radius: Any = None) -> tuple[np.ndarray, np.ndarray] | None:
    """(min, max) horizontal distance of the path from the waist axis (m), per scenario of a
    stack (`path_points`); None if not concrete."""
    if path.kind == "circle":
        r = concrete(radius)
        return None if r is None else (r, r)
    pts = path_points(path)
    if pts is None:
        return None
    rho = np.hypot(*pts)
    return rho.min(axis=-1), rho.max(axis=-1)


def _check_extent(path: PathSpec) -> None:
    """A path shorter than `MIN_PATH_EXTENT` across (a point, in effect) is refused, as a
    stroke of zero length is: the field that sizes it is named."""
    if path.kind == "circle":
        return  # its size is Scenario.radius, checked against the arm's reach
    pts = path_points(path)
    if pts is None:
        return
    extent = np.hypot(np.ptp(pts[0], axis=-1), np.ptp(pts[1], axis=-1))
    if np.any(~(extent >= MIN_PATH_EXTENT)):
        fields = "fourier_cos, fourier_sin" if path.kind == "fourier" else "a, b"
        raise ValueError(
            f"PathSpec ({path.kind}: {fields}) spans {np.min(extent):g} m across: allowed at "
            f"least {MIN_PATH_EXTENT:g} m (MIN_PATH_EXTENT)"
        )


def fourier_from_waypoints(points: Any, n_harmonics: int, **spec: Any) -> PathSpec:
    """A smooth closed "fourier" PathSpec through (near) the closed polygon `points` ((N, 2), m).

    The waypoints get phases proportional to the chord length along the closed polygon (point 0
    at phi = 0), so that the path's speed is roughly uniform, and the K = `n_harmonics`
    coefficients are their least-squares fit (exact interpolation when N = 2K + 1; N >= 2K + 1
    is required). A trigonometric fit is smooth and periodic with analytic derivatives, but it
    rounds corners and may overshoot between far-apart waypoints: the reach check applies to
    the fitted curve. `spec`: other PathSpec fields (angle, reach_margin).
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
        raise ValueError(f"waypoints have shape {pts.shape}: allowed (N, 2), finite (m)")
    k = int(n_harmonics)
    if not (1 <= k <= MAX_HARMONICS) or len(pts) < 2 * k + 1:
        raise ValueError(
            f"n_harmonics = {n_harmonics} is out of range: allowed [1, min({MAX_HARMONICS}, "
            f"(N - 1) / 2)] for N = {len(pts)} waypoints"
        )
    chords = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
    if np.any(chords <= 0):
        raise ValueError("waypoints: two consecutive waypoints coincide")
    phi = 2 * np.pi * np.concatenate([[0.0], np.cumsum(chords)[:-1]]) / chords.sum()
    ks = np.arange(1, k + 1)
    design = np.hstack(
        [np.ones((len(pts), 1)), np.cos(np.outer(phi, ks)), np.sin(np.outer(phi, ks))]
    )
    coef, *_ = np.linalg.lstsq(design, pts, rcond=None)  # (1 + 2K, 2)
    return PathSpec(
        kind="fourier",
        center_x=float(coef[0, 0]),
        center_y=float(coef[0, 1]),
        fourier_cos=coef[1 : k + 1],
        fourier_sin=coef[k + 1 :],
        **spec,
    )
