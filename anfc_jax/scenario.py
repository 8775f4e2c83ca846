"""Scenarios: the plant, the surface, the change event, sensor noise and the reference (sec. 6).

Every numeric field is an array, so a stack of scenarios (`stack_scenarios`) batches any of
them. A change multiplies a parameter by its factor from `change_time` on (a step change):
`stiffness_factor` scales k_e; `mass_factor` scales m1, m2, m3 and the extra waist inertia;
`joint_friction_factor` scales the viscous and Coulomb joint friction; `surface_friction_factor`
scales g0, g1, g2 of eq. (9). "+100%" is a factor of 2.

Noise ("10% measurement noise in position and force sensors"): `noise` is a fraction; the force
sensor reads f_e + noise * force * N(0, 1) (10% -> 1 N standard deviation against f_d = 10 N);
each joint-angle sensor reads q + noise * angle_noise_scale * N(0, 1), with angle_noise_scale
= 1 mrad per unit noise by default... i.e. 10% -> 0.1 mrad, about 0.1 mm at the tip: 10% of the
nominal penetration f_d / k_e = 1 mm that the force channel regulates. Rates are not noisy.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from anfc_jax._pytree import (
    as_array_fields,
    check_instance,
    check_number_fields,
    check_range,
    concrete,
    pytree_dataclass,
)
from anfc_jax.actuators import ActuatorModel
from anfc_jax.arm import ArmParams
from anfc_jax.paths import (
    ForceProfile,
    PathSpec,
    fourier_from_waypoints,
    path_points,
    path_radius_range,
    start_point,
)
from anfc_jax.sensors import SensorModel
from anfc_jax.surface import SurfaceParams, nominal_surface, surface_fields, surface_over_points

Array = jax.Array

PAPER_CASES = ("nominal", "stiffness", "mass", "joint_friction", "surface_friction", "noise")


@pytree_dataclass
class Scenario:
    """One simulated experiment.

    Attributes:
      arm, surface: the plant before the change.
      change_time: time of the step change (s).
      stiffness_factor, mass_factor, joint_friction_factor, surface_friction_factor:
        multipliers applied from change_time on (dimensionless, 1 = no change).
      noise: sensor noise as a fraction (see module docstring).
      angle_noise_scale: joint-angle noise standard deviation per unit `noise` (rad).
      radius: circle radius (m). force: desired normal force f_d (N).
      angular_speed: final angular speed on the circle (rad/s). ramp_time: ramp-in (s).
      path: the desired path (`anfc_jax.paths.PathSpec`; default: the paper's circle of
        `radius`); every kind runs on the phase of `angular_speed` and `ramp_time`.
      force_profile: f_d over time from `force` at t = 0 (`anfc_jax.paths.ForceProfile`;
        default: constant). `force` also scales the force-sensor noise.
      tilt_error, radius_error, offset_error: the controller's surface model errors (rad, m,
        m): its nominal surface (`Scenario.nominal_surface`) is the true `surface` tilted,
        resized and raised by these, anchored at the path's start (`anfc_jax.surface.
        nominal_surface`). A flat surface with a tilt or offset error is read as a "plane";
        radius_error applies to spheres and cylinders only.
      sensors: encoders, estimated joint rates, force-sensor bias, lag and delay, sensing delay
        (`anfc_jax.sensors.SensorModel`; default: the paper's exact sensors).
      actuators: torque saturation and rate limits, motor lag, control period
        (`anfc_jax.actuators.ActuatorModel`; default: the paper's ideal actuators at 1 step).
    """

    arm: ArmParams = dataclasses.field(default_factory=ArmParams)
    surface: SurfaceParams = dataclasses.field(default_factory=SurfaceParams)
    change_time: Array = 5.0
    stiffness_factor: Array = 1.0
    mass_factor: Array = 1.0
    joint_friction_factor: Array = 1.0
    surface_friction_factor: Array = 1.0
    noise: Array = 0.0
    angle_noise_scale: Array = 1.0e-3
    radius: Array = 1.0
    force: Array = 10.0
    angular_speed: Array = 0.5
    ramp_time: Array = 1.0
    path: PathSpec = dataclasses.field(default_factory=PathSpec)
    force_profile: ForceProfile = dataclasses.field(default_factory=ForceProfile)
    tilt_error: Array = 0.0
    radius_error: Array = 0.0
    offset_error: Array = 0.0
    sensors: SensorModel = dataclasses.field(default_factory=SensorModel)
    actuators: ActuatorModel = dataclasses.field(default_factory=ActuatorModel)

    def __post_init__(self) -> None:
        for name, cls in _MODEL_FIELDS.items():
            check_instance("Scenario", name, getattr(self, name), cls)
        check_number_fields("Scenario", self, tuple(_MODEL_FIELDS))
        as_array_fields(self)
        check_range("Scenario", "radius", self.radius, 0.0, 10.0, lo_open=True)
        check_range("Scenario", "change_time", self.change_time, 0.0, 1e6)
        for name in (
            "stiffness_factor",
            "mass_factor",
            "joint_friction_factor",
            "surface_friction_factor",
        ):
            check_range("Scenario", name, getattr(self, name), 0.0, 100.0, lo_open=True)
        check_range("Scenario", "noise", self.noise, 0.0, 10.0)
        check_range("Scenario", "angle_noise_scale", self.angle_noise_scale, 0.0, 1.0)
        check_range("Scenario", "force", self.force, 0.0, 1e4, lo_open=True)
        check_range("Scenario", "angular_speed", self.angular_speed, 0.0, 10.0)
        check_range("Scenario", "ramp_time", self.ramp_time, 0.0, 1e3)
        _check_reach(self)
        _check_surface_model(self)  # the fields' own ranges before the geometry they make
        _check_surface_reach(self)

    def plant_at(self, t: Array) -> tuple[ArmParams, SurfaceParams]:
        """The true arm and surface at time t (s): factors applied from change_time on."""
        after = t >= self.change_time

        def factor(f: Array) -> Array:
            return jnp.where(after, f, 1.0)

        fm, fj, fs = (
            factor(self.mass_factor),
            factor(self.joint_friction_factor),
            factor(self.surface_friction_factor),
        )
        arm = dataclasses.replace(
            self.arm,
            m1=self.arm.m1 * fm,
            m2=self.arm.m2 * fm,
            m3=self.arm.m3 * fm,
            waist_inertia=self.arm.waist_inertia * fm,
            joint_viscous=self.arm.joint_viscous * fj,
            joint_coulomb=self.arm.joint_coulomb * fj,
        )
        surface = dataclasses.replace(
            self.surface,
            stiffness=self.surface.stiffness * factor(self.stiffness_factor),
            g0=self.surface.g0 * fs,
            g1=self.surface.g1 * fs,
            g2=self.surface.g2 * fs,
        )
        return arm, surface

    def nominal_surface(self) -> SurfaceParams:
        """The controller's model of the surface: the true one (before any change) with the
        model errors `tilt_error`, `radius_error`, `offset_error`, anchored at the path's start
        (`anfc_jax.paths.start_point`; `anfc_jax.surface.nominal_surface`). The flat default:
        the surface itself."""
        start = start_point(self)
        return nominal_surface(self.surface, start, self.tilt_error, self.radius_error,
                               self.offset_error)  # fmt: skip


_MODEL_FIELDS = {
    "arm": ArmParams,
    "surface": SurfaceParams,
    "path": PathSpec,
    "force_profile": ForceProfile,
    "sensors": SensorModel,
    "actuators": ActuatorModel,
}


def _reach_limits(sc: Scenario) -> tuple[np.ndarray, np.ndarray] | None:
    """The distances (m) from the shoulder that the arm reaches away from its singularities:
    ((1 + m) |l2 - l3|, (1 - m) (l2 + l3)), m = path.reach_margin; None if not concrete."""
    l2, l3 = concrete(sc.arm.l2), concrete(sc.arm.l3)
    if l2 is None or l3 is None:
        return None
    m = sc.path.reach_margin
    return np.abs(l2 - l3) * (1 + m), (l2 + l3) * (1 - m)


def _check_surface_reach(sc: Scenario) -> None:
    """The path lifted onto the surface (the arm presses there) must lie within the arm's reach
    from the shoulder (at x = 0): a surface far above or below the path is refused, naming the
    surface fields that place it."""
    kind = sc.surface.kind
    limits = _reach_limits(sc)
    if kind == "flat" or limits is None:
        return  # the flat surface is at the shoulder's height: `_check_reach` covers it
    pts = path_points(sc.path, sc.radius)
    if pts is None or np.ndim(limits[0]) or np.ndim(pts[0]) > 1:
        return  # traced or batched: the batch's members were checked one by one
    h = surface_over_points(sc.surface, *pts, owner="Scenario.surface")
    if h is None:
        return
    dist = np.sqrt(pts[0] ** 2 + pts[1] ** 2 + h**2)
    lo, hi = float(limits[0]), float(limits[1])
    if np.any(~((dist > lo) & (dist < hi))):
        raise ValueError(
            f"Scenario.surface ({kind}: {surface_fields(kind)}) is out of reach of the path: "
            f"its heights over the path span {np.min(h):g} to {np.max(h):g} m, so the tip would "
            f"be {np.min(dist):g} to {np.max(dist):g} m from the shoulder: allowed ({lo:g}, "
            f"{hi:g}) m (PathSpec.reach_margin = {sc.path.reach_margin:g})"
        )


def _check_surface_model(sc: Scenario) -> None:
    """The nominal surface's errors: ranges, the kinds they apply to, flat -> plane."""
    check_range("Scenario", "tilt_error", sc.tilt_error, -0.5, 0.5)
    check_range("Scenario", "radius_error", sc.radius_error, -10.0, 10.0)
    check_range("Scenario", "offset_error", sc.offset_error, -0.1, 0.1)
    kind = sc.surface.kind
    errs = {n: concrete(getattr(sc, n)) for n in ("tilt_error", "radius_error", "offset_error")}
    nonzero = {n for n, v in errs.items() if v is not None and np.any(v != 0.0)}
    if "radius_error" in nonzero and kind not in ("sphere", "cylinder"):
        raise ValueError(f"Scenario.radius_error = {np.ravel(errs['radius_error'])[0]:g} is out "
                         f"of range for a {kind!r} surface: allowed 0 (spheres and cylinders "
                         "only)")  # fmt: skip
    if "tilt_error" in nonzero and kind not in ("flat", "plane"):
        raise ValueError(f"Scenario.tilt_error = {np.ravel(errs['tilt_error'])[0]:g} is out of "
                         f"range for a {kind!r} surface: allowed 0 (planes only)")  # fmt: skip
    r, dr = concrete(sc.surface.shape_radius), errs["radius_error"]
    curved = kind in ("sphere", "cylinder")
    if curved and r is not None and dr is not None and np.any(r + dr < 0.05):
        raise ValueError(f"Scenario.radius_error = {np.min(dr):g} is out of range: allowed "
                         "shape_radius + radius_error >= 0.05 m")  # fmt: skip
    tilt = concrete(sc.surface.tilt)
    if (
        tilt is not None
        and errs["tilt_error"] is not None
        and np.any(np.abs(tilt + errs["tilt_error"]) > 1.0)
    ):
        raise ValueError("Scenario.tilt_error is out of range: allowed |surface.tilt + "
                         "tilt_error| <= 1 rad")  # fmt: skip
    if kind == "flat" and nonzero & {"tilt_error", "offset_error"}:
        object.__setattr__(sc, "surface", dataclasses.replace(sc.surface, kind="plane"))


def _check_reach(sc: Scenario) -> None:
    """A path the arm cannot reach (or reaches only through a singularity) is refused: every
    point within ((1 + m) |l2 - l3|, (1 - m) (l2 + l3)) of the waist axis, m = path.reach_margin
    (the circle: its radius; other paths: `paths.path_radius_range`)."""
    l2, l3 = concrete(sc.arm.l2), concrete(sc.arm.l3)
    span = path_radius_range(sc.path, sc.radius)
    if span is None or l2 is None or l3 is None:
        return
    m = sc.path.reach_margin
    lo, hi = np.abs(l2 - l3) * (1 + m), (l2 + l3) * (1 - m)
    if sc.path.kind == "circle":
        r = span[0]
        bad = ~((r > lo) & (r < hi))
        if np.any(bad):
            raise ValueError(
                f"Scenario.radius = {np.ravel(r)[0]:g} m is out of reach: allowed "
                f"({np.ravel(lo)[0]:g}, {np.ravel(hi)[0]:g}) m, between {1 + m:g} |l2 - l3| and "
                f"{1 - m:g} (l2 + l3), away from the elbow singularities"
            )
        return
    (r_min, r_max), shape = span, np.broadcast_shapes(np.shape(span[0]), np.shape(lo))
    bad = ~((np.broadcast_to(r_min, shape) > np.broadcast_to(lo, shape))
            & (np.broadcast_to(r_max, shape) < np.broadcast_to(hi, shape)))  # fmt: skip
    if np.any(bad):
        i = np.flatnonzero(np.ravel(bad))[0]
        pick = [np.ravel(np.broadcast_to(a, shape))[i] for a in (r_min, r_max, lo, hi)]
        raise ValueError(
            f"Scenario.path ({sc.path.kind}) spans {pick[0]:g} to {pick[1]:g} m from the waist "
            f"axis, out of reach: allowed ({pick[2]:g}, {pick[3]:g}) m, between {1 + m:g} "
            f"|l2 - l3| and {1 - m:g} (l2 + l3) (PathSpec.reach_margin = {m:g})"
        )


def paper_scenario(name: str) -> Scenario:
    """One of the paper's six cases: each change is +100% at t = 5 s; `noise` is 10%."""
    changes = {
        "nominal": {},
        "stiffness": {"stiffness_factor": 2.0},
        "mass": {"mass_factor": 2.0},
        "joint_friction": {"joint_friction_factor": 2.0},
        "surface_friction": {"surface_friction_factor": 2.0},
        "noise": {"noise": 0.1},
    }
    if name not in changes:
        raise ValueError(f"scenario name {name!r} is unknown: allowed {', '.join(PAPER_CASES)}")
    return Scenario(**changes[name])


def stack_scenarios(scenarios: list[Scenario]) -> Scenario:
    """One Scenario whose every numeric field has a leading batch axis."""
    if not scenarios:
        raise ValueError("stack_scenarios needs at least one scenario")
    kinds = {(sc.surface.kind, sc.surface.concave) for sc in scenarios}
    if len(kinds) > 1:  # static: one compiled program per surface shape
        raise ValueError(f"stack_scenarios: surface.kind (and concave) must be the same in every "
                         f"member, got {sorted(kinds)}")  # fmt: skip
    for part in ("path", "force_profile"):  # static kinds: one compiled program each
        statics = {jax.tree_util.tree_structure(getattr(sc, part)) for sc in scenarios}
        if len(statics) > 1:
            kinds = sorted({repr(getattr(sc, part).kind) for sc in scenarios})
            raise ValueError(f"stack_scenarios: {part}.kind and its static fields must be the "
                             f"same in every member, got kinds {', '.join(kinds)}")  # fmt: skip
    scenarios = _common_options(scenarios)
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *scenarios)


def batch_size(sc: Scenario) -> int | None:
    """The leading batch size of a stacked scenario, or None for a single one."""
    return None if jnp.ndim(sc.radius) == 0 else int(jnp.shape(sc.radius)[0])


# ---------------------------------------------------------------- paths, force profiles
# Named scenarios with another path, a desired-force profile or a pass near a singularity
# (`path_scenario`): the nominal plant otherwise. Kept in one block.

PATH_CASES = (
    "figure_eight",
    "rounded_rectangle",
    "strokes",
    "waypoints",
    "force_steps",
    "force_ramp",
    "near_boundary",
    "near_shoulder",
)
# a closed triangle of 12 waypoints about (0.8, 0) (m), fitted with 5 harmonics
_TRIANGLE = np.array([(0.8 + 0.25 * np.cos(a), 0.25 * np.sin(a)) for a in (0, 2.094, 4.189)])
_WAYPOINTS = np.concatenate(
    [np.linspace(_TRIANGLE[i], _TRIANGLE[(i + 1) % 3], 4, endpoint=False) for i in range(3)]
)


def path_scenario(name: str) -> Scenario:
    """The nominal paper case on another path or force profile.

    "figure_eight": a lemniscate of Gerono about (0.75, 0) m, lobes along x2 (0.6 m by 0.3 m),
    1 rad/s (0.42 m/s at the crossing); "rounded_rectangle": a superellipse (n = 4) of half
    sides 0.15 m (x1) and 0.3 m (x2) about (0.8, 0) m, 1 rad/s; "strokes": 0.5 m strokes along x2
    through (0.8, 0) m, 2 rad/s (1.6 s a stroke, 0.42 m/s cruising); "waypoints": a 5-harmonic
    fit to 12 waypoints on a triangle about (0.8, 0) m, 1 rad/s; "force_steps": the circle with
    f_d 10 -> 15 N at 4 s -> 7 N at 7 s (jumps); "force_ramp": the circle with f_d ramping 10 ->
    20 N over 3-5 s and back to 10 N by 8 s; "near_boundary": radial strokes from 0.8 m to
    0.99998 (l2 + l3) (the elbow within 0.7 deg of straight at the far end), 2 rad/s;
    "near_shoulder": an arm with l2 = l3 = 0.55 m stroking along x2 at x1 = 0.05 m, past the
    waist axis at 5 cm (the shoulder singularity, the elbow nearly folded), 2 rad/s. The two
    "near_" cases have no surface friction, so that computed torque's coupling of friction
    along radial motion into its force channel (it breaks the other paths) does not hide what
    the Jacobian inverse does; compare `CtmGains()` (damped) with `CtmGains(dls_damping=0)`.
    """
    half_pi = float(np.pi / 2)
    frictionless = SurfaceParams(g0=0.0, g1=0.0, g2=0.0)
    cases = {
        "figure_eight": {"path": PathSpec(kind="figure_eight", center_x=0.75, a=0.3, b=0.3,
                                          angle=half_pi), "angular_speed": 1.0},
        "rounded_rectangle": {"path": PathSpec(kind="rounded_rectangle", center_x=0.8, a=0.15,
                                               b=0.3, exponent=4.0), "angular_speed": 1.0},
        "strokes": {"path": PathSpec(kind="strokes", center_x=0.8, a=0.25, angle=half_pi),
                    "angular_speed": 2.0},
        "waypoints": {"path": fourier_from_waypoints(_WAYPOINTS, 5), "angular_speed": 1.0},
        "force_steps": {"force_profile": ForceProfile(kind="steps", times=(4.0, 7.0),
                                                      levels=(15.0, 7.0))},
        "force_ramp": {"force_profile": ForceProfile(kind="ramp", times=(3.0, 5.0, 8.0),
                                                     levels=(10.0, 20.0, 10.0))},
        "near_boundary": {"path": PathSpec(kind="strokes", center_x=0.94999, a=0.14999,
                                           reach_margin=1e-5), "angular_speed": 2.0,
                          "surface": frictionless},
        "near_shoulder": {"arm": ArmParams(l2=0.55, l3=0.55),
                          "path": PathSpec(kind="strokes", center_x=0.05, a=0.4, angle=half_pi),
                          "angular_speed": 2.0, "surface": frictionless},
    }  # fmt: skip
    if name not in cases:
        raise ValueError(f"scenario name {name!r} is unknown: allowed {', '.join(PATH_CASES)}")
    return Scenario(**cases[name])


# ------------------------------------------------------------ end paths, force profiles


def _common_options(scenarios: list[Scenario]) -> list[Scenario]:
    """Members whose sensor or actuator options differ get the union switched on (an option at
    its "off" value changes nothing), so that they stack into one pytree."""
    out = list(scenarios)
    statics = {"sensors": ("rate_estimator", "force_delay_steps", "delay_steps"),
               "actuators": ("control_period_steps",)}  # fmt: skip
    for part, names in statics.items():
        for n in names:
            seen = sorted({repr(getattr(getattr(sc, part), n)) for sc in out})
            if len(seen) > 1:
                raise ValueError(
                    f"stack_scenarios: Scenario.{part}.{n} differs between members "
                    f"({', '.join(seen)}): allowed one value per stack (it is static)"
                )
    for part in ("sensors", "actuators"):
        union = sorted({a for sc in out for a in getattr(sc, part).active})
        if any(list(getattr(sc, part).active) != union for sc in out):
            out = [dataclasses.replace(sc, **{part: dataclasses.replace(
                getattr(sc, part), enable=tuple(union))}) for sc in out]  # fmt: skip
    return out


# ----------------------------------------------------------------------- sensors, actuators
# Named scenarios beyond the paper's world: the nominal case with one realistic sensor,
# actuator or timing feature each (`realistic_scenario`). Kept in one block.

SENSING_CASES = (
    "encoders",
    "encoders_alpha_beta",
    "force_sensor_lag",
    "force_sensor_bias",
    "sensing_delay",
    "torque_limited",
    "torque_rate_limited",
    "motor_lag",
    "control_250hz",
)


def sensing_scenario(name: str) -> Scenario:
    """The nominal paper case with one sensor, actuator or timing feature.

    "encoders": 4096-count encoders, rates by finite difference and a 5 ms low-pass;
    "encoders_alpha_beta": the same encoders, rates by the alpha-beta filter;
    "force_sensor_lag": force sensor with a 5 ms low-pass and a 2-step delay;
    "force_sensor_bias": force sensor reading 0.5 N high;
    "sensing_delay": every sensor 2 steps late;
    "torque_limited": |tau_j| <= 8 N m on every joint (the working ANFC peaks near 10 N m);
    "torque_rate_limited": |dtau_j/dt| <= 100 N m/s on every joint;
    "motor_lag": a 5 ms first-order motor lag;
    "control_250hz": the controller every 4 physics steps (250 Hz at dt = 1 ms).
    """
    cases = {
        "encoders": {"sensors": SensorModel(encoder_counts=4096.0,
                                            rate_estimator="finite_difference")},
        "encoders_alpha_beta": {"sensors": SensorModel(encoder_counts=4096.0,
                                                       rate_estimator="alpha_beta")},
        "force_sensor_lag": {"sensors": SensorModel(force_time_constant=5.0e-3,
                                                    force_delay_steps=2)},
        "force_sensor_bias": {"sensors": SensorModel(force_bias=0.5)},
        "sensing_delay": {"sensors": SensorModel(delay_steps=2)},
        "torque_limited": {"actuators": ActuatorModel(torque_limit=8.0)},
        "torque_rate_limited": {"actuators": ActuatorModel(torque_rate_limit=100.0)},
        "motor_lag": {"actuators": ActuatorModel(motor_time_constant=5.0e-3)},
        "control_250hz": {"actuators": ActuatorModel(control_period_steps=4)},
    }  # fmt: skip
    if name not in cases:
        raise ValueError(f"scenario name {name!r} is unknown: allowed {', '.join(SENSING_CASES)}")
    return Scenario(**cases[name])


# ------------------------------------------------------------------- end sensors, actuators


# -------------------------------------------------------------------------- surfaces
# Named scenarios on curved and tilted surfaces, and with a wrong surface model: the nominal
# paper case (10 N on the R = 1 m circle) on another surface (`surface_scenario`). Kept in one
# block. Each shape is placed so that the path's start (1, 0) lies on it: the arm starts there.

SURFACE_CASES = (
    "tilted_5deg",
    "tilt_error_0p1deg",
    "tilt_error_2deg",
    "tilted_5deg_tilt_error_2deg",
    "sphere_convex",
    "sphere_concave",
    "cylinder_convex",
    "cylinder_concave",
    "radius_error_sphere",
    "wavy",
)


def surface_scenario(name: str) -> Scenario:
    """The nominal paper case on one of the `SURFACE_CASES` surfaces.

    "tilted_5deg": a plane through the origin, its normal 5 deg from vertical, leaning towards
    +x1 (the path climbs and falls by 8.7 cm); "tilt_error_0p1deg", "tilt_error_2deg": the flat
    surface, the controller's model tilted 0.1 or 2 deg (towards +x1, anchored at the start:
    3.5 mm or 7 cm wrong across the circle); "tilted_5deg_tilt_error_2deg": both;
    "sphere_convex" / "sphere_concave": a dome / a bowl of radius 10 m whose top / bottom is the
    path's start (the far side of the circle is 20 cm lower / higher); "cylinder_convex" /
    "cylinder_concave": a horizontal rod / trough of radius 5 m, axis along x1 through x2 = 0
    (10 cm lower / higher at x2 = +-1); "radius_error_sphere": the dome, modelled with radius
    8 m; "wavy": x3 = 1 cm sin(10 x1) (slope 0.1).
    """
    deg = np.pi / 180.0
    cases = {
        "tilted_5deg": dict(surface=SurfaceParams(kind="plane", tilt=5 * deg)),
        "tilt_error_0p1deg": dict(tilt_error=0.1 * deg),
        "tilt_error_2deg": dict(tilt_error=2 * deg),
        "tilted_5deg_tilt_error_2deg": dict(surface=SurfaceParams(kind="plane", tilt=5 * deg),
                                            tilt_error=2 * deg),
        "sphere_convex": dict(surface=SurfaceParams(kind="sphere", centre=(1.0, 0.0, -10.0),
                                                    shape_radius=10.0)),
        "sphere_concave": dict(surface=SurfaceParams(kind="sphere", concave=True,
                                                     centre=(1.0, 0.0, 10.0), shape_radius=10.0)),
        "cylinder_convex": dict(surface=SurfaceParams(kind="cylinder", centre=(0.0, 0.0, -5.0),
                                                      shape_radius=5.0)),
        "cylinder_concave": dict(surface=SurfaceParams(kind="cylinder", concave=True,
                                                       centre=(0.0, 0.0, 5.0), shape_radius=5.0)),
        "radius_error_sphere": dict(surface=SurfaceParams(kind="sphere", centre=(1.0, 0.0, -10.0),
                                                          shape_radius=10.0), radius_error=-2.0),
        "wavy": dict(surface=SurfaceParams(kind="wavy", amplitude=0.01, wavenumber=10.0)),
    }  # fmt: skip
    if name not in cases:
        raise ValueError(f"scenario name {name!r} is unknown: allowed {', '.join(SURFACE_CASES)}")
    return Scenario(**cases[name])


# ---------------------------------------------------------------------- end surfaces


# --------------------------------------------------------------- all named scenarios
# The paper's six cases and the named scenarios beyond the paper's world, by family, behind
# one lookup.

WORLD_CASES = {
    "paper": PAPER_CASES,
    "paths": PATH_CASES,
    "sensing": SENSING_CASES,
    "surfaces": SURFACE_CASES,
}


def named_scenario(name: str) -> Scenario:
    """Any named scenario: a paper case or one beyond the paper's world (`WORLD_CASES`)."""
    makers = {"paper": paper_scenario, "paths": path_scenario, "sensing": sensing_scenario,
              "surfaces": surface_scenario}  # fmt: skip
    for family, names in WORLD_CASES.items():
        if name in names:
            return makers[family](name)
    allowed = "; ".join(f"{f}: {', '.join(n)}" for f, n in WORLD_CASES.items())
    raise ValueError(f"scenario name {name!r} is unknown: allowed {allowed}")


def check_horizon(sc: Scenario, n_steps: int) -> None:
    """Refuse a scenario whose static step counts do not fit a run of `n_steps` steps: a
    controller period longer than the run would never update the command."""
    period = sc.actuators.control_period_steps
    if period > n_steps:
        raise ValueError(
            f"Scenario.actuators.control_period_steps = {period} exceeds the run's {n_steps} "
            f"steps (duration / dt): allowed 1 to {n_steps}, or a longer run"
        )
